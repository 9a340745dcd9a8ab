"""Synthetic room renderer and trajectories of flightd.vo.synth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from flightd.vo.dataset import SEVEN_SCENES, Intrinsics
from flightd.vo.poses import relative_pose, rotation_angle_rad
from flightd.vo.synth import (
    Box,
    DepthNoise,
    RoomScene,
    T_body_cam_forward,
    T_world_cam_from_body,
    random_trajectory,
    render_sequence,
    waypoint_trajectory,
)

QVGA = SEVEN_SCENES.scaled(0.5)


@pytest.fixture(scope="module")
def room() -> RoomScene:
    return RoomScene(seed=3)


@pytest.fixture(scope="module")
def empty_room() -> RoomScene:
    return RoomScene(seed=4, size_m=(8.0, 6.0, 3.0), boxes=[])


def test_forward_camera_mount_axes() -> None:
    # Given a level body yawed to east (90 degrees)
    T = T_world_cam_from_body([1, 2, -1], 0.0, 0.0, math.pi / 2)
    R = T[:3, :3]
    # Then the optical axis (cam z) points east, cam x south (body right), cam y down
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, -1])
    assert np.linalg.det(T_body_cam_forward()[:3, :3]) == pytest.approx(1.0)


def _world_rays(T: np.ndarray, intr: Intrinsics) -> np.ndarray:
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], axis=-1)
    return d_cam @ T[:3, :3].T


def test_depth_matches_analytic_plane_distance(empty_room: RoomScene) -> None:
    # Given a camera at (2, 3, -1.5) yawed 25 degrees and pitched 10 degrees down, facing the north wall x = 8
    p = np.array([2.0, 3.0, -1.5])
    T = T_world_cam_from_body(p, 0.0, math.radians(-10), math.radians(25))
    _, depth_mm = empty_room.render(T, QVGA)
    # When each ray's z-depth to the wall x = 8 is computed analytically (t with d_cam.z = 1)
    d = _world_rays(T, QVGA)
    t_wall = (8.0 - p[0]) / d[..., 0]
    hit_y = p[1] + t_wall * d[..., 1]
    hit_z = p[2] + t_wall * d[..., 2]
    on_wall = (hit_y > 0.05) & (hit_y < 5.95) & (hit_z > -2.95) & (hit_z < -0.05)
    assert on_wall.mean() > 0.25
    # Then rendered depth agrees to the millimetre rounding on every pixel of that wall
    err = np.abs(depth_mm[on_wall].astype(float) - 1000 * t_wall[on_wall])
    assert err.max() <= 0.51 + 1e-3 * t_wall[on_wall].max()  # rounding + float32 ray directions
    # And the floor (z = 0) below the wall is hit where the analytic floor distance is shorter
    t_floor = (0.0 - p[2]) / d[..., 2]
    floor = (d[..., 2] > 0) & (t_floor < t_wall - 0.05) & (p[0] + t_floor * d[..., 0] < 7.95)
    floor &= (p[1] + t_floor * d[..., 1] > 0.05) & (p[1] + t_floor * d[..., 1] < 5.95)
    assert floor.sum() > 1000
    assert np.abs(depth_mm[floor] - 1000 * t_floor[floor]).max() <= 1.5


def test_fronto_parallel_wall_has_constant_depth(empty_room: RoomScene) -> None:
    T = T_world_cam_from_body([5.0, 3.0, -1.5], 0.0, 0.0, 0.0)  # 3 m from the north wall, level
    _, depth_mm = empty_room.render(T, QVGA)
    centre = depth_mm[60:180, 80:240]
    assert (centre == 3000).all()


def test_box_occludes_wall(empty_room: RoomScene) -> None:
    # Given a crate 2 m in front of the camera in the same room
    box = Box((4.0, 2.5, -2.0), (4.5, 3.5, 0.0))
    scene = RoomScene(seed=4, boxes=[box])
    T = T_world_cam_from_body([2.0, 3.0, -1.5], 0.0, 0.0, 0.0)
    _, depth_mm = scene.render(T, QVGA)
    _, depth_empty = empty_room.render(T, QVGA)
    # Then the centre sees the crate's near face at 2 m, the edges still the wall at 6 m
    assert depth_mm[120, 160] == 2000
    assert depth_empty[120, 160] == 6000
    assert depth_mm[120, 5] == depth_empty[120, 5]
    # And the crate covers its projected width: 1 m at 2 m with f = 292.5 is ~146 px
    row = depth_mm[120]
    assert abs(int((row == 2000).sum()) - 146) <= 2


def test_render_is_deterministic_under_seed(room: RoomScene) -> None:
    T = T_world_cam_from_body([2.0, 2.0, -1.2], 0.02, -0.05, 0.7)
    a = room.render(T, QVGA)
    b = RoomScene(seed=3).render(T, QVGA)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = RoomScene(seed=99, boxes=room.boxes).render(T, QVGA)
    assert np.mean(a[0] != c[0]) > 0.5  # another seed, another texture


def test_textures_have_enough_orb_features(room: RoomScene) -> None:
    orb = cv2.ORB_create(nfeatures=1000)
    poses = random_trajectory(np.random.default_rng(0), 90, 30.0, scene=room)
    counts = []
    for T in poses[::30]:
        color, _ = room.render(T, SEVEN_SCENES)
        counts.append(len(orb.detect(cv2.cvtColor(color, cv2.COLOR_RGB2GRAY), None)))
    assert min(counts) > 200, counts


def test_gain_and_depth_noise(room: RoomScene) -> None:
    T = T_world_cam_from_body([2.0, 2.0, -1.2], 0.0, 0.0, 0.3)
    c1, d1 = room.render(T, QVGA)
    c2, _ = room.render(T, QVGA, gain=0.5)
    assert abs(c2.mean() - 0.5 * c1.mean()) < 1.0
    noise = DepthNoise(seed=7, sigma_mm_at_1m=3.0, invalid_fraction=0.1)
    _, n1 = room.render(T, QVGA, depth_noise=noise, noise_key=1)
    _, n1b = room.render(T, QVGA, depth_noise=noise, noise_key=1)
    _, n2 = room.render(T, QVGA, depth_noise=noise, noise_key=2)
    np.testing.assert_array_equal(n1, n1b)
    assert not np.array_equal(n1, n2)
    invalid = n1 == 65535
    assert 0.08 < invalid.mean() < 0.12
    assert (d1 != 65535).all()
    resid = n1[~invalid].astype(float) - d1[~invalid]
    z_m = d1[~invalid] / 1000.0
    assert 0.8 < np.std(resid / (3.0 * z_m**2)) < 1.2


def test_random_trajectory_is_smooth_and_keeps_clearance(room: RoomScene) -> None:
    fps = 30.0
    poses = random_trajectory(
        np.random.default_rng(11), 900, fps, (0.3, 1.0), (-0.5, 0.5), scene=room, margin_m=0.5
    )
    assert poses.shape == (900, 4, 4)
    p = poses[:, :3, 3]
    # Clearance from walls, floor, ceiling and obstacles
    assert min(room.clearance_m(x) for x in p) >= 0.5
    # Speeds within range (plus the per-step slack), smooth acceleration
    v = np.diff(p, axis=0) * fps
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= 1.0 + 1e-9
    acc = np.linalg.norm(np.diff(v, axis=0) * fps, axis=1)
    assert acc.max() < 10.0
    # Rotation per frame at most the yaw-rate bound plus small tilt changes
    rel = relative_pose(poses[:-1], poses[1:])
    assert max(rotation_angle_rad(T) for T in rel) * fps < 1.0
    # Looking roughly horizontally: the optical axis stays within the tilt bound of the horizon
    elev = np.degrees(np.arcsin(np.abs(poses[:, 2, 2])))
    assert elev.max() <= 12.0 + 1e-6
    # It moves around the room, not just hovering
    assert np.ptp(p[:, 0]) > 1.5 or np.ptp(p[:, 1]) > 1.5


def test_random_trajectory_is_deterministic() -> None:
    kw = dict(bounds_min_m=[0, 0, -3], bounds_max_m=[5, 4, 0])
    a = random_trajectory(np.random.default_rng(5), 60, 30.0, **kw)
    b = random_trajectory(np.random.default_rng(5), 60, 30.0, **kw)
    c = random_trajectory(np.random.default_rng(6), 60, 30.0, **kw)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(ValueError, match="margin"):
        random_trajectory(
            np.random.default_rng(5), 10, 30.0, bounds_min_m=[0, 0, -1], bounds_max_m=[5, 4, 0], margin_m=0.5
        )


def test_waypoint_trajectory_follows_path() -> None:
    wps = [[1.0, 1.0, -1.5], [4.0, 1.0, -1.5], [4.0, 3.0, -1.0]]
    fps, speed = 30.0, 0.9
    poses = waypoint_trajectory(wps, speed, fps, "path", max_yaw_rate_radps=2.0)
    p = poses[:, :3, 3]
    np.testing.assert_allclose(p[0], wps[0])
    np.testing.assert_allclose(p[-1], wps[-1])
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    # Constant arc-length steps (a chord across the corner is slightly shorter; the last step is the remainder)
    assert np.all(step[:-1] > 0.99 * speed / fps - 1e-3) and np.all(step <= speed / fps + 1e-12)
    total = 3.0 + math.hypot(2.0, 0.5)
    assert len(poses) == math.ceil(total / (speed / fps)) + 1
    # Facing east-ward travel (+x) first, then turned toward +y within the yaw-rate limit
    np.testing.assert_allclose(poses[0, :3, 2], [1, 0, 0], atol=1e-12)
    assert poses[-1, 1, 2] > 0.99
    yaw = np.unwrap(np.arctan2(poses[:, 1, 2], poses[:, 0, 2]))
    assert np.abs(np.diff(yaw)).max() <= 2.0 / fps + 1e-9
    fixed = waypoint_trajectory(wps, speed, fps, "fixed", yaw_rad=0.5)
    np.testing.assert_allclose(np.arctan2(fixed[:, 1, 2], fixed[:, 0, 2]), 0.5)


def test_render_sequence_yields_frames(room: RoomScene) -> None:
    intr = Intrinsics(80, 60, 73.0, 73.0, 39.5, 29.5)
    poses = waypoint_trajectory([[1, 1, -1.5], [2, 1, -1.5]], 1.0, 10.0)
    frames = list(render_sequence(room, poses, intr))
    assert [f.index for f in frames] == list(range(len(poses)))
    assert frames[0].color.shape == (60, 80, 3) and frames[0].depth_mm.dtype == np.uint16
    np.testing.assert_array_equal(frames[-1].T_world_cam, poses[-1])


def test_obstacles_that_do_not_fit_are_counted() -> None:
    small = RoomScene(seed=0, size_m=(2.2, 2.2, 2.0), n_crates=2, n_pillars=1)
    assert small.boxes == () and small.boxes_not_placed == 3
    big = RoomScene(seed=0, n_crates=2, n_pillars=1)
    assert len(big.boxes) + big.boxes_not_placed == 3 and len(big.boxes) >= 2
    for b in big.boxes:  # clear of the walls by 1 m, standing on the floor
        assert b.min_m[0] >= 1.0 and b.max_m[0] <= 7.0 and b.min_m[1] >= 1.0 and b.max_m[1] <= 5.0
        assert b.max_m[2] == 0.0


def test_rendered_frames_give_back_the_true_motion_by_pnp(room: RoomScene) -> None:
    # Given two frames 5 apart on a random flight, rendered at 320x240
    poses = random_trajectory(np.random.default_rng(2), 40, 30.0, (0.6, 1.0), scene=room)
    Ta, Tb = poses[20], poses[25]
    (ca, da), (cb, _) = room.render(Ta, QVGA), room.render(Tb, QVGA)
    # When ORB features of frame a are back-projected with its depth and PnP-matched in frame b
    orb = cv2.ORB_create(nfeatures=1500)
    ka, desc_a = orb.detectAndCompute(cv2.cvtColor(ca, cv2.COLOR_RGB2GRAY), None)
    kb, desc_b = orb.detectAndCompute(cv2.cvtColor(cb, cv2.COLOR_RGB2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(desc_a, desc_b)
    uv_a = np.array([ka[m.queryIdx].pt for m in matches])
    uv_b = np.array([kb[m.trainIdx].pt for m in matches])
    z_m = da[np.round(uv_a[:, 1]).astype(int), np.round(uv_a[:, 0]).astype(int)] / 1000.0
    K = QVGA.K
    p_a = np.column_stack(
        [(uv_a[:, 0] - K[0, 2]) * z_m / K[0, 0], (uv_a[:, 1] - K[1, 2]) * z_m / K[1, 1], z_m]
    )
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(p_a, uv_b, K, None, reprojectionError=2.0)
    assert ok and len(inliers) > 50
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_b_a[:3, 3] = tvec.ravel()
    # Then it is the ground-truth motion: T_b_a = inv(T_world_b) T_world_a
    T_true = relative_pose(Tb, Ta)
    assert np.linalg.norm(T_b_a[:3, 3] - T_true[:3, 3]) < 0.01  # metres, of a ~0.15 m move
    assert math.degrees(rotation_angle_rad(T_b_a[:3, :3].T @ T_true[:3, :3])) < 0.3
    assert np.linalg.norm(T_true[:3, 3]) > 0.05
