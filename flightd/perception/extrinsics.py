"""Rigid transforms of the sensor rig: body -> arm (servo tilt) -> RGB camera and end-effector tip,
body -> ToF. Pure numpy, no state beyond the configured geometry.

Frames
- body: FRD (x forward, y right, z down), origin at the vehicle's reference point.
- arm: rigidly attached to the tilting arm, origin at the tilt pivot; at tilt 0 its axes coincide
  with body's, so arm offsets read as "FRD at tilt 0".
- cam, tof: OpenCV optical frames (x right, y down, z forward). With zero mount rotation a sensor
  looks along its parent's +x: optical z = FRD x, optical x = FRD y, optical y = FRD z
  (`R_FRD_OPT`). At tilt 0 the RGB camera therefore looks along body +x.

Notation (Drake / STYLE.md 2): `T_a_b` is the 4x4 homogeneous transform that maps points given in
frame b into frame a, p_a = T_a_b p_b; `R_a_b` is its rotation, `t_a_b` (= origin of b in a) its
translation. Composition: T_a_c = T_a_b T_b_c; inverse: T_b_a = [R^T, -R^T t; 0, 1].

Arm tilt: the arm turns by `angle_rad` about the unit axis `tilt_axis_frd` through `pivot_frd_m`
(right-hand rule), R_body_arm = Rodrigues(axis, angle), t_body_arm = pivot. The default axis is
body -y, so a positive angle tilts the camera's view down (0 = forward, +90 deg = straight down,
as the simulator's servo declares it).

Mount rotations `rpy_deg = (roll, pitch, yaw)` are extra rotations of a sensor about its parent's
FRD axes on top of the nominal orientation, composed yaw-pitch-roll as the per-axis quaternions are
multiplied (q = q_z(yaw) q_y(pitch) q_x(roll)): R_parent_sensor = Rz(yaw) Ry(pitch) Rx(roll) R_FRD_OPT.

Planes: n . x + d = 0 in frame a becomes n_b = R_b_a n_a, d_b = d_a - n_b . t_b_a in frame b.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.schema import ConfigError, param, section

FloatArray = NDArray[np.float64]

# Columns: optical x, y, z expressed in FRD (x right -> FRD y, y down -> FRD z, z forward -> FRD x).
R_FRD_OPT: FloatArray = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
R_FRD_OPT.setflags(write=False)


# --- config ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmGeometry:
    """The tilting arm that carries the RGB camera and the end effector (offsets in the arm frame)."""

    pivot_frd_m: tuple[float, float, float] = param(
        (0.20, 0.0, 0.0), "m", -3.0, 3.0, "tilt pivot in body FRD (the servo shaft on the rotor arm)"
    )
    tilt_axis_frd: tuple[float, float, float] = param(
        (0.0, -1.0, 0.0), "", -1.0, 1.0, "tilt axis in body FRD (normalised); -y: positive angle looks down"
    )
    cam_arm_m: tuple[float, float, float] = param(
        (0.25, 0.0, -0.06), "m", -3.0, 3.0, "RGB camera optical centre in the arm frame"
    )
    cam_rpy_deg: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "deg", -180.0, 180.0, "RGB camera mount rotation (roll, pitch, yaw) about arm FRD"
    )
    tip_arm_m: tuple[float, float, float] = param(
        (0.80, 0.0, 0.0), "m", -3.0, 3.0, "end-effector tip in the arm frame (arm + peg close to 1 m)"
    )

    def validate(self) -> None:
        if math.hypot(*self.tilt_axis_frd) < 1e-6:
            raise ConfigError(f"tilt_axis_frd must be a non-zero vector, is {self.tilt_axis_frd}")


@dataclass(frozen=True)
class ToFMount:
    """The ToF camera, rigid on the body."""

    p_frd_m: tuple[float, float, float] = param(
        (0.18, 0.0, 0.10), "m", -3.0, 3.0, "ToF optical centre in body FRD"
    )
    rpy_deg: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "deg", -180.0, 180.0, "ToF mount rotation (roll, pitch, yaw) about body FRD"
    )


@dataclass(frozen=True)
class RigGeometry:
    """Where the sensors and the end effector sit on the vehicle."""

    arm: ArmGeometry = section(ArmGeometry, "tilting arm: RGB camera and end-effector tip")
    tof: ToFMount = section(ToFMount, "ToF camera on the body")


# --- rigid-transform helpers -------------------------------------------------------------------------


def make_T(R: ArrayLike, t: ArrayLike) -> FloatArray:
    """4x4 homogeneous transform from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def inv_T(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform: [R^T, -R^T t; 0, 1] (exact, no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R_t = T[:3, :3].T
    return make_T(R_t, -R_t @ T[:3, 3])


def apply_T(T: ArrayLike, p: ArrayLike) -> FloatArray:
    """Points (..., 3) in frame b -> frame a, given T_a_b."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def rot_from_quat(q: tuple[float, float, float, float]) -> FloatArray:
    """Rotation matrix of a unit quaternion (w, x, y, z), Hamilton, body -> world."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_axis_angle(axis: ArrayLike, angle_rad: float) -> FloatArray:
    """Rotation by `angle_rad` about `axis` (right-hand rule), Rodrigues: I + s K + (1 - c) K^2."""
    a = np.asarray(axis, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError(f"rotation axis must be non-zero, is {tuple(a)}")
    x, y, z = a / n
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def rot_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Rz(yaw) Ry(pitch) Rx(roll): the aerospace order, q = q_z q_y q_x."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ Ry @ Rx


def mount_rotation(rpy_deg: tuple[float, float, float]) -> FloatArray:
    """R_parent_sensor of an optical sensor mounted with `rpy_deg` on an FRD parent."""
    roll, pitch, yaw = (math.radians(v) for v in rpy_deg)
    return rot_rpy(roll, pitch, yaw) @ R_FRD_OPT


def transform_plane(n_a: ArrayLike, d_a: float, T_b_a: ArrayLike) -> tuple[FloatArray, float]:
    """Plane n . x + d = 0 given in frame a -> the same plane in frame b.

    x_a = R^T (x_b - t) with R = R_b_a, t = t_b_a, so n_a . R^T (x_b - t) + d_a = 0 gives
    n_b = R n_a and d_b = d_a - n_b . t. The normal keeps its physical direction.
    """
    T = np.asarray(T_b_a, dtype=np.float64)
    n_b = T[:3, :3] @ np.asarray(n_a, dtype=np.float64)
    return n_b, float(d_a - n_b @ T[:3, 3])


# --- the rig -----------------------------------------------------------------------------------------


class RigExtrinsics:
    """The rig's transforms as functions of the arm tilt; constants are computed once here."""

    def __init__(self, geometry: RigGeometry | None = None) -> None:
        g = geometry or RigGeometry()
        g.arm.validate()
        self.geometry = g
        self._pivot_body_m = np.asarray(g.arm.pivot_frd_m, dtype=np.float64)
        self._axis_body = np.asarray(g.arm.tilt_axis_frd, dtype=np.float64)
        self._axis_body = self._axis_body / np.linalg.norm(self._axis_body)
        self._T_arm_cam = make_T(mount_rotation(g.arm.cam_rpy_deg), g.arm.cam_arm_m)
        self._p_tip_arm_m = np.asarray(g.arm.tip_arm_m, dtype=np.float64)
        self._T_body_tof = make_T(mount_rotation(g.tof.rpy_deg), g.tof.p_frd_m)
        self._T_body_tof.setflags(write=False)

    @property
    def tilt_axis_body(self) -> FloatArray:
        """Unit tilt axis in body FRD."""
        return self._axis_body.copy()

    def T_body_arm(self, angle_rad: float) -> FloatArray:
        """Arm frame in body: rotation about the tilt axis through the pivot."""
        return make_T(rot_axis_angle(self._axis_body, angle_rad), self._pivot_body_m)

    def T_body_cam(self, angle_rad: float) -> FloatArray:
        """RGB camera (optical) in body at arm tilt `angle_rad`: T_body_arm(angle) T_arm_cam."""
        return self.T_body_arm(angle_rad) @ self._T_arm_cam

    def T_body_tof(self) -> FloatArray:
        """ToF (optical) in body; rigid."""
        return self._T_body_tof.copy()

    def T_cam_tof(self, angle_rad: float) -> FloatArray:
        """ToF points into the RGB camera frame: inv(T_body_cam(angle)) T_body_tof."""
        return inv_T(self.T_body_cam(angle_rad)) @ self._T_body_tof

    def p_tip_body(self, angle_rad: float) -> FloatArray:
        """End-effector tip in body FRD, metres: pivot + R_body_arm(angle) p_tip_arm."""
        return self._pivot_body_m + rot_axis_angle(self._axis_body, angle_rad) @ self._p_tip_arm_m

    def p_tip_cam(self) -> FloatArray:
        """End-effector tip in the RGB camera frame, metres; independent of the tilt (both ride the arm)."""
        return apply_T(inv_T(self._T_arm_cam), self._p_tip_arm_m)
