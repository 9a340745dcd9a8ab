"""Full fusion: ToF cloud -> artificial depth image in the RGB frame, against analytic planes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.msgs import Detection2D, Detections, ToFFrame, WallPlane
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import (
    THESIS_OUTPUT_PX,
    DepthFusion,
    FusionConfig,
    bilinear_nan,
    lift_detections,
    lift_on_plane,
    resized_camera,
    synthetic_wall_cloud,
)
from flightd.perception.extrinsics import RigExtrinsics, apply_T, inv_T, make_T, transform_plane

CAM = KannalaBrandtCamera.thesis()
RIG = RigExtrinsics()


def body_wall(distance_m: float, yaw_deg: float) -> tuple[np.ndarray, float]:
    """A vertical wall `distance_m` ahead of the body, turned `yaw_deg`; normal towards the vehicle."""
    y = math.radians(yaw_deg)
    return np.array([-math.cos(y), -math.sin(y), 0.0]), distance_m


def tof_cloud(n_body: np.ndarray, d_body: float, seed: int, **kw: object) -> np.ndarray:
    n_tof, d_tof = transform_plane(n_body, d_body, inv_T(RIG.T_body_tof()))
    return synthetic_wall_cloud(n_tof, d_tof, rng=np.random.default_rng(seed), **kw)  # type: ignore[arg-type]


def analytic_depth(camera: KannalaBrandtCamera, n_cam: np.ndarray, d_cam: float) -> np.ndarray:
    """Z of every pixel centre of `camera` on the plane (ray-plane intersection, tested separately)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    p, ok = lift_on_plane(WallPlane(0.0, tuple(n_cam), d_cam, 1.0, True), camera, uv)
    return np.where(ok, p[:, 2], np.nan).reshape(camera.height, camera.width)


def wall_in_cam(n_body: np.ndarray, d_body: float, angle_rad: float) -> tuple[np.ndarray, float]:
    return transform_plane(n_body, d_body, inv_T(RIG.T_body_cam(angle_rad)))


@pytest.mark.parametrize("size", [THESIS_OUTPUT_PX, (160, 120)])
@pytest.mark.parametrize("nan_blobs", [False, True])
def test_fused_depth_matches_the_analytic_plane(size: tuple[int, int], nan_blobs: bool) -> None:
    # Given a 640x480 ToF cloud (1 % noise, 15 % NaN) of a wall 1.2 m ahead, turned 20 deg
    n_body, d_body = body_wall(1.2, 20.0)
    cloud = tof_cloud(n_body, d_body, seed=1, nan_fraction=0.15, nan_blobs=nan_blobs)
    fusion = DepthFusion(FusionConfig(width_px=size[0], height_px=size[1]), CAM, RIG)
    # When it is fused at tilt 0
    fused = fusion.fuse(ToFFrame(3.0, 1, cloud), 0.0)
    # Then the depth image covers the view and is within 2 mm (median) of the true wall, unbiased
    assert fused.valid and fused.t_s == 3.0
    assert fused.depth_m.shape == (size[1], size[0]) and fused.depth_m.dtype == np.float32
    truth = analytic_depth(fusion.camera, *wall_in_cam(n_body, d_body, 0.0))
    err = fused.depth_m - truth
    known = np.isfinite(err)
    assert known.mean() > 0.9
    assert np.median(np.abs(err[known])) < 0.002
    assert abs(np.mean(err[known])) < 0.001
    assert np.percentile(np.abs(err[known]), 95) < 0.008


