"""Rigid transforms and quaternions of flightd.vo.poses: round trips, composition, rejection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vo.poses import (
    angle_errors_deg,
    check_rigid,
    compose,
    euler_from_quat,
    invert_pose,
    matrix_to_quat,
    pose_from_tq,
    quat_from_euler,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
    relative_pose,
    rotation_angle_rad,
    tq_from_pose,
)

angles = st.floats(-math.pi, math.pi, allow_nan=False)
pitches = st.floats(-1.5, 1.5, allow_nan=False)  # away from gimbal lock for the Euler round trip
coords = st.floats(-50.0, 50.0, allow_nan=False)
quats = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: float(np.linalg.norm(v)) > 0.1
)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    q = draw(quats)
    t = [draw(coords) for _ in range(3)]
    return pose_from_tq(t, q)


def test_elementary_quaternions_use_the_matching_imaginary_unit() -> None:
    # Given a pure roll, pitch and yaw of 90 degrees
    h = math.sqrt(0.5)
    # Then the sine sits on i, j and k respectively (equation (6) with the printed typo fixed)
    np.testing.assert_allclose(quat_from_euler(math.pi / 2, 0, 0), [h, h, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_from_euler(0, math.pi / 2, 0), [h, 0, h, 0], atol=1e-12)
    np.testing.assert_allclose(quat_from_euler(0, 0, math.pi / 2), [h, 0, 0, h], atol=1e-12)
    # And a yaw of 90 degrees takes x to y (right-handed, z up in that frame)
    np.testing.assert_allclose(
        quat_to_matrix(quat_from_euler(0, 0, math.pi / 2)) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )


@given(angles, pitches, angles)
def test_euler_order_is_z_y_x(roll: float, pitch: float, yaw: float) -> None:
    R = quat_to_matrix(quat_from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(R, _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-12)


@given(angles, pitches, angles)
def test_euler_quat_round_trip(roll: float, pitch: float, yaw: float) -> None:
    r2, p2, y2 = euler_from_quat(quat_from_euler(roll, pitch, yaw))
    # Compare on the circle: roll/yaw of +-pi are the same angle.
    for a, b in ((roll, r2), (pitch, p2), (yaw, y2)):
        assert abs(math.remainder(a - b, 2 * math.pi)) < 1e-9


@given(quats)
def test_quat_matrix_round_trip_and_sign(q: list[float]) -> None:
    qn = quat_normalize(q)
    q2 = matrix_to_quat(quat_to_matrix(qn))
    assert q2[0] >= 0.0
    assert abs(np.linalg.norm(q2) - 1.0) < 1e-12
    # Same rotation, same canonical sign (up to w == 0, where q and -q both have w >= 0)
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_allclose(quat_to_matrix(q2), quat_to_matrix(qn), atol=1e-12)


def test_matrix_to_quat_near_180_degrees() -> None:
    # The naive w = sqrt(1 + tr)/2 formula divides by ~0 here; Shepperd's method does not.
    for axis in np.eye(3):
        R = quat_to_matrix([1e-9, *axis])
        q = matrix_to_quat(R)
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)


@given(quats, quats)
def test_quat_mul_matches_matrix_product(a: list[float], b: list[float]) -> None:
    np.testing.assert_allclose(
        quat_to_matrix(quat_mul(quat_normalize(a), quat_normalize(b))),
        quat_to_matrix(a) @ quat_to_matrix(b),
        atol=1e-12,
    )


@given(poses())
def test_tq_round_trip(T: np.ndarray) -> None:
    t, q = tq_from_pose(T)
    assert q[0] >= 0
    np.testing.assert_allclose(pose_from_tq(t, q), T, atol=1e-12)


@given(poses(), poses(), poses())
def test_relative_pose_composes(T_w_a: np.ndarray, T_w_b: np.ndarray, T_w_c: np.ndarray) -> None:
    T_a_b = relative_pose(T_w_a, T_w_b)
    T_b_c = relative_pose(T_w_b, T_w_c)
    # Then T_w_a T_a_b = T_w_b and T_a_b T_b_c = T_a_c
    np.testing.assert_allclose(compose(T_w_a, T_a_b), T_w_b, atol=1e-9)
    np.testing.assert_allclose(compose(T_a_b, T_b_c), relative_pose(T_w_a, T_w_c), atol=1e-9)
    np.testing.assert_allclose(invert_pose(T_a_b), relative_pose(T_w_b, T_w_a), atol=1e-9)
    np.testing.assert_allclose(invert_pose(T_w_a), np.linalg.inv(T_w_a), atol=1e-9)


def test_relative_pose_is_pose_of_b_in_a() -> None:
    # Given a at the origin yawed 90 degrees and b one metre along world x
    T_w_a = pose_from_tq([0, 0, 0], quat_from_euler(0, 0, math.pi / 2))
    T_w_b = pose_from_tq([1, 0, 0], [1, 0, 0, 0])
    # Then b sits one metre along a's -y axis
    np.testing.assert_allclose(relative_pose(T_w_a, T_w_b)[:3, 3], [0, -1, 0], atol=1e-12)


def test_relative_pose_broadcasts_over_sequences() -> None:
    rng = np.random.default_rng(3)
    Ts = np.stack([pose_from_tq(rng.normal(size=3), rng.normal(size=4)) for _ in range(5)])
    rel = relative_pose(Ts[:-1], Ts[1:])
    assert rel.shape == (4, 4, 4)
    for i in range(4):
        np.testing.assert_allclose(rel[i], np.linalg.inv(Ts[i]) @ Ts[i + 1], atol=1e-9)


@given(poses())
def test_check_rigid_accepts_rigid(T: np.ndarray) -> None:
    out = check_rigid(T, "x")
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, T)


@settings(max_examples=50)
@given(poses(), st.sampled_from(["nan", "row", "scale", "reflect", "shear", "shape"]))
def test_check_rigid_rejects_bad(T: np.ndarray, kind: str) -> None:
    bad = T.copy()
    if kind == "nan":
        bad[1, 3] = np.nan
    elif kind == "row":
        bad[3, 0] = 0.5
    elif kind == "scale":
        bad[:3, :3] *= 1.01
    elif kind == "reflect":
        bad[:3, 0] *= -1
    elif kind == "shear":
        bad[0, 1] += 0.05
    else:
        bad = bad[:3]
    with pytest.raises(ValueError, match="pose-17"):
        check_rigid(bad, "pose-17")


def test_angle_errors_deg() -> None:
    T_true = pose_from_tq([1, 2, 3], quat_from_euler(0.3, -0.2, 1.0))
    assert angle_errors_deg(T_true, T_true) == pytest.approx((0, 0, 0), abs=1e-6)
    # Given an estimate off by 2 degrees of yaw about the true frame's own z
    T_est = T_true @ pose_from_tq([0, 0, 0], quat_from_euler(0, 0, math.radians(2.0)))
    roll, pitch, yaw = angle_errors_deg(T_est, T_true)
    assert yaw == pytest.approx(2.0, abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9) and pitch == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(rotation_angle_rad(relative_pose(T_true, T_est))) == pytest.approx(2.0, abs=1e-6)
