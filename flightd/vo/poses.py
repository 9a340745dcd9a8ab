"""Rigid transforms and quaternions for visual odometry (pure numpy, no I/O).

Conventions (see also `flightd.vo`):
- `T_a_b` is a 4x4 float64 homogeneous transform mapping points in frame b to frame a.
- Quaternions are (w, x, y, z), Hamilton product, unit norm; `R(q)` rotates child-frame vectors
  into the parent frame. Functions that return a quaternion return it with w >= 0 (q and -q are the
  same rotation; the sign is fixed so stored labels are unique).
- Euler angles (roll, pitch, yaw) in radians are intrinsic Z-Y-X (the aerospace standard, also
  MAVLink ATTITUDE's): R = Rz(yaw) @ Ry(pitch) @ Rx(roll), q = q_z ⊗ q_y ⊗ q_x.

The paper (drone pose estimation, equation (6)) builds the quaternion from elementary rotations
about X (roll α), Y (pitch β) and Z (yaw γ), "multiplied in order of rotation". As printed, (6)
pairs the axes with the wrong imaginary units (q_x carries sin(α/2) on k, q_y on i, q_z on j),
which is a typo: a rotation about X is cos(α/2) + sin(α/2) i, about Y cos(β/2) + sin(β/2) j and
about Z cos(γ/2) + sin(γ/2) k. This module implements that consistent form with the Z-Y-X order.
Euler angles are for reporting only; every computation goes through matrices or quaternions.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

RIGID_TOL = 1e-3  # max |R^T R - I| entry and |det R - 1| accepted as a rotation (7-Scenes poses are ~1e-6)

__all__ = [
    "RIGID_TOL",
    "angle_errors_deg",
    "check_rigid",
    "compose",
    "euler_from_quat",
    "invert_pose",
    "matrix_to_quat",
    "pose_from_tq",
    "quat_conj",
    "quat_from_euler",
    "quat_mul",
    "quat_normalize",
    "quat_to_matrix",
    "relative_pose",
    "rotation_angle_rad",
    "tq_from_pose",
]


def check_rigid(T: ArrayLike, name: str, *, tol: float = RIGID_TOL) -> F64:
    """Return `T` as a 4x4 float64 rigid transform, or raise ValueError naming `name`.

    Checks: shape 4x4, finite, last row (0, 0, 0, 1), R orthonormal within `tol`, det(R) = +1
    within `tol` (reflections are rejected).
    """
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric matrix ({exc})") from exc
    if M.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: matrix has non-finite entries")
    if np.max(np.abs(M[3] - (0.0, 0.0, 0.0, 1.0))) > 1e-9:
        raise ValueError(f"{name}: last row must be 0 0 0 1, is {M[3].tolist()}")
    R = M[:3, :3]
    ortho_err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho_err > tol:
        raise ValueError(
            f"{name}: rotation part is not orthonormal (max |R^T R - I| = {ortho_err:.3g} > {tol:g})"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise ValueError(f"{name}: rotation part has det {det:.6f}, expected +1 (a reflection?)")
    return M.copy()


def invert_pose(T: ArrayLike) -> F64:
    """T^-1 of a rigid transform, using R^T (exact for rotations, no general matrix inverse)."""
    M = np.asarray(T, dtype=np.float64)
    R = M[..., :3, :3]
    t = M[..., :3, 3]
    out = np.zeros(M.shape, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    # t_inv = -R^T t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts: ArrayLike) -> F64:
    """T_1 @ T_2 @ ... (e.g. compose(T_world_a, T_a_b) = T_world_b)."""
    if not Ts:
        return np.eye(4)
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return np.array(out, dtype=np.float64)


def relative_pose(T_world_a: ArrayLike, T_world_b: ArrayLike) -> F64:
    """T_a_b = inv(T_world_a) @ T_world_b: the pose of frame b expressed in frame a.

    Broadcasts over leading dimensions, so `relative_pose(poses[:-1], poses[1:])` gives the
    frame-to-frame motions of a sequence.
    """
    return invert_pose(T_world_a) @ np.asarray(T_world_b, dtype=np.float64)


def quat_normalize(q: ArrayLike) -> F64:
    """q / |q| with w >= 0; raises ValueError for a zero or non-finite quaternion."""
    v = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError(f"cannot normalise quaternion {v.tolist()}")
    v = v / n
    return np.where(v[..., :1] < 0.0, -v, v)


def quat_conj(q: ArrayLike) -> F64:
    v = np.asarray(q, dtype=np.float64)
    return v * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: ArrayLike, b: ArrayLike) -> F64:
    """Hamilton product a ⊗ b (R(a ⊗ b) = R(a) R(b)); broadcasts over leading dimensions."""
    A = np.asarray(a, dtype=np.float64)
    B = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = A[..., 0], A[..., 1], A[..., 2], A[..., 3]
    bw, bx, by, bz = B[..., 0], B[..., 1], B[..., 2], B[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_matrix(q: ArrayLike) -> F64:
    """3x3 rotation matrix of a quaternion (normalised first)."""
    v = np.asarray(q, dtype=np.float64)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    w, x, y, z = v[..., 0], v[..., 1], v[..., 2], v[..., 3]
    R = np.empty((*v.shape[:-1], 3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: ArrayLike) -> F64:
    """Unit quaternion (w >= 0) of a 3x3 rotation matrix (or the rotation part of a 4x4 pose).

    Shepperd's method: take the square root of whichever of 1 + tr, 1 + 2 R_ii - tr is largest, so
    the divisor is never near zero (the naive w = sqrt(1 + tr)/2 loses precision near 180 degrees).
    """
    M = np.asarray(R, dtype=np.float64)
    if M.shape == (4, 4):
        M = M[:3, :3]
    if M.shape != (3, 3):
        raise ValueError(f"matrix_to_quat: expected 3x3 (or 4x4), got {M.shape}")
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    cands = (tr, M[0, 0], M[1, 1], M[2, 2])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))  # s = 4w
        q = (0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s)
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + 2.0 * M[0, 0] - tr, 0.0))  # s = 4x
        q = ((M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s)
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + 2.0 * M[1, 1] - tr, 0.0))  # s = 4y
        q = ((M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + 2.0 * M[2, 2] - tr, 0.0))  # s = 4z
        q = ((M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s)
    return quat_normalize(np.array(q, dtype=np.float64))


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> F64:
    """q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll), i.e. R = Rz Ry Rx (intrinsic Z-Y-X), w >= 0.

    The paper's equation (6) with the axis/imaginary-unit pairing corrected (see module docstring).
    """
    ha, hb, hg = 0.5 * roll_rad, 0.5 * pitch_rad, 0.5 * yaw_rad
    q_x = np.array([math.cos(ha), math.sin(ha), 0.0, 0.0])
    q_y = np.array([math.cos(hb), 0.0, math.sin(hb), 0.0])
    q_z = np.array([math.cos(hg), 0.0, 0.0, math.sin(hg)])
    return quat_normalize(quat_mul(quat_mul(q_z, q_y), q_x))


def euler_from_quat(q: ArrayLike) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians with R(q) = Rz(yaw) Ry(pitch) Rx(roll); for reporting only.

    pitch is in [-pi/2, pi/2], roll and yaw in (-pi, pi]. At pitch = +-90 degrees (gimbal lock) the
    split between roll and yaw is not unique; the matrix is still reproduced.
    """
    R = quat_to_matrix(q)
    # R[2,0] = -sin(pitch); clip against rounding just outside [-1, 1]
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:
        # Gimbal lock: put everything in yaw, roll = 0.
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return roll, pitch, yaw