def test_arm_tilt_moves_the_depth_with_the_geometry() -> None:
    # Given one ToF capture of a wall 1.5 m ahead
    n_body, d_body = body_wall(1.5, 0.0)
    cloud = tof_cloud(n_body, d_body, seed=2)
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    z_axis = []
    for angle_deg in (-10.0, 0.0, 10.0, 20.0):
        angle = math.radians(angle_deg)
        # When it is fused with the arm at this tilt
        fused = fusion.fuse(ToFFrame(0.0, 0, cloud), angle)
        z, ok = fused.depth_at(np.array([CAM.cx]), np.array([CAM.cy]))
        # Then the depth on the optical axis is where that axis meets the wall in the body frame
        T = RIG.T_body_cam(angle)
        o, axis = T[:3, 3], T[:3, :3] @ np.array([0.0, 0.0, 1.0])
        z_true = -(n_body @ o + d_body) / (n_body @ axis)
        assert ok[0]
        assert z[0] == pytest.approx(z_true, abs=0.004)
        # and the whole image agrees with the tilted camera's analytic depth
        truth = analytic_depth(fusion.camera, *wall_in_cam(n_body, d_body, angle))
        err = fused.depth_m - truth
        assert np.nanmedian(np.abs(err)) < 0.002
        z_axis.append(z[0])
    # Looking down at a vertical wall makes the axis depth grow as 1/cos(tilt) (plus the arm offset)
    assert z_axis[3] > z_axis[2] > z_axis[1]
    # A tilt far enough down leaves the ToF's view: no depth there rather than a wrong one
    fused = fusion.fuse(ToFFrame(0.0, 0, cloud), math.radians(70.0))
    _, ok = fused.depth_at(np.array([CAM.cx]), np.array([CAM.cy]))
    assert not ok[0]


def test_fusion_uses_kannala_brandt_near_the_image_corner() -> None:
    # Given a wide ToF (fx = 300) that covers the RGB corners, and a wall 1 m ahead
    n_body, d_body = body_wall(1.0, 0.0)
    cloud = tof_cloud(n_body, d_body, seed=3, fx=300.0, fy=300.0, nan_fraction=0.05)
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    fused = fusion.fuse(ToFFrame(0.0, 0, cloud), 0.0)
    # When a detection near the corner is lifted
    corner = np.array([[60.0, 60.0]])
    p, ok = fused.lift_px(corner)
    # Then its point is on the wall: the ray was undistorted with KB (a pinhole ray is ~10 % off)
    assert ok[0]
    p_body = apply_T(RIG.T_body_cam(0.0), p[0])
    assert abs(p_body @ n_body + d_body) < 0.005
    uv_back, _ = CAM.project(p)
    np.testing.assert_allclose(uv_back, corner, atol=1e-6)
    x_pinhole = (corner[0, 0] - CAM.cx) / CAM.fx * p[0, 2]
    assert abs(x_pinhole - p[0, 0]) > 0.05


def test_nearest_surface_wins() -> None:
    # Given a wall 2 m away with a box face 0.8 m away covering the ToF image centre
    rng = np.random.default_rng(4)
    wall = synthetic_wall_cloud([0, 0, -1], 2.0, rng=rng, nan_fraction=0.0)
    box = synthetic_wall_cloud([0, 0, -1], 0.8, rng=rng, nan_fraction=0.0)
    cloud = wall.copy()
    cloud[160:320, 220:420] = box[160:320, 220:420]
    # When fused into a camera 0.3 m to the right of the ToF: a band of wall the ToF sees left of
    # the box lies behind the box for the camera (~30 output px wide), so those pixels receive
    # both box and wall points
    T_cam_tof = make_T(np.eye(3), [-0.3, 0.0, 0.0])
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    fused = fusion.fuse_points(cloud, T_cam_tof, 0.0)
    # Then the box's pixels carry the box depth, the rest the wall, and little in between (averaging
    # every point of a pixel instead would halve the box's share and raise the in-between to 11 %)
    box_centre = apply_T(T_cam_tof, [0.0, 0.0, 0.8])
    z, ok = fused.lift_px(CAM.project(box_centre[None])[0])
    assert ok[0] and z[0, 2] == pytest.approx(0.8, abs=0.005)
    d = fused.depth_m[np.isfinite(fused.depth_m)]
    near_box = np.abs(d - 0.8) < 0.03
    near_wall = np.abs(d - 2.0) < 0.06
    assert near_box.mean() > 0.1 and near_wall.mean() > 0.7
    assert (near_box | near_wall).mean() > 0.93  # only the smoothed edge band lies between


