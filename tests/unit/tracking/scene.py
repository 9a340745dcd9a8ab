"""Synthetic streams for the tracker tests: a vehicle moving in front of a wall, odometry from the
true trajectory, and detection frames with distance-proportional noise, misses and outliers.

Frames as in flightd.msgs. The wall is the plane x_ned = wall_x_m; its targets are world points on
it. The camera is the rig's RGB camera at arm tilt 0 (looking along body +x).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from flightd.geometry import q_conj, q_from_euler, q_mul, q_rotate, q_to_rotvec
from flightd.msgs import Detections3D, Odometry, Quat, TargetPoint, Vec3
from flightd.perception.extrinsics import RigExtrinsics, inv_T

T_BODY_CAM = RigExtrinsics().T_body_cam(0.0)
T_CAM_BODY = inv_T(T_BODY_CAM)
CAM_X_BODY_M = float(T_BODY_CAM[0, 3])  # camera optical centre ahead of the body origin


@dataclass(frozen=True)
class Motion:
    """p(t) = amp sin(2 pi f t) per axis, roll/pitch/yaw(t) = amp sin(2 pi f t): smooth, analytic."""

    p0_ned_m: Vec3 = (0.0, 0.0, -1.5)
    amp_ned_m: Vec3 = (0.0, 0.0, 0.0)
    f_hz: float = 0.3
    amp_rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    f_rot_hz: float = 0.2
    yaw0_rad: float = 0.0
    yaw_rate_radps: float = 0.0

    def p(self, t: float) -> Vec3:
        s = math.sin(2 * math.pi * self.f_hz * t)
        return (
            self.p0_ned_m[0] + self.amp_ned_m[0] * s,
            self.p0_ned_m[1] + self.amp_ned_m[1] * s,
            self.p0_ned_m[2] + self.amp_ned_m[2] * s,
        )

    def v(self, t: float) -> Vec3:
        c = 2 * math.pi * self.f_hz * math.cos(2 * math.pi * self.f_hz * t)
        return (self.amp_ned_m[0] * c, self.amp_ned_m[1] * c, self.amp_ned_m[2] * c)

    def q(self, t: float) -> Quat:
        s = math.sin(2 * math.pi * self.f_rot_hz * t)
        r, p, y = (a * s for a in self.amp_rpy_rad)
        return q_from_euler(r, p, self.yaw0_rad + self.yaw_rate_radps * t + y)

    def w(self, t: float) -> Vec3:
        # body rates from q(t): rotvec(q(t-h)^-1 q(t+h)) / 2h (central difference, exact to O(h^2))
        h = 1e-5
        r = q_to_rotvec(q_mul(q_conj(self.q(t - h)), self.q(t + h)))
        return (r[0] / (2 * h), r[1] / (2 * h), r[2] / (2 * h))

    def odometry(self, t: float, reset_counter: int = 0) -> Odometry:
        return Odometry(t, self.p(t), self.v(t), self.q(t), self.w(t), reset_counter=reset_counter)

    def to_cam(self, t: float, p_world_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera optical frame at time t."""
        q = self.q(t)
        p = np.asarray(self.p(t))
        out = []
        for pw in np.asarray(p_world_m, dtype=np.float64).reshape(-1, 3):
            pb = q_rotate(q_conj(q), tuple(pw - p))
            out.append(T_CAM_BODY[:3, :3] @ np.asarray(pb) + T_CAM_BODY[:3, 3])
        return np.asarray(out).reshape(-1, 3)


def target_ahead(
    range_m: float, motion: Motion, offset_ey_m: float = 0.0, offset_ez_m: float = 0.0
) -> np.ndarray:
    """A world point `range_m` in front of the camera at t = 0 (yaw 0), shifted east/down."""
    p = motion.p(0.0)
    return np.array(
        [p[0] + CAM_X_BODY_M + range_m, p[1] + offset_ey_m, p[2] + offset_ez_m + T_BODY_CAM[2, 3]]
    )


@dataclass
class DetectorModel:
    """Blob-detector-like frames: hit rate, noise sigma0 + k d, outliers on the wall near the target."""

    tp_rate: float = 0.9
    sigma_m: float = 0.004
    sigma_per_m: float = 0.006
    outliers_per_frame: float = 8.5
    outlier_half_width_m: float = 1.0  # outliers uniform in a square of this half side on the wall
    outlier_depth_sigma_m: float = 0.02
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def frame(self, t: float, frame_id: int, motion: Motion, targets: list[np.ndarray]) -> Detections3D:
        pts: list[TargetPoint] = []
        for tgt in targets:
            d = float(np.linalg.norm(motion.to_cam(t, tgt)[0]))
            if self.rng.random() < self.tp_rate:
                noisy = tgt + self.rng.normal(0.0, self.sigma_m + self.sigma_per_m * d, 3)
                pts.append(_tp(motion.to_cam(t, noisy)[0]))
        centre = targets[0]
        for _ in range(self.rng.poisson(self.outliers_per_frame)):
            o = centre + np.array(
                [
                    self.rng.normal(0.0, self.outlier_depth_sigma_m),
                    self.rng.uniform(-self.outlier_half_width_m, self.outlier_half_width_m),
                    self.rng.uniform(-self.outlier_half_width_m, self.outlier_half_width_m),
                ]
            )
            pts.append(_tp(motion.to_cam(t, o)[0]))
        order = self.rng.permutation(len(pts))  # the detector's order says nothing
        return Detections3D(t, frame_id, tuple(pts[i] for i in order))


def _tp(p_cam: np.ndarray) -> TargetPoint:
    return TargetPoint((float(p_cam[0]), float(p_cam[1]), float(p_cam[2])), True, 0.0, 0.0, 1.0)


def run(
    tracker,
    motion: Motion,
    duration_s: float,
    frames: Callable[[float, int], Detections3D | None],
    *,
    odom_hz: float = 200.0,
    det_hz: float = 10.0,
    t0_s: float = 0.0,
    on_tick: Callable[[float], None] | None = None,
) -> None:
    """Feed odometry at odom_hz and a frame every 1/det_hz (delivered with its own capture time)."""
    n_odom = round(duration_s * odom_hz)
    every = round(odom_hz / det_hz)
    fid = 0
    for i in range(n_odom + 1):
        t = t0_s + i / odom_hz
        tracker.on_odometry(motion.odometry(t))
        if i % every == 0:
            f = frames(t, fid)
            fid += 1
            if f is not None:
                tracker.on_detections(f, T_BODY_CAM)
        tracker.predict(t)
        if on_tick is not None:
            on_tick(t)


def ticks(duration_s: float, hz: float, t0_s: float = 0.0) -> Iterator[float]:
    for i in range(round(duration_s * hz) + 1):
        yield t0_s + i / hz