def pose_from_tq(t_m: ArrayLike, q_wxyz: ArrayLike) -> F64:
    """4x4 T from a translation and a (w, x, y, z) quaternion (normalised here)."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q_wxyz)
    T[:3, 3] = np.asarray(t_m, dtype=np.float64).reshape(3)
    return T


def tq_from_pose(T: ArrayLike) -> tuple[F64, F64]:
    """(t, q_wxyz) of a 4x4 rigid transform; q unit norm with w >= 0."""
    M = np.asarray(T, dtype=np.float64)
    return M[:3, 3].copy(), matrix_to_quat(M[:3, :3])


def rotation_angle_rad(T_or_R: ArrayLike) -> float:
    """Angle of the rotation part (geodesic distance to the identity), in [0, pi]."""
    M = np.asarray(T_or_R, dtype=np.float64)
    R = M[:3, :3]
    c = 0.5 * (float(np.trace(R)) - 1.0)
    return math.acos(float(np.clip(c, -1.0, 1.0)))


def angle_errors_deg(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float, float]:
    """|roll|, |pitch|, |yaw| in degrees of the error rotation R_true^T R_est (evaluation helper).

    Works for 4x4 poses or 3x3 rotations. The error rotation is decomposed Z-Y-X like
    `euler_from_quat`; all three are zero iff the rotations agree.
    """
    A = np.asarray(T_est, dtype=np.float64)[:3, :3]
    B = np.asarray(T_true, dtype=np.float64)[:3, :3]
    roll, pitch, yaw = euler_from_quat(matrix_to_quat(B.T @ A))
    return abs(math.degrees(roll)), abs(math.degrees(pitch)), abs(math.degrees(yaw))