def test_outliers_in_front_of_the_wall_are_masked() -> None:
    # Given a wall with 1 % of ToF points pulled towards the sensor (flying pixels / clutter)
    n_body, d_body = body_wall(1.2, 10.0)
    clean = DepthFusion(FusionConfig(), CAM, RIG).fuse(
        ToFFrame(0.0, 0, tof_cloud(n_body, d_body, seed=5)), 0.0
    )
    cloud = tof_cloud(n_body, d_body, seed=5, outlier_fraction=0.01, nan_blobs=True)
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    fused = fusion.fuse(ToFFrame(0.0, 0, cloud), 0.0)
    # Then the outliers were found and the image is as good as without them (nearest-wins alone
    # would let every pixel with an outlier point show the outlier)
    assert fused.n_outliers > 100
    truth = analytic_depth(fusion.camera, *wall_in_cam(n_body, d_body, 0.0))
    err = np.abs(fused.depth_m - truth)
    assert np.nanmedian(err) < 0.002
    assert np.nanmax(err) < 0.05
    assert clean.n_outliers < 0.1 * fused.n_outliers


def test_a_lone_flying_pixel_cannot_vouch_for_itself() -> None:
    # Given a wall 1 m away with a 60x60 ToF-pixel hole and, in its middle, one flying pixel at
    # 0.5 m, farther from any wall data than the smoothing kernel reaches
    cloud = synthetic_wall_cloud([0, 0, -1], 1.0, rng=np.random.default_rng(12), nan_fraction=0.0)
    flying = 0.5 * cloud[240, 320]
    cloud[210:270, 290:350] = np.nan
    cloud[240, 320] = flying
    fused = DepthFusion(FusionConfig(), CAM, RIG).fuse_points(cloud, np.eye(4), 0.0)
    # Then it is masked (compared with its neighbours, itself left out, it has none to agree
    # with) and the hole is filled from the wall around it rather than from it
    assert fused.n_outliers >= 1
    z, ok = fused.depth_at(np.array([CAM.cx]), np.array([CAM.cy]))
    assert ok[0] and z[0] == pytest.approx(1.0, abs=0.005)


def test_small_holes_are_filled_large_ones_stay_unknown() -> None:
    # Given a wall with a small NaN hole and a large one in the ToF image
    rng = np.random.default_rng(6)
    cloud = synthetic_wall_cloud([0, 0, -1], 1.0, rng=rng, nan_fraction=0.0)
    cloud[100:112, 100:112] = np.nan  # ~12 ToF px ~ 28 RGB px wide
    cloud[200:400, 300:560] = np.nan  # ~40 % of the view
    T_cam_tof = np.eye(4)
    for fill in ("pyramid", "inpaint"):
        fusion = DepthFusion(FusionConfig(fill=fill), CAM, RIG)
        fused = fusion.fuse_points(cloud, T_cam_tof, 0.0)
        # Then the small hole's centre has the wall depth
        small = CAM.project(np.array([[(106 - 319.5) / 525, (106 - 239.5) / 525, 1.0]]))[0]
        z, ok = fused.depth_at(small)
        assert ok[0] and z[0] == pytest.approx(1.0, abs=0.003), fill
        # and the large hole's centre stays unknown
        large = CAM.project(np.array([[(430 - 319.5) / 525, (300 - 239.5) / 525, 1.0]]))[0]
        _, ok = fused.depth_at(large)
        assert not ok[0], fill


@pytest.mark.parametrize(
    "cloud",
    [
        np.full((480, 640, 3), np.nan, dtype=np.float32),
        np.empty((0, 0, 3), dtype=np.float32),
        np.zeros((480, 640), dtype=np.float32),
        np.full((480, 640, 3), -1.0, dtype=np.float32),  # everything behind the camera
    ],
    ids=["all-nan", "empty", "not-a-cloud", "behind"],
)
def test_fusion_without_usable_points_is_invalid(cloud: np.ndarray) -> None:
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    fused = fusion.fuse(ToFFrame(1.0, 0, cloud), 0.0)
    assert not fused.valid and fused.reason
    assert np.isnan(fused.depth_m).all()
    z, ok = fused.depth_at(np.array([720.0]), np.array([540.0]))
    assert not ok.any() and np.isnan(z).all()
    lifted = lift_detections(fused, Detections(1.0, 0, "blob", (Detection2D(720.0, 540.0, 5.0, 1.0),)))
    assert not lifted.points[0].valid


