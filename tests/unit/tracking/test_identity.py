"""Choosing the target by what identifies it: the block round the hole (flightd.tracking.identity)
scores the target's detections above every look-alike's in simulated views, and the tracker's
`identity` selection follows the track with that evidence wherever it is in view, not the one the
camera points at; an operator's choice still wins."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from flightd.config import load_profile
from flightd.msgs import Detections3D, TargetPoint
from flightd.perception.blob import BlobDetector
from flightd.sim import scenegen
from flightd.sim.scenario import load_scenario
from flightd.sim.scene import Scene
from flightd.tracking import TargetTracker, TrackerConfig
from flightd.tracking.identity import BlockEvidenceConfig, block_evidence

from .scene import Motion, run, target_ahead

REPO = Path(__file__).resolve().parents[3]
PEG = REPO / "profiles/scenarios/peg_insertion.yaml"
HOVER = Motion()


def hover_view(scene: Scene, yaw_rad: float, back_m: float = 0.0) -> np.ndarray:
    """T_world_cam of the mission camera at hover height at the take-off point, heading yaw."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = np.eye(4)
    T[:3, :3] = np.array([[-s, 0.0, c], [c, 0.0, s], [0.0, 1.0, 0.0]])
    T[:3, 3] = ((0.45 - back_m) * c, (0.45 - back_m) * s, -1.56)
    return T


@pytest.mark.parametrize("seed", [502, 511, 503])
def test_the_targets_block_scores_above_every_look_alike(seed: int) -> None:
    """Drawn scenes (dense look-alikes, off-axis targets, angled walls), views straight ahead and
    turned to the target: the hit on the hole has the most block evidence of all the blob hits."""
    sc = load_scenario(
        None, overrides=scenegen.scenario_data(scenegen.draw(seed, base=load_scenario(PEG)), PEG)
    )
    scene = Scene(sc.scene, seed=seed)
    blob = BlobDetector(load_profile(REPO / "profiles/sitl_mission.yaml").perception.detector.blob)
    cfg = BlockEvidenceConfig(enabled=True)
    hole = scene.hole_positions_world()[0]
    for yaw in (0.0, math.atan2(hole[1], hole[0])):
        img, truth = scene.render_rgb(hover_view(scene, yaw), t_s=0.05)
        t = truth.targets[0]
        hits = blob.find(img)
        dist = [math.hypot(d.u_px - t.uv_px[0], d.v_px - t.uv_px[1]) for d in hits]
        scores = [block_evidence(img, d.u_px, d.v_px, d.size_px, cfg) for d in hits]
        on_hole = [e for e, r in zip(scores, dist, strict=True) if r < 6.0]
        others = [e for e, r in zip(scores, dist, strict=True) if r >= 6.0]
        assert on_hole, "the blob detector finds the hole"
        assert len(others) >= 10  # plenty of look-alikes in view
        assert max(on_hole) >= 0.1 and max(on_hole) > max(others), (seed, yaw, on_hole, sorted(others)[-3:])


def frames_with_confidence(targets: list[tuple[np.ndarray, float]]):
    def frame(t: float, i: int) -> Detections3D:
        pts = tuple(
            TargetPoint(tuple(float(c) for c in HOVER.to_cam(t, p)[0]), True, 0.0, 0.0, conf)  # type: ignore[arg-type]
            for p, conf in targets
        )
        return Detections3D(t, i, pts)

    return frame


def test_identity_follows_the_block_off_the_axis_not_the_look_alike_ahead() -> None:
    aside = target_ahead(1.5, HOVER, offset_ey_m=0.6)  # ~22 deg off the optical axis
    ahead = target_ahead(1.5, HOVER)
    stream = frames_with_confidence([(aside, 0.7), (ahead, 0.05)])
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, selection="identity"))
    run(tr, HOVER, 3.0, stream)
    est = tr.predict(3.0)
    assert est.valid and float(np.linalg.norm(np.asarray(est.p_world_ned_m) - aside)) < 0.03
    assert est.chosen_by == "identity" and est.evidence == pytest.approx(0.7) and est.evidence_hits >= 10
    # the aim selection of before takes the look-alike the camera points at
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, selection="nearest_aim", aim_max_rad=0.06))
    run(tr, HOVER, 3.0, stream)
    assert float(np.linalg.norm(np.asarray(tr.predict(3.0).p_world_ned_m) - ahead)) < 0.03


def test_identity_follows_nothing_without_evidence_and_the_operator_still_chooses() -> None:
    a = target_ahead(1.5, HOVER, offset_ey_m=0.3)
    b = target_ahead(1.5, HOVER)
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, selection="identity", identity_min_evidence=0.3))
    run(tr, HOVER, 3.0, frames_with_confidence([(a, 0.1), (b, 0.0)]))
    assert tr.status().confirmed_tracks == 2
    assert not tr.predict(3.0).valid  # nothing looks like the target: follow nothing (ACQUIRE searches)
    other = next(e for e in tr.tracks() if float(np.linalg.norm(np.asarray(e.p_world_ned_m) - b)) < 0.03)
    assert tr.select(other.track_id)
    est = tr.predict(3.0)
    assert est.valid and est.track_id == other.track_id and est.chosen_by == "selected"


def _wall(level: float, seed: int = 3) -> np.ndarray:
    return np.clip(level + np.random.default_rng(seed).normal(0.0, 1.5, (200, 200)), 0.0, 255.0)


def _spot(img: np.ndarray, u: float, v: float, d_px: float, level: float) -> None:
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    img[np.hypot(xx - u, yy - v) <= d_px / 2] = level


def _camera(img: np.ndarray) -> np.ndarray:
    """The renderer's optics: blur, then sensor noise."""
    img = cv2.GaussianBlur(img, (0, 0), 1.0) + np.random.default_rng(4).normal(0.0, 1.0, img.shape)
    return np.clip(img, 0.0, 255.0).astype(np.uint8)


@pytest.mark.parametrize("edge_below_px", [4, 5, 6])
def test_a_dark_spot_beside_a_boards_border_is_no_block(edge_below_px: int) -> None:
    """A straight brightness edge just below a spot (a lit whiteboard's border against the wall)
    lights the outline's sides and corners with the spot's own rim: it scored as a clear block, and
    a plug remnant on the border of a glare-lit board was followed as the target (drawn scene of
    seed 9112). The edge carries on past the outline's corners; a block's outline does not."""
    img = _wall(200.0)
    img[: 100 + edge_below_px, :] += 37.0
    _spot(img, 100.0, 100.0, 4.0, 140.0)
    cfg = BlockEvidenceConfig(enabled=True)
    assert block_evidence(_camera(img), 100.0, 100.0, 4.6, cfg) < 0.1


def test_a_block_round_a_hole_lit_from_one_side_is_still_one() -> None:
    img = _wall(150.0)
    img[108:114, 88:114] = 90.0  # the block's hard shadow, below and to the right
    img[88:114, 108:114] = 90.0
    img[86:108, 86:108] = 225.0  # its light face, 22 px
    _spot(img, 97.0, 97.0, 6.0, 30.0)  # the hole
    cfg = BlockEvidenceConfig(enabled=True)
    assert block_evidence(_camera(img), 97.0, 97.0, 6.0, cfg) > 0.9
