"""Classical RGBD odometry (GFTT + KLT + PnP) on rendered frames with known motion, bad frames, and
programmer errors."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from flightd.vo.classical import ClassicalConfig, ClassicalOdometry
from flightd.vo.dataset import SEVEN_SCENES, RgbdFrame
from flightd.vo.estimator import RelativePoseEstimator
from flightd.vo.poses import angle_errors_deg, relative_pose
from flightd.vo.synth import RoomScene, T_world_cam_from_body, random_trajectory, render_sequence

INTR = SEVEN_SCENES
N_FRAMES = 8


@pytest.fixture(scope="module")
def frames() -> list[RgbdFrame]:
    scene = RoomScene(11, size_m=(4.0, 4.0, 2.5))
    poses = random_trajectory(
        np.random.default_rng(5), N_FRAMES, 30.0, speed_range_mps=(0.6, 1.0), scene=scene
    )
    return list(render_sequence(scene, poses, INTR))


def _true(prev: RgbdFrame, curr: RgbdFrame) -> np.ndarray:
    return relative_pose(prev.T_world_cam, curr.T_world_cam)


def test_is_a_relative_pose_estimator() -> None:
    assert isinstance(ClassicalOdometry(), RelativePoseEstimator)


def test_known_motion_is_recovered_within_paper_bounds(frames: list[RgbdFrame]) -> None:
    # Given a rendered flight at 0.6-1 m/s, When each frame pair is estimated in order,
    # Then rotation beats the paper's VbPET (0.07 / 0.18 / 0.31 deg mean) and translation is < 3 mm.
    vo = ClassicalOdometry()
    errs, t_errs = [], []
    for prev, curr in itertools.pairwise(frames):
        r = vo.estimate(prev, curr, INTR)
        assert r.ok, r.reason
        T_true = _true(prev, curr)
        assert np.linalg.norm(T_true[:3, 3]) > 0.01  # the test has real motion to recover
        errs.append(angle_errors_deg(r.T_prev_curr, T_true))
        t_errs.append(float(np.linalg.norm(r.T_prev_curr[:3, 3] - T_true[:3, 3])))
        assert r.inliers >= 100
    errs_deg = np.array(errs)
    assert np.all(errs_deg.mean(axis=0) < (0.02, 0.05, 0.08)), errs_deg.mean(axis=0)
    assert errs_deg.max() < 0.2
    assert max(t_errs) < 0.003, t_errs
    # One detection per frame: the previous frame's corners come from the cache.
    assert vo.detections == N_FRAMES


def test_covariance_is_symmetric_positive_definite_and_plausible(frames: list[RgbdFrame]) -> None:
    r = ClassicalOdometry().estimate(frames[0], frames[1], INTR)
    assert r.ok and r.covariance_6x6 is not None
    C = r.covariance_6x6
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C, C.T, atol=1e-18)
    w = np.linalg.eigvalsh(C)
    assert w.min() > 0
    # A sub-millimetre, hundredth-of-a-degree estimate: σ between 1 µm and 1 cm, 1e-6 and 1e-2 rad.
    sig = np.sqrt(np.diag(C))
    assert np.all((sig[:3] > 1e-6) & (sig[:3] < 1e-2)), sig
    assert np.all((sig[3:] > 1e-6) & (sig[3:] < 1e-2)), sig


def test_same_frame_gives_identity(frames: list[RgbdFrame]) -> None:
    r = ClassicalOdometry().estimate(frames[2], frames[2], INTR)
    assert r.ok
    np.testing.assert_allclose(r.T_prev_curr, np.eye(4), atol=1e-4)


def test_out_of_order_pairs_do_not_use_a_stale_cache(frames: list[RgbdFrame]) -> None:
    vo = ClassicalOdometry()
    assert vo.estimate(frames[0], frames[1], INTR).ok
    # Given the cache holds frame 1, When the pair (3, 4) comes next, Then frame 3 is detected afresh.
    r = vo.estimate(frames[3], frames[4], INTR)
    assert r.ok
    assert max(angle_errors_deg(r.T_prev_curr, _true(frames[3], frames[4]))) < 0.05
    assert vo.detections == 4
    vo.reset()
    assert vo.estimate(frames[4], frames[5], INTR).ok
    assert vo.detections == 6


def _with(frame: RgbdFrame, *, color: np.ndarray | None = None, depth: np.ndarray | None = None) -> RgbdFrame:
    return RgbdFrame(
        frame.index + 1000,
        frame.color if color is None else color,
        frame.depth_mm if depth is None else depth,
        frame.T_world_cam,
    )


@pytest.mark.parametrize("invalid_mm", [0, 65535])
def test_invalid_depth_everywhere_fails_softly(frames: list[RgbdFrame], invalid_mm: int) -> None:
    bad = _with(frames[0], depth=np.full_like(frames[0].depth_mm, invalid_mm))
    r = ClassicalOdometry().estimate(bad, frames[1], INTR)
    assert not r.ok
    assert "corners" in r.reason
    np.testing.assert_array_equal(r.T_prev_curr, np.eye(4))


def test_blank_images_fail_softly(frames: list[RgbdFrame]) -> None:
    blank = _with(frames[0], color=np.zeros_like(frames[0].color))
    vo = ClassicalOdometry()
    assert not vo.estimate(blank, frames[1], INTR).ok
    # A blank current frame: corners of prev cannot be tracked into it.
    r = vo.estimate(frames[0], _with(frames[1], color=np.full_like(frames[1].color, 128)), INTR)
    assert not r.ok and "track" in r.reason, r.reason


def test_texture_in_one_small_patch_is_degenerate(frames: list[RgbdFrame]) -> None:
    # Given texture only in the most textured 64x64 px block (1.3 % of the image), Then the pose is
    # refused as degenerate (the inliers span too little of the image to fix the pose).
    g = frames[0].color.mean(axis=2)
    energy = np.abs(np.diff(g, axis=1))[:-1, :] + np.abs(np.diff(g, axis=0))[:, :-1]
    best, v0, u0 = -1.0, 0, 0
    for v in range(32, 480 - 96, 16):
        for u in range(32, 640 - 96, 16):
            e = float(energy[v : v + 64, u : u + 64].sum())
            if e > best:
                best, v0, u0 = e, v, u

    def patch_only(f: RgbdFrame) -> RgbdFrame:
        c = np.full_like(f.color, 120)
        c[v0 : v0 + 64, u0 : u0 + 64] = f.color[v0 : v0 + 64, u0 : u0 + 64]
        return _with(f, color=c)

    # Dense corners and low minimum counts, so the patch passes every count check.
    vo = ClassicalOdometry(ClassicalConfig(corner_min_distance_px=2, min_tracks=6, min_inliers=6))
    r = vo.estimate(patch_only(frames[0]), patch_only(frames[1]), INTR)
    assert not r.ok
    assert "degenerate" in r.reason, r.reason


def test_depth_holes_are_tolerated(frames: list[RgbdFrame]) -> None:
    # 30 % random dropouts in the previous depth: fewer points, same accuracy.
    rng = np.random.default_rng(0)
    d = frames[0].depth_mm.copy()
    d[rng.random(d.shape) < 0.3] = 65535
    r = ClassicalOdometry().estimate(_with(frames[0], depth=d), frames[1], INTR)
    assert r.ok, r.reason
    assert max(angle_errors_deg(r.T_prev_curr, _true(frames[0], frames[1]))) < 0.05


def test_wrong_dtypes_and_shapes_raise(frames: list[RgbdFrame]) -> None:
    f = frames[0]
    vo = ClassicalOdometry()
    float_depth = SimpleNamespace(
        index=0, color=f.color, depth_mm=f.depth_mm.astype(np.float32), T_world_cam=f.T_world_cam
    )
    with pytest.raises(ValueError, match=r"depth_mm: expected a uint16"):
        vo.estimate(float_depth, f, INTR)  # type: ignore[arg-type]
    float_color = SimpleNamespace(
        index=0, color=f.color.astype(np.float32), depth_mm=f.depth_mm, T_world_cam=f.T_world_cam
    )
    with pytest.raises(ValueError, match=r"color: expected a uint8"):
        vo.estimate(f, float_color, INTR)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"expected color and depth of 240x320"):
        vo.estimate(f, frames[1], INTR.scaled(0.5))


@pytest.mark.parametrize(("blur_px", "should_pass"), [(1.0, True), (0.0, False)])
def test_chained_lateral_motion_has_small_scale_drift(blur_px: float, should_pass: bool) -> None:
    # Given 45 frames sliding sideways at 0.5 m/s past a wall 2-4 m away (the flight's worst case),
    # When the odometry is chained, Then the travelled distance is short by less than 0.45 %; without
    # the pre-blur, pixel locking on the aliased texture makes it ~0.6 % (measured 0.29 % and 0.64 %).
    scene = RoomScene(7, n_pillars=0)
    poses = [
        T_world_cam_from_body(np.array([3.0 + 0.5 * k / 30.0, 2.0, -1.5]), 0.0, 0.0, np.pi / 2)
        for k in range(45)
    ]
    frames = [RgbdFrame(k, *scene.render(T, INTR), T) for k, T in enumerate(poses)]
    vo = ClassicalOdometry(ClassicalConfig(pre_blur_sigma_px=blur_px))
    T = poses[0].copy()
    for prev, curr in itertools.pairwise(frames):
        r = vo.estimate(prev, curr, INTR)
        assert r.ok
        T = T @ r.T_prev_curr
    travelled_m = float(np.linalg.norm(poses[-1][:3, 3] - poses[0][:3, 3]))
    shortfall = float(np.linalg.norm(T[:3, 3] - poses[-1][:3, 3])) / travelled_m
    assert (shortfall < 0.0045) == should_pass, shortfall
