"""Simulated body IMU from a pose trajectory, consistent with ``VisualInertialUkf``'s discrete model.

Given body poses T_world_body (world NED, body FRD) at frame times, a C2 cubic spline through the
positions and a cubic spline through unwrapped rotation vectors relative to the first frame give a
smooth trajectory; it is sampled at the IMU rate and each sample is the zero-order-hold input that
reproduces the next sample exactly under the filter's integration:

  gyro_i  = log(R_iᵀ R_{i+1}) / dt                 (body rate held over [t_i, t_{i+1}])
  accel_i = R_iᵀ ((v_{i+1} - v_i) / dt - g_world)  (specific force)

so noise-free samples integrate back to the spline (to O(dt²) in position). Noise and constant
biases are added on top (white noise std = density * sqrt(rate)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from flightd.vo.ukf import GRAVITY_NED_MPS2, ImuNoise, exp_so3, log_so3

__all__ = ["ImuTrack", "imu_from_poses"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ImuTrack:
    t_s: F64  # (M,) sample times; sample i holds over [t_s[i], t_s[i] + dt_s]
    dt_s: float
    gyro_radps: F64  # (M, 3) measured (noise + bias)
    accel_mps2: F64  # (M, 3)
    T_world_body: F64  # (M + 1, 4, 4) true poses at the sample times (and one past the end)
    v_world_mps: F64  # (M + 1, 3) true velocity
    gyro_bias_radps: F64
    accel_bias_mps2: F64

    def sample_index(self, t_s: float) -> int:
        return int(np.clip(np.floor(t_s / self.dt_s + 1e-9), 0, len(self.t_s) - 1))


def imu_from_poses(
    T_world_body: F64,
    fps: float,
    rate_hz: float,
    rng: np.random.Generator,
    noise: ImuNoise | None = None,
    *,
    gyro_bias_radps: F64 | None = None,
    accel_bias_mps2: F64 | None = None,
) -> ImuTrack:
    """IMU samples over the span of the poses (frame k at t = k / fps)."""
    T = np.asarray(T_world_body, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 4:
        raise ValueError(f"T_world_body: expected (N>=4, 4, 4), got {T.shape}")
    noise = noise or ImuNoise()
    n = len(T)
    t_frames = np.arange(n) / fps
    # Rotation vectors relative to the first frame, unwrapped frame to frame (a spline through them
    # is smooth as long as the total rotation stays below pi, true for these short sequences).
    R0 = T[0, :3, :3]
    rv = np.zeros((n, 3))
    for k in range(1, n):
        rv[k] = log_so3(R0.T @ T[k, :3, :3])
    pos_spline = CubicSpline(t_frames, T[:, :3, 3], bc_type="natural")
    rot_spline = CubicSpline(t_frames, rv, bc_type="natural")
    dt = 1.0 / rate_hz
    m = int(np.ceil(t_frames[-1] / dt - 1e-9))  # samples cover the last frame time
    t = np.arange(m + 1) * dt
    p = pos_spline(t)
    v = pos_spline(t, 1)
    R = np.stack([R0 @ exp_so3(r) for r in rot_spline(t)])
    gyro = np.stack([log_so3(R[i].T @ R[i + 1]) / dt for i in range(m)])
    a_w = (v[1:] - v[:-1]) / dt
    accel = np.einsum("nji,nj->ni", R[:m], a_w - GRAVITY_NED_MPS2)
    bg = np.zeros(3) if gyro_bias_radps is None else np.asarray(gyro_bias_radps, dtype=np.float64)
    ba = np.zeros(3) if accel_bias_mps2 is None else np.asarray(accel_bias_mps2, dtype=np.float64)
    sg = noise.gyro_radps_sqrthz * np.sqrt(rate_hz)
    sa = noise.accel_mps2_sqrthz * np.sqrt(rate_hz)
    gyro_meas = gyro + bg + rng.normal(0.0, sg, gyro.shape)
    accel_meas = accel + ba + rng.normal(0.0, sa, accel.shape)
    Tb = np.zeros((m + 1, 4, 4))
    Tb[:, :3, :3] = R
    Tb[:, :3, 3] = p
    Tb[:, 3, 3] = 1.0
    return ImuTrack(
        np.asarray(t[:m], dtype=np.float64),
        dt,
        gyro_meas,
        accel_meas,
        Tb,
        np.asarray(v, dtype=np.float64),
        bg,
        ba,
    )
