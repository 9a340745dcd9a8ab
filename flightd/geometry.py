"""Rotations and small vector helpers on plain float tuples (the hot paths call them at 200-1000 Hz,
where numpy's per-call overhead costs more than the arithmetic).

Quaternions are (w, x, y, z), Hamilton, rotating body vectors into the world (as MAVLink sends
them). Euler angles are Z-Y-X (yaw, pitch, roll), as MAVLink ATTITUDE reports them.
"""

from __future__ import annotations

import math

from flightd.msgs import IDENTITY_Q, ZERO3, Quat, Vec3

__all__ = ["IDENTITY_Q", "ZERO3", "Quat", "Vec3"]


def q_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def q_conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def q_normalized(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 1e-12 or not math.isfinite(n):
        return IDENTITY_Q
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def q_rotate(q: Quat, v: Vec3) -> Vec3:
    """R(q) v: a body vector expressed in the world frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v ; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def q_rotate_inv(q: Quat, v: Vec3) -> Vec3:
    """R(q)^T v: a world vector expressed in the body frame."""
    return q_rotate(q_conj(q), v)


def q_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    ang = math.sqrt(rx * rx + ry * ry + rz * rz)
    if ang < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * ang) / ang
    return (math.cos(0.5 * ang), rx * s, ry * s, rz * s)


def q_to_rotvec(q: Quat) -> Vec3:
    """Rotation vector of q along the shortest path (angle in [0, pi])."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def q_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """Z-Y-X (yaw, then pitch, then roll) Euler angles, as MAVLink ATTITUDE uses them."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def q_to_euler(q: Quat) -> Vec3:
    """(roll, pitch, yaw) in rad, Z-Y-X; pitch is clamped at +-90 deg."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def q_yaw(q: Quat) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def q_tilt_rad(q: Quat) -> float:
    """Angle between the body z axis and the world z axis."""
    x, y = q[1], q[2]
    c = 1.0 - 2.0 * (x * x + y * y)  # R33
    return math.acos(max(-1.0, min(1.0, c)))


def limit_tilt(q: Quat, max_tilt_rad: float) -> Quat:
    """q with its tilt (swing of body z away from world z) scaled down to at most max_tilt_rad.

    Swing-twist split: q = q_swing * q_twist with q_twist about z, q_swing about a horizontal axis.
    The heading (twist) is kept.
    """
    tilt = q_tilt_rad(q)
    if tilt <= max_tilt_rad:
        return q
    bx, by, _ = q_rotate(q, (0.0, 0.0, 1.0))  # body z in the world
    # e_z x b = (-by, bx, 0): the horizontal swing axis
    s = math.hypot(bx, by)
    if s < 1e-9:  # upside down: no unique axis, use body x's horizontal part
        ax, ay = 1.0, 0.0
    else:
        ax, ay = -by / s, bx / s
    half = 0.5 * tilt
    q_swing = (math.cos(half), ax * math.sin(half), ay * math.sin(half), 0.0)
    q_twist = q_mul(q_conj(q_swing), q)
    half = 0.5 * max_tilt_rad
    q_swing_lim = (math.cos(half), ax * math.sin(half), ay * math.sin(half), 0.0)
    return q_normalized(q_mul(q_swing_lim, q_twist))


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion; raises ValueError for a non-finite or near-zero one (input validation)."""
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"cannot normalise quaternion {q}")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_yaw(yaw_rad: float) -> Quat:
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def is_finite_vec(v: tuple[float, ...]) -> bool:
    return all(math.isfinite(c) for c in v)


# Names used across flightd for the same operations.
quat_rotate = q_rotate
quat_conj = q_conj
yaw_from_quat = q_yaw
