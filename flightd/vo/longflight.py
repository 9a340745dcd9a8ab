"""Long simulated flights (minutes) in a RoomScene, sampled at the IMU rate, with their IMU track.

``synth.random_trajectory`` redraws the whole flight whenever it breaks the clearance margin, which
never succeeds for a 10-minute flight, and ``imusim.imu_from_poses`` fits one spline through rotation
vectors relative to the first frame, valid only while the total rotation stays below pi. The flights
here are built to stay clear and are differentiated sample to sample, so both limits go away:

- Position: straight segments between random waypoints, each flown with a minimum-jerk profile
  (s = 10τ³ - 15τ⁴ + 6τ⁵: velocity and acceleration zero at each waypoint, acceleration continuous).
  A segment is accepted only if every point along it keeps ``margin_m`` from walls and boxes, so the
  flight never needs a redraw.
- Yaw: an Ornstein-Uhlenbeck yaw rate (time constant ``yaw_tau_s``), clipped to ``max_yaw_rate_radps``.
- Roll and pitch follow the low-pass filtered horizontal acceleration like a multirotor
  (pitch = -atan(a_fwd / g), roll = atan(a_right / g), clipped to ``max_tilt_rad``).

Frames: world NED, body FRD (as ``flightd.vo.ukf``); the camera is ``T_body_cam_forward``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightd.vo.imusim import ImuTrack
from flightd.vo.synth import GRAVITY_MPS2, RoomScene, T_body_cam_forward
from flightd.vo.ukf import GRAVITY_NED_MPS2, ImuNoise, log_so3_batch

__all__ = ["LongFlight", "LongFlightConfig", "euler_to_matrix_batch", "imu_for_flight", "long_flight"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class LongFlightConfig:
    duration_s: float = 600.0
    rate_hz: float = 75.0  # sample (IMU) rate; camera frames are every `frame_every` samples
    frame_every: int = 10  # 75 Hz / 10 = 7.5 fps (every fourth frame of a 30 fps camera)
    margin_m: float = 0.6
    segment_len_m: tuple[float, float] = (0.8, 3.0)
    mean_speed_mps: tuple[float, float] = (0.25, 0.6)  # per segment; the peak is 1.875x this
    altitude_band: tuple[float, float] = (0.3, 0.7)  # of the room height, from the ceiling
    yaw_tau_s: float = 2.0
    yaw_rate_sigma_radps: float = 0.3  # stationary std of the OU yaw rate
    max_yaw_rate_radps: float = 0.6
    tilt_lag_s: float = 0.3
    max_tilt_rad: float = math.radians(12.0)

    @property
    def fps(self) -> float:
        return self.rate_hz / self.frame_every


@dataclass(frozen=True)
class LongFlight:
    """True flight sampled at ``rate_hz``: sample i at t = i / rate_hz."""

    config: LongFlightConfig
    t_s: F64  # (M,)
    T_world_body: F64  # (M, 4, 4)
    v_world_mps: F64  # (M, 3)

    @property
    def frame_indices(self) -> NDArray[np.int64]:
        return np.arange(0, len(self.t_s), self.config.frame_every, dtype=np.int64)

    def frame_poses_cam(self) -> F64:
        """(N, 4, 4) T_world_cam of the camera frames."""
        return self.T_world_body[self.frame_indices] @ T_body_cam_forward()


def euler_to_matrix_batch(roll: F64, pitch: F64, yaw: F64) -> F64:
    """(N, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll) (the convention of ``poses.quat_from_euler``)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty((len(roll), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def _clear_segment(scene: RoomScene, a: F64, b: F64, margin_m: float) -> bool:
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / 0.05) + 1)
    return all(scene.clearance_m(a + (b - a) * s) >= margin_m for s in np.linspace(0.0, 1.0, n))


def _waypoint_positions(scene: RoomScene, cfg: LongFlightConfig, rng: np.random.Generator) -> F64:
    """Positions (M, 3) at rate_hz along clear min-jerk segments, exactly M = duration * rate samples."""
    lo, hi = scene.room_min_m.astype(float), scene.room_max_m.astype(float)
    h = hi[2] - lo[2]
    z_lo, z_hi = lo[2] + cfg.altitude_band[0] * h, lo[2] + cfg.altitude_band[1] * h
    box_lo = np.array([lo[0] + cfg.margin_m, lo[1] + cfg.margin_m, z_lo])
    box_hi = np.array([hi[0] - cfg.margin_m, hi[1] - cfg.margin_m, z_hi])
    for _ in range(10_000):
        p = rng.uniform(box_lo, box_hi)
        if scene.clearance_m(p) >= cfg.margin_m:
            break
    else:
        raise RuntimeError("long_flight: no clear start point in the room")
    n_total = round(cfg.duration_s * cfg.rate_hz)
    chunks: list[F64] = [p[None, :]]
    n = 1
    while n < n_total:
        for _ in range(2000):
            direction = rng.normal(size=3)
            direction[2] *= 0.3  # mostly horizontal legs
            direction /= np.linalg.norm(direction)
            q = p + direction * rng.uniform(*cfg.segment_len_m)
            if np.all(q >= box_lo) and np.all(q <= box_hi) and _clear_segment(scene, p, q, cfg.margin_m):
                break
        else:
            raise RuntimeError("long_flight: no clear segment from the current waypoint")
        length = float(np.linalg.norm(q - p))
        seg_s = length / rng.uniform(*cfg.mean_speed_mps)
        m = max(2, round(seg_s * cfg.rate_hz))
        tau = np.arange(1, m + 1) / m
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        chunks.append(p + s[:, None] * (q - p))
        n += m
        p = q
    return np.concatenate(chunks)[:n_total]