def test_unknown_arm_angle_or_bad_transform_is_invalid() -> None:
    cloud = tof_cloud(*body_wall(1.0, 0.0), seed=7)
    fusion = DepthFusion(FusionConfig(), CAM, RIG)
    assert not fusion.fuse(ToFFrame(0.0, 0, cloud), math.nan).valid
    T = np.eye(4)
    T[0, 3] = np.nan
    assert not fusion.fuse_points(cloud, T, 0.0).valid


def test_projection_and_binning_match_the_camera_model() -> None:
    # Given points in front of the camera (ToF frame = camera frame) that project inside the
    # image and not within 0.01 px of a pixel boundary (where float32 may round the other way)
    rng = np.random.default_rng(8)
    p = rng.uniform([-2.0, -1.5, 0.3], [2.0, 1.5, 3.0], size=(40000, 3))
    fusion = DepthFusion(FusionConfig(width_px=160, height_px=120), CAM, RIG)
    uv, front = fusion.camera.project(p)
    frac = (uv + 0.5) % 1.0
    safe = (
        front
        & (uv[:, 0] > 0.0)
        & (uv[:, 0] < 159.0)
        & (uv[:, 1] > 0.0)
        & (uv[:, 1] < 119.0)
        & (np.abs(frac - 0.5) < 0.49).all(axis=1)
    )
    assert safe.sum() > 5000
    # When the fast float32 path bins them
    idx, z = fusion._bin_points(p[safe].astype(np.float32).reshape(-1, 1, 3), np.eye(4))
    # Then each lands in the pixel KannalaBrandtCamera.project (float64) rounds it to
    ui, vi = np.floor(uv[safe] + 0.5).T.astype(np.int64)
    np.testing.assert_array_equal(idx, vi * 160 + ui)
    np.testing.assert_allclose(z, p[safe, 2], rtol=1e-6)
    # and points beyond the lens's field of view (which the KB polynomial could fold back) are dropped
    wide = np.array([[3.0, 0.0, 1.0], [-5.0, 4.0, 1.0], [0.0, 0.0, -1.0]], dtype=np.float32)
    assert len(fusion._bin_points(wide.reshape(-1, 1, 3), np.eye(4))[0]) == 0


def test_subsampling_keeps_every_stride_th_point() -> None:
    cloud = np.arange(480 * 640 * 3, dtype=np.float64).reshape(480, 640, 3) / 7.0
    for dtype in (np.float32, np.float64):
        for stride in (1, 2, 3, 4, 5, 7):
            fusion = DepthFusion(FusionConfig(stride=stride), CAM, RIG)
            plan = fusion._plan(cloud.shape[:2])
            sub = fusion._subsample(cloud.astype(dtype), plan)
            assert sub.dtype == np.float32
            np.testing.assert_array_equal(
                sub.reshape(-1, 3), cloud[::stride, ::stride].reshape(-1, 3).astype(np.float32)
            )


