"""Simulated thesis Figure 4.3 (tools/evaluate_tracking_sim.py): the distance binning and scoring on
hand-made numbers, the scripted approach's geometry, and one short end-to-end run of the tool."""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np
import pytest

from flightd.perception.extrinsics import RigExtrinsics
from flightd.sim.scene import Scene

from ..tool_loader import load_tool

ev = load_tool("evaluate_tracking_sim")
EDGES = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)


# --- binning and scoring ------------------------------------------------------------------------------


def test_bin_edges() -> None:
    assert ev.bin_edges(0.5, 3.5, 0.5) == EDGES
    assert ev.bin_edges(0.5, 3.5, 1.0) == (0.5, 1.5, 2.5, 3.5)
    with pytest.raises(ValueError):
        ev.bin_edges(0.5, 3.5, 0.4)  # 7.5 bins


def test_bin_index_right_open_bins_and_outside() -> None:
    d = [0.49, 0.5, 0.99, 1.0, 1.74, 3.49, 3.5, 7.0, math.nan, -1.0]
    assert ev.bin_index(d, EDGES).tolist() == [-1, 0, 0, 1, 2, 5, -1, -1, -1, -1]


def test_score_bins_known_errors_land_in_their_bins() -> None:
    distance = [0.7, 0.8, 0.9, 3.2, 3.3, 0.2, 4.0]
    error = [0.01, 0.03, math.nan, 0.2, 0.4, 5.0, 5.0]  # NaN: no valid estimate; the last two outside
    bins = ev.score_bins(distance, error, EDGES)
    assert [(b.lo_m, b.hi_m) for b in bins] == list(itertools.pairwise(EDGES))
    near, far = bins[0], bins[5]
    assert (near.ticks, near.valid) == (3, 2)
    assert near.valid_share == pytest.approx(2 / 3)
    assert near.mean_error_m == pytest.approx(0.02)
    assert near.median_error_m == pytest.approx(0.02)
    assert (far.ticks, far.valid) == (2, 2)
    assert far.mean_error_m == pytest.approx(0.3)
    assert far.valid_share == 1.0
    for empty in bins[1:5]:  # no tick at all: reported as empty, not as zero error
        assert (empty.ticks, empty.valid) == (0, 0)
        assert math.isnan(empty.valid_share) and math.isnan(empty.mean_error_m)


def test_score_bins_ticks_without_valid_estimate() -> None:
    (b, *_) = ev.score_bins([0.6, 0.7], [math.nan, math.nan], EDGES)
    assert (b.ticks, b.valid, b.valid_share) == (2, 0, 0.0)
    assert math.isnan(b.mean_error_m)


def test_score_bins_rejects_mismatched_lengths() -> None:
    with pytest.raises(ValueError):
        ev.score_bins([1.0, 2.0], [0.1], EDGES)


def test_mean_by_bin_shares_and_empty_bins() -> None:
    distance = [0.6, 0.7, 0.8, 0.9, 2.2, 9.0]
    on_target = [True, False, True, True, False, True]  # the last one is outside every bin
    share = ev.mean_by_bin(distance, on_target, EDGES)
    assert share[0] == pytest.approx(0.75) and share[3] == 0.0
    assert np.isnan(share[[1, 2, 4, 5]]).all()
    with pytest.raises(ValueError):
        ev.mean_by_bin([1.0], [1.0, 2.0], EDGES)


def test_camera_frame_error() -> None:
    est = [[0.0, 0.0, 1.0], [0.03, 0.04, 2.0], [9.0, 9.0, 9.0]]
    true = [[0.0, 0.0, 1.01], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0]]
    err = ev.camera_frame_error(est, true, [True, True, False])
    assert err[:2] == pytest.approx([0.01, 0.05])
    assert math.isnan(err[2])


# --- the scripted flight ------------------------------------------------------------------------------


def _still_sway() -> Any:
    z = np.zeros(3)
    return ev.Sway(z, np.full(3, 0.2), np.zeros(6), z, np.full(3, 0.2))


@pytest.mark.parametrize("r", [(3.0, 0.0, 0.0), (0.8, -0.5, 0.4), (-1.0, 2.0, -1.5)])
def test_q_aim_puts_the_point_on_the_optical_axis(r: tuple[float, float, float]) -> None:
    rig = RigExtrinsics()
    T_body_cam = rig.T_body_cam(0.0)
    q = ev.q_aim(np.array(r), float(T_body_cam[2, 3]))
    T_world_cam = ev.make_T(ev.rot_from_quat(q), (0.0, 0.0, 0.0)) @ T_body_cam
    p_cam = ev.inv_T(T_world_cam) @ np.array([*r, 1.0])
    assert p_cam[:2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert p_cam[2] > 0.0


def test_approach_aims_the_camera_at_the_hole_from_the_nominal_distance() -> None:
    scene = Scene(seed=0)
    rig = RigExtrinsics()
    hole = scene.hole_positions_world()[0]
    _, out = scene.wall_plane_world()
    ap = ev.Approach(hole, out, rig.T_body_cam(0.0), _still_sway(), 3.0, 1.0, 2.0, 12.0)
    for t, want in ((0.0, 3.0), (2.0, 3.0), (7.0, 2.0), (12.0, 1.0), (20.0, 1.0)):
        p_cam = ev.true_target_cam(ap.snapshot(t), rig, hole)
        # no sway: straight ahead of the camera (optical z), at the nominal distance
        assert p_cam == pytest.approx([0.0, 0.0, want], abs=1e-6)
    assert ap.v(7.0) == pytest.approx(-0.2 * out, abs=1e-6)  # 2 m in 10 s towards the wall
    assert ap.w(7.0) == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)


