"""Detector evaluation (tools/evaluate_detectors.py): the thesis 4.1 metric on hand-built detections and
truth, the hand-held view draws, and the evaluation loop and CLI on a small simulated scene."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flightd.msgs import Detection2D
from flightd.perception.blob import BlobDetector
from flightd.schema import load
from flightd.sim.scene import DISTRACTOR_KINDS, Scene, SceneConfig

from ..tool_loader import load_tool

REPO = Path(__file__).resolve().parents[3]
TOOL = REPO / "tools" / "evaluate_detectors.py"


ev = load_tool("evaluate_detectors")


def small_scene(**sections: Any) -> Scene:
    data: dict[str, Any] = {"wall": {"texture_size_m": [3.0, 2.4], "texel_m": 0.003}, **sections}
    return Scene(load(SceneConfig, data, source="test"), seed=2)


# --- metric ---------------------------------------------------------------------------------------


def test_hit_radius_is_the_hole_diameter_but_at_least_four_pixels() -> None:
    assert ev.hit_radius_px(2.5) == 4.0
    assert ev.hit_radius_px(9.7) == 9.7
    assert ev.hit_radius_px(math.nan) == 4.0


def test_frame_without_detections_is_a_miss() -> None:
    s = ev.score_frame([], (100.0, 50.0), 6.0)
    assert (s.hit, s.detections, s.outliers) == (False, 0, 0)
    assert math.isnan(s.error_px)


def test_detection_within_the_radius_is_a_hit_and_the_rest_are_outliers() -> None:
    truth = (100.0, 50.0)
    dets = [(105.0, 50.0), (300.0, 200.0), (100.0, 56.5), (10.0, 10.0)]
    s = ev.score_frame(dets, truth, 6.0)  # radius 6 px: the first is on the hole, (100, 56.5) is not
    assert s.hit
    assert s.detections == 4
    assert s.outliers == 3
    assert s.error_px == pytest.approx(5.0)


def test_hit_radius_boundary_is_inclusive_and_small_holes_use_four_pixels() -> None:
    assert ev.score_frame([(104.0, 50.0)], (100.0, 50.0), 2.0).hit
    assert not ev.score_frame([(104.01, 50.0)], (100.0, 50.0), 2.0).hit
    assert ev.score_frame([(100.0, 58.0)], (100.0, 50.0), 8.0).hit


def test_two_detections_on_the_hole_are_no_outliers() -> None:
    s = ev.score_frame(np.array([[99.0, 50.0], [101.5, 50.0]]), (100.0, 50.0), 6.0)
    assert s.hit and s.outliers == 0
    assert s.error_px == pytest.approx(1.0)


def test_aggregate_counts_detections_and_outliers_over_true_positive_frames_only() -> None:
    scores = [
        ev.FrameScore(hit=True, detections=3, outliers=2, error_px=1.0),
        ev.FrameScore(hit=True, detections=1, outliers=0, error_px=3.0),
        ev.FrameScore(hit=False, detections=20, outliers=20, error_px=50.0),
        ev.FrameScore(hit=False, detections=0, outliers=0, error_px=math.nan),
    ]
    m = ev.aggregate(scores)
    assert (m.frames, m.true_positives) == (4, 2)
    assert m.tp_rate_pct == pytest.approx(50.0)
    assert m.detections_per_tp == pytest.approx(2.0)
    assert m.outliers_per_tp == pytest.approx(1.0)
    assert m.mean_error_px == pytest.approx(2.0)


def test_aggregate_without_true_positives_or_frames_gives_nan_not_zero() -> None:
    m = ev.aggregate([ev.FrameScore(hit=False, detections=5, outliers=5, error_px=30.0)])
    assert m.tp_rate_pct == 0.0
    assert math.isnan(m.detections_per_tp) and math.isnan(m.outliers_per_tp) and math.isnan(m.mean_error_px)
    assert math.isnan(ev.aggregate([]).tp_rate_pct)


def test_table_and_json_carry_the_thesis_values_and_stay_valid_json() -> None:
    m = ev.aggregate([ev.FrameScore(hit=True, detections=4, outliers=3, error_px=0.5)])
    none = ev.aggregate([ev.FrameScore(hit=False, detections=0, outliers=0, error_px=math.nan)])
    results = {"blob": {"close": m, "far": none}}
    table = ev.format_table(results, masked=False)
    assert "89.66" in table and "46.15" in table  # thesis Table 4.1 close / far rates
    assert "72.92" in ev.format_table(results, masked=True)  # Table 4.2
    obj = json.loads(json.dumps(ev.to_json(results, masked=False, meta={"seed": 1}), allow_nan=False))
    close = obj["detectors"]["blob"]["close"]
    assert close["tp_rate_pct"] == 100.0 and close["outliers_per_tp"] == 3.0
    assert close["thesis_tp_rate_pct"] == 89.66
    assert obj["detectors"]["blob"]["far"]["detections_per_tp"] is None


# --- view draws -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quiet_scene() -> Scene:
    return small_scene(distractors={k: {"density_per_m2": 0.0} for k in DISTRACTOR_KINDS})


@pytest.mark.parametrize("name", ev.SCENARIOS)
def test_views_are_deterministic_and_put_the_hole_in_the_central_image(quiet_scene: Scene, name: str) -> None:
    spec = ev.SPECS[name]
    a = [ev.draw_view(quiet_scene, spec, np.random.default_rng([7, 1]), 0.0) for _ in range(2)]
    assert np.array_equal(a[0].T_world_cam, a[1].T_world_cam)
    assert np.array_equal(a[0].w_cam_radps, a[1].w_cam_radps)
    rng = np.random.default_rng(5)
    cam = quiet_scene.camera
    for _ in range(8):
        view = ev.draw_view(quiet_scene, spec, rng, 0.0)
        t = quiet_scene.render_rgb(view.T_world_cam, exposure_s=view.exposure_s)[1].targets[0]
        if name != "angled":  # the angled sweep reaches past the visibility limit on purpose
            assert t.visible
        assert abs(t.distance_m - spec.distance_m) <= spec.distance_m * (spec.distance_spread + 0.15)
        margin = 0.5 * (1.0 - ev.HOLE_FIELD_FRACTION)
        assert margin * cam.width * 0.5 <= t.uv_px[0] <= cam.width * (1.0 - 0.5 * margin)
        assert margin * cam.height * 0.5 <= t.uv_px[1] <= cam.height * (1.0 - 0.5 * margin)


def test_rotated_views_roll_widely_and_spin_about_the_optical_axis(quiet_scene: Scene) -> None:
    def roll_and_rate(name: str) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(3)
        views = [ev.draw_view(quiet_scene, ev.SPECS[name], rng, 0.0) for _ in range(40)]
        R_wall = [(quiet_scene.T_wall_world @ v.T_world_cam)[:3, :3] for v in views]
        roll = np.degrees([math.atan2(-R[1, 0], R[1, 1]) for R in R_wall])  # camera x axis vs wall down
        return np.abs(roll), np.abs([v.w_cam_radps[2] for v in views])

    roll_med, rate_med = roll_and_rate("medium")
    roll_rot, rate_rot = roll_and_rate("rotated")
    assert roll_med.max() < 15.0
    assert roll_rot.max() > 120.0
    assert np.median(rate_rot) > 3.0 * np.median(rate_med)


# --- evaluation loop and CLI ----------------------------------------------------------------------


class _NoHits:
    name = "none"

    def find(self, image: Any) -> tuple[Detection2D, ...]:
        return ()


class _FixedHits:
    """Two hits far from the target (the image's top-left corner) in every frame."""

    name = "fixed"

    def find(self, image: Any) -> tuple[Detection2D, ...]:
        return (Detection2D(1.0, 1.0, 5.0, 1.0), Detection2D(20.0, 1.0, 5.0, 1.0))


def test_evaluation_finds_the_hole_with_the_blob_detector_on_a_clean_wall(quiet_scene: Scene) -> None:
    detectors = {"blob": BlobDetector(), "none": _NoHits(), "fixed": _FixedHits()}
    res = ev.evaluate(quiet_scene, detectors, frames=4, seed=3, scenarios=("close",), progress=False)
    blob = res["blob"]["close"]
    assert blob.frames == 4
    assert blob.true_positives >= 3
    assert blob.mean_error_px < 2.0
    assert res["none"]["close"].tp_rate_pct == 0.0
    assert res["fixed"]["close"].tp_rate_pct == 0.0  # corner hits never count for a hole in the centre


def test_scene_file_is_a_loadable_sim_scenario_and_differs_from_the_defaults() -> None:
    cfg = ev.load_scene_config(ev.DEFAULT_SCENE)
    assert cfg != SceneConfig()
    assert cfg.targets[0].rim_width_m > 0.0
    masked = ev.masked_config(cfg)
    assert all(t.masked for t in masked.targets) and not any(t.masked for t in cfg.targets)


def test_cli_prints_one_json_object(tmp_path: Path) -> None:
    scene_yaml = tmp_path / "scene.yaml"
    scene_yaml.write_text("wall:\n  texture_size_m: [3.0, 2.4]\n  texel_m: 0.003\n")
    out = subprocess.run(
        [
            *(sys.executable, str(TOOL), "--frames", "1", "--scenarios", "close", "--scene", str(scene_yaml)),
            *("--json", "--no-progress", "--plot", str(tmp_path / "eval.png")),
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    obj = json.loads(out.stdout)
    assert obj["meta"]["frames_per_scenario"] == 1
    assert obj["detectors"]["blob"]["close"]["frames"] == 1
    assert (tmp_path / "eval.png").stat().st_size > 1000
