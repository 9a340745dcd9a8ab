"""Normal estimation: robust plane fit on the ToF cloud and the ray-plane depth of RGB pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.msgs import Detection2D, Detections, ToFFrame, WallPlane
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import (
    NormalEstimation,
    PlaneFitConfig,
    PlaneFitter,
    lift_detections,
    lift_on_plane,
    plane_to_camera,
    synthetic_wall_cloud,
)
from flightd.perception.extrinsics import RigExtrinsics, apply_T, inv_T, make_T, rot_rpy, transform_plane

CAM = KannalaBrandtCamera.thesis()


def wall_normal(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit normal pointing back at a sensor that looks along +z, tilted `tilt_deg` off the axis."""
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, float(abs(a @ b)))))


@settings(max_examples=40, deadline=None)
@given(
    tilt=st.floats(0.0, 50.0),
    azimuth=st.floats(0.0, 360.0),
    d_m=st.floats(0.5, 3.0),
    nan_fraction=st.floats(0.0, 0.5),
    outlier_fraction=st.floats(0.0, 0.25),
    seed=st.integers(0, 2**16),
)
def test_plane_fit_recovers_noisy_plane_with_nan_and_outliers(
    tilt: float, azimuth: float, d_m: float, nan_fraction: float, outlier_fraction: float, seed: int
) -> None:
    # Given a 640x480 cloud of a plane with 1 % range noise, NaN holes and clutter in front of it
    n_true = wall_normal(tilt, azimuth)
    rng = np.random.default_rng(seed)
    cloud = synthetic_wall_cloud(
        n_true, d_m, rng=rng, nan_fraction=nan_fraction, outlier_fraction=outlier_fraction
    )
    # When the central patch is fitted
    fit = PlaneFitter().fit(cloud)
    # Then the plane is found, its normal within 0.5 deg and facing the sensor,
    assert fit.valid, fit.reason
    assert angle_deg(fit.n_tof, n_true) < 0.5
    assert fit.n_tof @ n_true > 0 and fit.d_m > 0
    # and the wall where the optical axis meets it is within 2 mm per metre of range
    p_axis = np.array([0.0, 0.0, -d_m / n_true[2]])
    assert abs(fit.n_tof @ p_axis + fit.d_m) < 0.002 * p_axis[2]
    # and the clutter is not counted as wall
    assert fit.inlier_ratio == pytest.approx(1.0 - outlier_fraction, abs=0.08)


def test_plane_fit_is_unbiased_on_a_tilted_wall() -> None:
    # Given many noisy captures of one wall tilted 40 deg (ToF noise along the rays)
    n_true = wall_normal(40.0, 30.0)
    fitter = PlaneFitter()
    rng = np.random.default_rng(7)
    fits = [fitter.fit(synthetic_wall_cloud(n_true, 1.5, rng=rng)) for _ in range(12)]
    # Then the mean normal has no systematic tilt (total least squares would be ~0.3 deg off)
    n_mean = np.mean([f.n_tof for f in fits], axis=0)
    assert angle_deg(n_mean / np.linalg.norm(n_mean), n_true) < 0.05
    assert np.mean([f.d_m for f in fits]) == pytest.approx(1.5, abs=0.001)


@pytest.mark.parametrize(
    ("cloud", "why"),
    [
        (np.full((480, 640, 3), np.nan, dtype=np.float32), "all NaN"),
        (np.empty((0, 0, 3), dtype=np.float32), "empty"),
        (np.zeros((10, 3), dtype=np.float32), "not structured"),
    ],
)
def test_plane_fit_without_data_is_invalid(cloud: np.ndarray, why: str) -> None:
    fit = PlaneFitter().fit(cloud)
    assert not fit.valid, why
    assert math.isnan(fit.d_m)
    plane = plane_to_camera(fit, np.eye(4), 1.0)
    assert not plane.valid and plane.t_s == 1.0


def test_plane_fit_refuses_a_cloud_that_is_no_plane() -> None:
    # Given points scattered through a volume (no wall)
    rng = np.random.default_rng(3)
    cloud = rng.uniform([-1, -1, 0.5], [1, 1, 4], size=(480, 640, 3)).astype(np.float32)
    fit = PlaneFitter().fit(cloud)
    # Then the best plane explains too few points to be trusted
    assert not fit.valid
    assert fit.inlier_ratio < PlaneFitConfig().min_inlier_ratio