def test_approach_sway_moves_and_turns_the_camera() -> None:
    scene = Scene(seed=0)
    rig = RigExtrinsics()
    ap = ev.make_approach(scene, rig, np.random.default_rng(3), start_m=2.0, end_m=2.0, duration_s=30.0)
    p = np.array([ev.true_target_cam(ap.snapshot(t), rig, ap.hole_ned_m) for t in np.arange(0.0, 30.0, 0.5)])
    dist = np.linalg.norm(p, axis=1)
    off_axis = np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2])
    assert 0.05 < dist.max() - dist.min() < 0.4  # sway of 5-15 cm per axis
    assert np.degrees(off_axis.max()) > 1.0  # the rotation sway takes the hole off the axis ...
    assert off_axis.max() < ev.AIM_MAX_RAD  # ... but the tracker's nearest_aim still selects it


# --- end to end -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("fig43")
    js, png = out / "fig43.json", out / "fig43.png"
    # 4 s: 2 s hover at 1.2 m (initialisation), then an approach to 0.7 m; every combination.
    argv = ["--seeds", "1", "--frames", "40", "--start", "1.2", "--end", "0.7", "--hold", "2"]
    rc = ev.main([*argv, "--json", str(js), "--plot", str(png), "--no-progress"])
    return {"rc": rc, "json": json.loads(js.read_text()), "png": png}


def test_run_covers_every_combination(run: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    assert run["rc"] == 0
    rows = run["json"]["rows"]
    combos = {(r["detector"], r["depth"], r["update"]) for r in rows}
    want = {(d, m, u) for d in ev.DETECTORS for m in ev.DEPTHS for u in ev.UPDATES}
    assert combos == want and len(rows) == len(want) == 16
    assert {(s["detector"], s["depth"]) for s in run["json"]["streams"]} == {
        (d, m) for d in ev.DETECTORS for m in ev.DEPTHS
    }


def test_run_near_range_error_is_small_and_far_bins_are_empty(run: dict[str, Any]) -> None:
    for r in run["json"]["rows"]:
        b05, b10, *far = r["bins"]
        assert b10["ticks"] > 100 and b05["ticks"] > 30  # hover at 1.2 m, end of the approach below 1 m
        # The 1-1.5 m bin starts with the initialisation (first estimate ~0.05-0.5 s after the scored
        # ticks begin at init_window_s); once found, the hole is kept to the end of the flight.
        assert b10["valid_share"] > 0.6, r
        assert b05["valid_share"] > 0.95, r
        if r["update"] in ("kde_average", "kalman"):
            assert b10["mean_error_m"] < 0.03, r  # thesis 4.2: ~1-2 cm close up
            assert b05["mean_error_m"] < 0.03, r
        for b in far:  # never flown there: empty, not zero
            assert b["ticks"] == 0 and b["valid"] == 0
            assert b["mean_error_m"] is None and b["valid_share"] is None


def test_run_streams_blob_has_more_outliers_than_yolo(run: dict[str, Any]) -> None:
    streams = {(s["detector"], s["depth"]): s for s in run["json"]["streams"]}
    for m in ev.DEPTHS:
        blob, yolo = streams["blob", m], streams["yolo", m]
        assert blob["frames"] == yolo["frames"] == 40
        assert blob["on_target_share"] > 0.8 and yolo["on_target_share"] > 0.8
        assert blob["off_target_per_frame"] > 1.0 > yolo["off_target_per_frame"]


def test_run_writes_a_png(run: dict[str, Any]) -> None:
    data = run["png"].read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_table_marks_empty_bins() -> None:
    spec = ev.RunSpec(detectors=("blob",), depths=("plane",), updates=("kalman",))
    bins = ev.score_bins([0.7, 0.8], [0.01, 0.02], EDGES)
    res = ev.Results(spec, {("blob", "plane", "kalman"): bins}, {("blob", "plane"): ev.StreamStats()}, {})
    text = ev.format_table(res)
    row = next(line for line in text.splitlines() if line.startswith("blob     plane   kalman"))
    cells = [c.strip() for c in row.split("|")[1:]]
    assert cells[0] == "1.5 (100%)"
    assert cells[1:] == ["- (  - )"] * 5


def test_cli_rejects_unknown_names() -> None:
    with pytest.raises(SystemExit):
        ev.main(["--detectors", "blob,sift"])


def test_cli_json_to_stdout_is_pure_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--seeds", "1", "--frames", "30", "--start", "1.0", "--end", "0.9", "--detectors", "yolo"]
    rc = ev.main([*argv, "--depths", "plane", "--updates", "replace", "--no-progress", "--json", "-"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)  # no table, no log line around it
    assert [(r["detector"], r["depth"], r["update"]) for r in out["rows"]] == [("yolo", "plane", "replace")]
    assert out["meta"]["scene"] == "profiles/scenarios/thesis_eval.yaml"