def test_auto_stride_follows_the_output_size() -> None:
    small = DepthFusion(FusionConfig(width_px=59, height_px=45), CAM, RIG)
    large = DepthFusion(FusionConfig(width_px=160, height_px=120), CAM, RIG)
    assert small.stride_for((480, 640)) > large.stride_for((480, 640)) >= 1
    # about points_per_px ToF points per output pixel
    for f in (small, large):
        s = f.stride_for((480, 640))
        per_px = (480 // s) * (640 // s) / (f.camera.width * f.camera.height)
        assert 0.5 * f.config.points_per_px <= per_px <= 2.5 * f.config.points_per_px


def test_excluded_tof_pixels_are_ignored() -> None:
    # Given a ToF whose left third sees a rotor arm 0.25 m away in front of a wall 1.2 m away
    rng = np.random.default_rng(9)
    cloud = synthetic_wall_cloud([0, 0, -1], 1.2, rng=rng)
    cloud[:, :200] = synthetic_wall_cloud([0, 0, -1], 0.25, rng=rng)[:, :200]
    exclude = np.zeros((480, 640), dtype=bool)
    exclude[:, :210] = True
    before = cloud.copy()
    fused = DepthFusion(FusionConfig(), CAM, RIG, tof_exclude=exclude).fuse_points(cloud, np.eye(4), 0.0)
    # Then no arm depth shows up, and the caller's frame is untouched
    d = fused.depth_m[np.isfinite(fused.depth_m)]
    assert d.size and np.all(np.abs(d - 1.2) < 0.05)
    np.testing.assert_array_equal(cloud, before)
    # A cloud of another size than the mask gives an invalid result, not an exception
    other = DepthFusion(FusionConfig(), CAM, RIG, tof_exclude=exclude).fuse_points(
        cloud[:240], np.eye(4), 0.0
    )
    assert not other.valid


def test_lookups_and_lift() -> None:
    n_body, d_body = body_wall(1.3, 15.0)
    fused = DepthFusion(FusionConfig(), CAM, RIG).fuse(
        ToFFrame(5.0, 2, tof_cloud(n_body, d_body, seed=10)), 0.0
    )
    dets = Detections(
        5.01,
        9,
        "yolo",
        (
            Detection2D(700.0, 520.0, 10.0, 0.9),
            Detection2D(-50.0, 520.0, 10.0, 0.5),
            Detection2D(300.0, 300.0, 4.0, 0.8),
        ),
    )
    out = lift_detections(fused, dets)
    assert out.t_s == 5.01 and out.frame_id == 9
    valid = [tp.valid for tp in out.points]
    assert valid == [True, False, True]  # the second lies outside the image
    for tp in (out.points[0], out.points[2]):
        p_body = apply_T(RIG.T_body_cam(0.0), np.asarray(tp.p_cam_m))
        assert abs(p_body @ n_body + d_body) < 0.005
    assert all(math.isnan(c) for c in out.points[1].p_cam_m)
    # scalar and array forms of depth_at agree
    z1, _ = fused.depth_at(700.0, 520.0)
    z2, _ = fused.depth_at(np.array([[700.0, 520.0]]))
    assert z1[0] == z2[0] == pytest.approx(out.points[0].p_cam_m[2])


def test_bilinear_nan() -> None:
    img = np.add.outer(np.arange(4.0), 10.0 * np.arange(5.0)).astype(np.float32)  # img[y, x] = y + 10 x
    z, ok = bilinear_nan(img, np.array([1.25, 3.5, 0.0, -0.6]), np.array([2.5, 1.0, 0.0, 1.0]))
    np.testing.assert_allclose(z[:3], [2.5 + 12.5, 1.0 + 35.0, 0.0])
    assert ok.tolist() == [True, True, True, False]
    img[2, 1] = np.nan
    z, ok = bilinear_nan(img, np.array([1.5, 1.0]), np.array([2.5, 2.0]))
    # the NaN neighbour is dropped and the rest renormalised; a NaN pixel sampled at its centre is invalid
    assert ok.tolist() == [True, False]
    assert np.isfinite(z[0]) and not np.isfinite(z[1])


def test_resized_camera_keeps_the_rays() -> None:
    small = resized_camera(CAM, 59, 45)
    assert (small.width, small.height) == (59, 45)
    uv_full = np.array([[100.0, 200.0], [720.0, 540.0], [1400.0, 1000.0]])
    uv_small = np.stack([(uv_full[:, 0] + 0.5) * 59 / 1440 - 0.5, (uv_full[:, 1] + 0.5) * 45 / 1080 - 0.5], 1)
    np.testing.assert_allclose(small.unproject(uv_small), CAM.unproject(uv_full), atol=1e-9)
