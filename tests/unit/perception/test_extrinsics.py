"""Rig extrinsics: frame conventions, inverse / composition consistency, the tilt geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightd.perception.extrinsics import (
    R_FRD_OPT,
    ArmGeometry,
    RigExtrinsics,
    RigGeometry,
    ToFMount,
    apply_T,
    inv_T,
    make_T,
    mount_rotation,
    rot_axis_angle,
    rot_rpy,
    transform_plane,
)
from flightd.schema import ConfigError, describe, load

angles = st.floats(-math.pi, math.pi, allow_nan=False)
coords = st.floats(-2.0, 2.0, allow_nan=False)
vec3 = st.tuples(coords, coords, coords)
unit_axis = vec3.filter(lambda v: math.hypot(*v) > 0.1)
rpy = st.tuples(
    st.floats(-180.0, 180.0, allow_nan=False),
    st.floats(-89.0, 89.0, allow_nan=False),
    st.floats(-180.0, 180.0, allow_nan=False),
)


def rig(**arm: object) -> RigExtrinsics:
    return RigExtrinsics(RigGeometry(arm=ArmGeometry(**arm)))  # type: ignore[arg-type]


def assert_rotation(R: np.ndarray) -> None:
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_optical_axes_in_frd() -> None:
    # camera z (forward) = FRD x, camera x (right) = FRD y, camera y (down) = FRD z
    np.testing.assert_array_equal(R_FRD_OPT @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(R_FRD_OPT @ [1, 0, 0], [0, 1, 0])
    np.testing.assert_array_equal(R_FRD_OPT @ [0, 1, 0], [0, 0, 1])
    assert_rotation(R_FRD_OPT)


def test_tilt_zero_known_values() -> None:
    # Given the default geometry at tilt 0
    g = RigGeometry()
    r = RigExtrinsics(g)
    T = r.T_body_cam(0.0)
    # Then the camera looks along body +x with its x to the right, sitting at pivot + offset
    np.testing.assert_allclose(T[:3, :3], R_FRD_OPT, atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], np.add(g.arm.pivot_frd_m, g.arm.cam_arm_m), atol=1e-15)
    np.testing.assert_allclose(r.p_tip_body(0.0), np.add(g.arm.pivot_frd_m, g.arm.tip_arm_m), atol=1e-15)
    np.testing.assert_allclose(r.T_body_tof()[:3, 3], g.tof.p_frd_m)
    # And the ToF -> camera transform is a pure translation (both look forward)
    T_ct = r.T_cam_tof(0.0)
    np.testing.assert_allclose(T_ct[:3, :3], np.eye(3), atol=1e-15)
    d_body = np.subtract(g.tof.p_frd_m, T[:3, 3])
    np.testing.assert_allclose(T_ct[:3, 3], R_FRD_OPT.T @ d_body, atol=1e-15)


def test_positive_tilt_looks_down() -> None:
    # Given the default axis (body -y), +90 deg points the camera straight down (body +z)
    r = RigExtrinsics()
    T = r.T_body_cam(math.radians(90.0))
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1], atol=1e-12)
    # and +10 deg gives the optical axis a downward (positive z) component of sin(10 deg)
    z_axis = r.T_body_cam(math.radians(10.0))[:3, :3] @ [0, 0, 1]
    np.testing.assert_allclose(
        z_axis, [math.cos(math.radians(10)), 0, math.sin(math.radians(10))], atol=1e-12
    )


@given(axis=unit_axis, angle=angles)
def test_rodrigues_is_a_rotation_about_its_axis(axis: tuple[float, float, float], angle: float) -> None:
    R = rot_axis_angle(axis, angle)
    assert_rotation(R)
    a = np.asarray(axis) / np.linalg.norm(axis)
    np.testing.assert_allclose(R @ a, a, atol=1e-12)  # the axis is fixed
    assert np.trace(R) == pytest.approx(1.0 + 2.0 * math.cos(angle), abs=1e-12)
    np.testing.assert_allclose(rot_axis_angle(axis, -angle), R.T, atol=1e-12)


def test_rpy_order_is_yaw_pitch_roll() -> None:
    # Rz(yaw) Ry(pitch) Rx(roll): roll first about x, then pitch about y, then yaw about z
    r, p, y = 0.3, -0.2, 1.1
    expect = rot_axis_angle([0, 0, 1], y) @ rot_axis_angle([0, 1, 0], p) @ rot_axis_angle([1, 0, 0], r)
    np.testing.assert_allclose(rot_rpy(r, p, y), expect, atol=1e-12)
    # a pure +pitch tilts a forward-looking sensor nose up (FRD: towards -z)
    axis = mount_rotation((0.0, 10.0, 0.0)) @ [0, 0, 1]
    assert axis[2] < 0


@given(
    pivot=vec3,
    axis=unit_axis,
    cam=vec3,
    cam_rpy=rpy,
    tip=vec3,
    tof_p=vec3,
    tof_rpy=rpy,
    angle=angles,
)
def test_chain_is_consistent(
    pivot: tuple[float, float, float],
    axis: tuple[float, float, float],
    cam: tuple[float, float, float],
    cam_rpy: tuple[float, float, float],
    tip: tuple[float, float, float],
    tof_p: tuple[float, float, float],
    tof_rpy: tuple[float, float, float],
    angle: float,
) -> None:
    g = RigGeometry(arm=ArmGeometry(pivot, axis, cam, cam_rpy, tip), tof=ToFMount(tof_p, tof_rpy))
    r = RigExtrinsics(g)
    T_bc = r.T_body_cam(angle)
    T_bt = r.T_body_tof()
    T_ct = r.T_cam_tof(angle)
    for T in (T_bc, T_bt, T_ct, r.T_body_arm(angle)):
        assert_rotation(T[:3, :3])
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(inv_T(T) @ T, np.eye(4), atol=1e-12)
    # composition: body <- cam <- tof equals body <- tof
    np.testing.assert_allclose(T_bc @ T_ct, T_bt, atol=1e-12)
    # the tip turns rigidly about the pivot: constant distance, and at a fixed pose in the camera
    d0 = np.linalg.norm(r.p_tip_body(0.0) - np.asarray(pivot))
    assert np.linalg.norm(r.p_tip_body(angle) - np.asarray(pivot)) == pytest.approx(d0, abs=1e-12)
    np.testing.assert_allclose(apply_T(inv_T(T_bc), r.p_tip_body(angle)), r.p_tip_cam(), atol=1e-12)
    # a point on the tilt axis through the pivot does not move with the tilt
    on_axis_body = np.asarray(pivot) + 0.5 * r.tilt_axis_body
    on_axis_arm = apply_T(inv_T(r.T_body_arm(0.0)), on_axis_body)
    np.testing.assert_allclose(apply_T(r.T_body_arm(angle), on_axis_arm), on_axis_body, atol=1e-12)


@given(n=unit_axis, d=st.floats(0.1, 5.0), rpy_=rpy, t=vec3, s=st.floats(-3.0, 3.0), w=st.floats(-3.0, 3.0))
def test_transform_plane_keeps_points_on_it(
    n: tuple[float, float, float],
    d: float,
    rpy_: tuple[float, float, float],
    t: tuple[float, float, float],
    s: float,
    w: float,
) -> None:
    # Given a plane in frame a and a point on it
    n_a = np.asarray(n) / np.linalg.norm(n)
    e1 = np.cross(n_a, [1.0, 0.0, 0.0] if abs(n_a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_a, e1)
    p_a = -d * n_a + s * e1 + w * e2
    T_b_a = make_T(rot_rpy(*np.radians(rpy_)), t)
    # When the plane moves to frame b
    n_b, d_b = transform_plane(n_a, d, T_b_a)
    # Then the moved point lies on the moved plane and the normal stays a unit vector
    assert float(n_b @ apply_T(T_b_a, p_a) + d_b) == pytest.approx(0.0, abs=1e-10)
    assert np.linalg.norm(n_b) == pytest.approx(1.0, abs=1e-12)


def test_config_declares_units_and_rejects_a_zero_axis() -> None:
    rows = {r["key"]: r for r in describe(RigGeometry)}
    assert rows["arm.pivot_frd_m"]["unit"] == "m"
    assert rows["arm.cam_rpy_deg"]["unit"] == "deg"
    assert all(r["doc"] for r in rows.values())
    with pytest.raises(ConfigError, match="tilt_axis_frd"):
        load(RigGeometry, {"arm": {"tilt_axis_frd": [0, 0, 0]}}, source="p.yaml")
    with pytest.raises(ConfigError, match=r"arm.pivot_frd_m\[0\] = 9 is outside"):
        load(RigGeometry, {"arm": {"pivot_frd_m": [9, 0, 0]}}, source="p.yaml")
    with pytest.raises(ValueError, match="non-zero"):
        rot_axis_angle([0, 0, 0], 1.0)
