"""Keyframe classical odometry: the switch rule, bounded error while hovering (against the
frame-to-frame odometry's growing one), consistency of the chained output, losing a frame, and the
UKF's keyframe measurement (clone held at the keyframe) on a hand-computed case, and the
evaluation tool's merge of recomputed rows."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flightd.vo.classical import ClassicalOdometry, rotvec_from_matrix
from flightd.vo.dataset import SEVEN_SCENES, RgbdFrame
from flightd.vo.estimator import RelativePose, RelativePoseEstimator
from flightd.vo.keyframe import KeyframeConfig, KeyframeOdometry, switch_reason
from flightd.vo.poses import relative_pose
from flightd.vo.synth import DepthNoise, RoomScene, T_world_cam_from_body
from flightd.vo.ukf import T_BODY_CAM_FORWARD, KeyframeFusion, VisualInertialUkf, exp_so3

INTR = SEVEN_SCENES.scaled(0.5)  # 320x240, as the flight-level evaluation
N_HOVER = 96


def _rot_deg(T: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(rotvec_from_matrix(T[:3, :3]))))


# -- switch rule ----------------------------------------------------------------------------------


def test_switch_rule_keeps_a_well_supported_keyframe_and_names_each_reason() -> None:
    cfg = KeyframeConfig(max_age_frames=10)
    T_small = np.eye(4)
    T_small[:3, 3] = [0.1, 0.0, 0.2]
    keep = switch_reason(cfg, 300, 500, 0.6, T_small, 3, (1e-8, 1.1e-8, 1.2e-8))
    assert keep == ""
    assert "inliers" in switch_reason(cfg, cfg.min_inliers - 1, 500, 0.6, T_small, 3)
    # Enough inliers in absolute terms, but a small share of the keyframe's corners: overlap lost.
    assert "keyframe corners" in switch_reason(cfg, 200, 800, 0.6, T_small, 3)
    assert "spread" in switch_reason(cfg, 300, 500, 0.05, T_small, 3)
    T_rot = np.eye(4)
    T_rot[:3, :3] = exp_so3(np.array([0.0, math.radians(cfg.max_rotation_deg + 1.0), 0.0]))
    assert "rotation" in switch_reason(cfg, 300, 500, 0.6, T_rot, 3)
    T_far = np.eye(4)
    T_far[:3, 3] = [0.0, 0.0, cfg.max_translation_m + 0.1]
    assert "baseline" in switch_reason(cfg, 300, 500, 0.6, T_far, 3)
    assert "age" in switch_reason(cfg, 300, 500, 0.6, T_small, 10)
    # The variance against the keyframe grew by more than one fresh pair's in one frame.
    assert "variance" in switch_reason(cfg, 300, 500, 0.6, T_small, 3, (1e-8, 2e-8, 3.5e-8))
    assert switch_reason(cfg, 300, 500, 0.6, T_small, 3, (1e-8, 2e-8, 2.5e-8)) == ""


# -- rendered sequences ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hover() -> list[RgbdFrame]:
    return hover_frames()


def hover_frames() -> list[RgbdFrame]:
    """A camera hovering with jitter (±2 cm, ±1 deg), Kinect-like depth noise."""
    scene = RoomScene(30_001, size_m=(8.0, 6.0, 3.0))
    centre = 0.5 * (scene.room_min_m + scene.room_max_m)
    assert scene.clearance_m(centre) > 0.5
    rng = np.random.default_rng(3)
    noise = DepthNoise(seed=3, sigma_mm_at_1m=1.5, invalid_fraction=0.02)
    frames = []
    for k in range(N_HOVER):
        p = centre + rng.uniform(-0.02, 0.02, 3)
        roll, pitch, yaw = np.radians(rng.uniform(-1.0, 1.0, 3)) + np.array([0.0, 0.0, 0.4])
        T = T_world_cam_from_body(p, roll, pitch, yaw)
        color, depth = scene.render(T, INTR, depth_noise=noise, noise_key=k)
        frames.append(RgbdFrame(k, color, depth, T))
    return frames


def _chain(
    est: RelativePoseEstimator, frames: list[RgbdFrame]
) -> tuple[list[np.ndarray], list[RelativePose]]:
    """Integrated T_world_cam per frame from the true first pose, as the flight evaluation does."""
    T = frames[0].T_world_cam.copy()
    poses, results = [T.copy()], []
    for prev, curr in itertools.pairwise(frames):
        r = est.estimate(prev, curr, INTR)
        results.append(r)
        if r.ok:
            T = T @ r.T_prev_curr
        poses.append(T.copy())
    return poses, results


def test_hover_error_stays_bounded_where_frame_to_frame_grows(hover: list[RgbdFrame]) -> None:
    # Given a hovering camera, When both odometries are chained over the sequence, Then the
    # keyframe odometry keeps the first keyframe (one detection) and its error does not grow
    # with the frame count, while the frame-to-frame chain's does.
    kf = KeyframeOdometry()
    kf_poses, kf_results = _chain(kf, hover)
    f2f_poses, _ = _chain(ClassicalOdometry(), hover)
    assert all(r.ok and r.keyframe_index == 0 and not r.new_keyframe for r in kf_results)
    assert kf.detections == 1 and kf.switches == 0

    def errors(poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        rel = [relative_pose(f.T_world_cam, T) for f, T in zip(hover, poses, strict=True)]
        return np.array([_rot_deg(E) for E in rel]), np.array([1e3 * np.linalg.norm(E[:3, 3]) for E in rel])

    kf_rot, kf_mm = errors(kf_poses)
    f2f_rot, f2f_mm = errors(f2f_poses)
    late = slice(N_HOVER - 16, N_HOVER)
    # Keyframe: every pose is one measurement from the first frame, so late frames are no worse
    # than early ones (the margin covers the scatter of a single measurement).
    assert kf_rot[late].mean() < 2.0 * kf_rot[1:9].mean() + 0.005, (kf_rot[1:9], kf_rot[late])
    # Frame-to-frame: ~N_HOVER chained pairs; its late error is several times the keyframe's.
    assert f2f_rot[late].mean() > 2.5 * kf_rot[late].mean(), (f2f_rot[late], kf_rot[late])
    assert f2f_mm[late].mean() > 2.5 * kf_mm[late].mean(), (f2f_mm[late], kf_mm[late])


@pytest.fixture(scope="module")
def sweep() -> list[RgbdFrame]:
    """A camera panning at 10 deg/s and moving at 0.4 m/s, 7.5 fps: keyframes must switch."""
    scene = RoomScene(30_002, size_m=(8.0, 6.0, 3.0))
    p0 = 0.5 * (scene.room_min_m + scene.room_max_m)
    frames = []
    for k in range(30):
        t = k / 7.5
        p = p0 + np.array([0.4 * t * 0.3, 0.4 * t, 0.0])
        assert scene.clearance_m(p) > 0.3
        T = T_world_cam_from_body(p, 0.0, 0.0, math.radians(10.0 * t))
        color, depth = scene.render(T, INTR)
        frames.append(RgbdFrame(k, color, depth, T))
    return frames


def test_chained_output_equals_the_keyframe_pose_times_the_measurement(sweep: list[RgbdFrame]) -> None:
    # The consumer's chain holds exactly T_world_kf T_kf_curr (no per-frame accumulation).
    kf = KeyframeOdometry(keyframe=KeyframeConfig(max_age_frames=6))
    poses, results = _chain(kf, sweep)
    assert kf.switches >= 3
    kf_pose = {0: poses[0]}
    for k, r in enumerate(results, start=1):
        assert r.ok and r.keyframe_index in kf_pose and r.T_kf_curr is not None
        np.testing.assert_allclose(poses[k], kf_pose[r.keyframe_index] @ r.T_kf_curr, atol=1e-9)
        # The measurement against the keyframe is accurate (true relative pose).
        true = relative_pose(sweep[r.keyframe_index].T_world_cam, sweep[k].T_world_cam)
        assert _rot_deg(np.linalg.inv(true) @ r.T_kf_curr) < 0.1
        if r.new_keyframe:
            kf_pose[k] = poses[k]


def test_a_bad_frame_keeps_the_keyframe(sweep: list[RgbdFrame]) -> None:
    frames = list(sweep[:8])
    blank = RgbdFrame(4, np.zeros_like(frames[4].color), frames[4].depth_mm, frames[4].T_world_cam)
    frames[4] = blank
    kf = KeyframeOdometry(keyframe=KeyframeConfig(max_age_frames=0, max_variance_growth=0.0))
    poses, results = _chain(kf, frames)
    assert not results[3].ok  # the pair (3, blank 4)
    # Frame 5 is measured against the old keyframe 0 again (the blank frame did not break it).
    assert results[4].ok and results[4].keyframe_index == 0 and not results[4].new_keyframe
    true = relative_pose(frames[0].T_world_cam, frames[5].T_world_cam)
    np.testing.assert_allclose(poses[5], poses[0] @ results[4].T_kf_curr, atol=1e-9)
    assert _rot_deg(np.linalg.inv(relative_pose(frames[0].T_world_cam, poses[5])) @ true) < 0.1


# -- UKF keyframe measurement ---------------------------------------------------------------------


def _yaw_deg(T: np.ndarray) -> float:
    return math.degrees(math.atan2(T[1, 0], T[0, 0]))


def _rel(yaw_deg: float) -> RelativePose:
    # A rotation about the camera's y axis (down) is a yaw of the FRD body (z down).
    T = np.eye(4)
    T[:3, :3] = exp_so3(np.array([0.0, math.radians(yaw_deg), 0.0]))
    return RelativePose(
        T, np.eye(6) * 1e-12, 300, True, keyframe_index=0, T_kf_curr=T, kf_covariance_6x6=np.eye(6) * 1e-12
    )


def test_ukf_keyframe_measurements_refer_to_the_keyframe_not_the_previous_frame() -> None:
    # Hand-computed case: a level vehicle at rest (gyro 0, accel -g), keyframe at frame 0 with yaw 0.
    # Frame 1 and frame 2 both measure a 0.2 deg yaw against keyframe 0: the vehicle turned 0.2 deg
    # and then held still, so the yaw after frame 2 is 0.2 deg. (Frame-to-frame semantics, i.e.
    # re-cloning every frame, would read the second one as a further 0.2 deg: 0.4 deg.)
    ukf = VisualInertialUkf(T_BODY_CAM_FORWARD)
    ukf.initialize(np.eye(4), np.zeros(3))
    fusion = KeyframeFusion(ukf)
    fusion.start(0)
    dt = 1.0 / 75.0
    yaws = []
    for k in (1, 2):
        for _ in range(10):
            ukf.predict_imu(np.zeros(3), np.array([0.0, 0.0, -9.80665]), dt)
        assert fusion.update(k, _rel(0.2)) is True
        yaws.append(_yaw_deg(ukf.state().T_world_body))
    assert yaws[0] == pytest.approx(0.2, abs=0.01)
    assert yaws[1] == pytest.approx(0.2, abs=0.01)
    # A new keyframe at frame 3: later measurements refer to it.
    for _ in range(10):
        ukf.predict_imu(np.zeros(3), np.array([0.0, 0.0, -9.80665]), dt)
    r = _rel(0.2)
    assert fusion.update(3, RelativePose(**{**r.__dict__, "new_keyframe": True})) is True
    assert fusion.clone_index == 3
    for _ in range(10):
        ukf.predict_imu(np.zeros(3), np.array([0.0, 0.0, -9.80665]), dt)
    r4 = _rel(0.1)
    assert fusion.update(4, RelativePose(**{**r4.__dict__, "keyframe_index": 3})) is True
    assert _yaw_deg(ukf.state().T_world_body) == pytest.approx(0.3, abs=0.015)


# -- evaluate_vo --merge-into ---------------------------------------------------------------------


def test_merge_into_replaces_only_the_recomputed_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flightd.vo import flighteval
    from flightd.vo.evaluate import EvalConfig

    from ..tool_loader import load_tool

    tool = load_tool("evaluate_vo", "evaluate_vo_merge_test")

    def row(y: float) -> dict:
        return {
            "roll_deg": 0.05,
            "pitch_deg": 0.06,
            "yaw_deg": y,
            "evo": {"ate_rmse_m": None, "rpe_1m_trans_rmse_m": None},
            "ms_per_frame": 1.0,
        }

    common = {"n_flights": 1, "duration_s": 600.0, "camera_fps_evaluated": 7.5, "imu_rate_hz": 75.0}
    base = {
        "metric": "m",
        "flights": [{"index": 0}],
        "config": {**common, "fuse": ["classical"], "flight": {"segment_len_m": [0.8, 3.0]}},
        "rows": {"classical": row(0.9), "ukf_classical": row(0.7), "imu_only": row(10.0)},
    }
    base["comparison"] = flighteval.paper_comparison(base["rows"])
    doc_path = tmp_path / "vo_eval.json"
    doc_path.write_text(json.dumps({"flight_level": base, "beats_paper_like_for_like": {}}))
    new = {
        "metric": "m",
        "flights": [{"index": 0}],
        # tuples as the evaluation builds them; the JSON holds lists: still the same configuration
        "config": {**common, "fuse": ["classical_kf"], "flight": {"segment_len_m": (0.8, 3.0)}},
        "rows": {"classical_kf": row(0.5), "ukf_classical_kf": row(0.3)},
        "flight_wall_s": [1.0],
    }
    monkeypatch.setattr(flighteval, "evaluate_flights", lambda *a, **k: new)
    cfg = replace(EvalConfig(), estimators=("classical_kf",))
    assert tool.merge_flight_rows(cfg, tmp_path, doc_path, ["--merge-into", str(doc_path)]) == 0
    doc = json.loads(doc_path.read_text())
    fl = doc["flight_level"]
    assert set(fl["rows"]) == {"classical", "ukf_classical", "imu_only", "classical_kf", "ukf_classical_kf"}
    assert fl["rows"]["classical"]["yaw_deg"] == 0.9  # kept
    assert fl["recomputed"][-1]["rows"] == ["classical_kf", "ukf_classical_kf"]
    # The beats flag only on like-for-like rows (the UKF rows, against paper_ukf 0.19 / 0.34 / 0.47).
    assert doc["beats_paper_like_for_like"] == {
        "ukf_classical": {"paper_row": "paper_ukf", "beats": False},
        "ukf_classical_kf": {"paper_row": "paper_ukf", "beats": True},
    }
    assert "beats_like_for_like" not in fl["comparison"]["classical_kf"]
    # Another configuration is not like for like: refused, the file unchanged.
    monkeypatch.setattr(flighteval, "evaluate_flights", lambda *a, **k: {**new, "config": {"n_flights": 2}})
    before = doc_path.read_text()
    with pytest.raises(SystemExit, match="not like for like"):
        tool.merge_flight_rows(cfg, tmp_path, doc_path, [])
    assert doc_path.read_text() == before
