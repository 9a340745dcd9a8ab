"""Choosing the target by what identifies it: the block round the hole (flightd.tracking.identity)
scores the target's detections above every look-alike's in simulated views, and the tracker's
`identity` selection follows the track with that evidence wherever it is in view, not the one the
camera points at; an operator's choice still wins."""

from __future__ import annotations

import math
from pathlib import Path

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