def test_ray_plane_depth_matches_the_analytic_intersection() -> None:
    # Given a tilted wall in the camera frame and points on it that the camera sees
    n = wall_normal(35.0, 120.0)
    d = 1.3
    plane = WallPlane(0.0, tuple(n), d, 1.0, True)
    rng = np.random.default_rng(1)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    s = rng.uniform(-0.6, 0.6, size=(500, 2))
    centre = np.array([0.0, 0.0, -d / n[2]])  # where the optical axis meets the wall
    p_true = centre + s[:, :1] * e1 + s[:, 1:] * e2
    uv, front = CAM.project(p_true)
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < CAM.width) & (uv[:, 1] >= 0) & (uv[:, 1] < CAM.height)
    assert inside.sum() > 300
    # When their pixels are lifted onto the plane
    p, ok = lift_on_plane(plane, CAM, uv[inside])
    # Then every one comes back to its 3D point (Z = -d / (n . p), through KB undistortion)
    assert ok.all()
    np.testing.assert_allclose(p, p_true[inside], atol=1e-6)
    x_n = p[:, :2] / p[:, 2:]
    np.testing.assert_allclose(p[:, 2], -d / (np.c_[x_n, np.ones(len(p))] @ n), rtol=1e-12)


def test_corner_pixel_uses_kannala_brandt_undistortion() -> None:
    # Given a fronto-parallel wall 1 m away and a pixel near the image corner
    plane = WallPlane(0.0, (0.0, 0.0, -1.0), 1.0, 1.0, True)
    uv = np.array([[20.0, 20.0]])
    p, ok = lift_on_plane(plane, CAM, uv)
    assert ok.all()
    # Then the lifted point projects back onto that pixel through the KB model
    uv_back, _ = CAM.project(p)
    np.testing.assert_allclose(uv_back, uv, atol=1e-6)
    # and a plain pinhole back-projection of the same pixel would be centimetres off
    x_pinhole = (uv[0, 0] - CAM.cx) / CAM.fx
    assert abs(p[0, 0] - x_pinhole) > 0.02


def test_grazing_rays_and_walls_behind_are_invalid() -> None:
    # A wall seen nearly edge-on: the normal is perpendicular to the optical axis
    edge_on = WallPlane(0.0, (-1.0, 0.0, 0.0), 0.5, 1.0, True)
    _, ok = lift_on_plane(edge_on, CAM, np.array([[CAM.cx, CAM.cy]]), max_incidence_deg=80.0)
    assert not ok.any()
    # A wall behind the camera (its normal points away from the view)
    behind = WallPlane(0.0, (0.0, 0.0, 1.0), 1.0, 1.0, True)
    p, ok = lift_on_plane(behind, CAM, np.array([[CAM.cx, CAM.cy], [100.0, 900.0]]))
    assert not ok.any() and np.isnan(p).all()
    # An invalid plane lifts nothing
    p, ok = lift_on_plane(WallPlane(0.0, (0.0, 0.0, -1.0), 1.0, 0.0, False), CAM, np.zeros((3, 2)))
    assert not ok.any()


def test_normal_estimation_through_the_arm_extrinsics() -> None:
    # Given a wall 1.4 m in front of the body, turned 15 deg, and the arm tilted down 20 deg
    rig = RigExtrinsics()
    yaw = math.radians(15.0)
    n_body, d_body = np.array([-math.cos(yaw), -math.sin(yaw), 0.0]), 1.4
    n_tof, d_tof = transform_plane(n_body, d_body, inv_T(rig.T_body_tof()))
    rng = np.random.default_rng(11)
    tof = ToFFrame(2.5, 7, synthetic_wall_cloud(n_tof, d_tof, rng=rng, nan_fraction=0.2))
    angle = math.radians(20.0)
    est = NormalEstimation(PlaneFitConfig(), CAM, rig)
    # When the plane is estimated and detections are lifted
    depth = est.estimate(tof, angle)
    assert depth.valid and depth.t_s == 2.5
    dets = Detections(
        2.5, 3, "blob", (Detection2D(700.0, 500.0, 8.0, 1.0), Detection2D(100.0, 950.0, 8.0, 0.7))
    )
    lifted = lift_detections(depth, dets)
    # Then each lifted point lies on the body-frame wall (within 3 mm), seen through the tilted camera
    T_body_cam = rig.T_body_cam(angle)
    for tp in lifted.points:
        assert tp.valid
        p_body = apply_T(T_body_cam, np.asarray(tp.p_cam_m))
        assert abs(p_body @ n_body + d_body) < 0.003
    assert [tp.confidence for tp in lifted.points] == [1.0, 0.7]
    # and the camera-frame normal is the body normal rotated into the camera
    np.testing.assert_allclose(depth.plane.n_cam, T_body_cam[:3, :3].T @ n_body, atol=0.01)
    # An unknown arm angle gives an invalid plane, not an exception
    assert not est.estimate(tof, math.nan).valid


def test_plane_behind_the_rgb_camera_is_invalid() -> None:
    # Given a ToF that sees a wall which lies behind the RGB camera (camera 2 m further forward)
    fit = PlaneFitter().fit(synthetic_wall_cloud([0, 0, -1], 1.0, rng=np.random.default_rng(0)))
    assert fit.valid
    T_cam_tof = make_T(rot_rpy(0.0, 0.0, 0.0), [0.0, 0.0, -2.0])
    assert not plane_to_camera(fit, T_cam_tof, 0.0).valid