def long_flight(
    scene: RoomScene, rng: np.random.Generator, cfg: LongFlightConfig | None = None
) -> LongFlight:
    """A deterministic (under ``rng``) clear flight of ``cfg.duration_s`` in ``scene``."""
    cfg = cfg or LongFlightConfig()
    if cfg.frame_every < 1 or not cfg.rate_hz > 0 or not cfg.duration_s > 0:
        raise ValueError(f"long_flight: bad config {cfg}")
    dt = 1.0 / cfg.rate_hz
    p = _waypoint_positions(scene, cfg, rng)
    n = len(p)
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    # Yaw: OU yaw rate, exact discretisation, clipped.
    c = math.exp(-dt / cfg.yaw_tau_s)
    sd = cfg.yaw_rate_sigma_radps * math.sqrt(1.0 - c * c)
    noise = rng.standard_normal(n)
    yaw_rate = np.empty(n)
    r = rng.uniform(-cfg.yaw_rate_sigma_radps, cfg.yaw_rate_sigma_radps)
    for i in range(n):
        yaw_rate[i] = r
        r = min(max(c * r + sd * noise[i], -cfg.max_yaw_rate_radps), cfg.max_yaw_rate_radps)
    yaw = rng.uniform(-math.pi, math.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1]) * dt])
    # Tilt follows the low-pass filtered acceleration (first-order lag).
    k = min(1.0, dt / cfg.tilt_lag_s)
    a_f = np.empty_like(a)
    acc = np.zeros(3)
    for i in range(n):
        acc += (a[i] - acc) * k
        a_f[i] = acc
    a_fwd = a_f[:, 0] * np.cos(yaw) + a_f[:, 1] * np.sin(yaw)
    a_right = -a_f[:, 0] * np.sin(yaw) + a_f[:, 1] * np.cos(yaw)
    pitch = np.clip(-np.arctan2(a_fwd, GRAVITY_MPS2), -cfg.max_tilt_rad, cfg.max_tilt_rad)
    roll = np.clip(np.arctan2(a_right, GRAVITY_MPS2), -cfg.max_tilt_rad, cfg.max_tilt_rad)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = euler_to_matrix_batch(roll, pitch, yaw)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return LongFlight(cfg, np.arange(n) * dt, T, v)


def imu_for_flight(
    flight: LongFlight,
    rng: np.random.Generator,
    noise: ImuNoise | None = None,
    *,
    gyro_bias_radps: F64 | None = None,
    accel_bias_mps2: F64 | None = None,
) -> ImuTrack:
    """IMU samples of the flight, one per interval [t_i, t_i+1] (the ``ImuTrack`` convention).

    gyro_i = log(R_iᵀ R_i+1) / dt (the exact constant rate over the interval), accel_i =
    R_iᵀ ((v_i+1 - v_i) / dt - g): integrating them noise-free reproduces the samples.
    """
    noise = noise or ImuNoise()
    T = flight.T_world_body
    dt = 1.0 / flight.config.rate_hz
    R = T[:, :3, :3]
    gyro = log_so3_batch(np.einsum("nji,njk->nik", R[:-1], R[1:])) / dt
    a_w = np.diff(flight.v_world_mps, axis=0) / dt
    accel = np.einsum("nji,nj->ni", R[:-1], a_w - GRAVITY_NED_MPS2)
    bg = np.zeros(3) if gyro_bias_radps is None else np.asarray(gyro_bias_radps, dtype=np.float64)
    ba = np.zeros(3) if accel_bias_mps2 is None else np.asarray(accel_bias_mps2, dtype=np.float64)
    rate = flight.config.rate_hz
    gyro_meas = gyro + bg + rng.normal(0.0, noise.gyro_radps_sqrthz * math.sqrt(rate), gyro.shape)
    accel_meas = accel + ba + rng.normal(0.0, noise.accel_mps2_sqrthz * math.sqrt(rate), accel.shape)
    return ImuTrack(
        flight.t_s[:-1].copy(), dt, gyro_meas, accel_meas, T.copy(), flight.v_world_mps.copy(), bg, ba
    )
