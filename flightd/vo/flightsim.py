"""Closed-loop GPS-denied path following: a multirotor point mass flies a waypoint path in the
rendered room using only the UKF estimate (IMU + visual odometry on frames rendered from the TRUE
pose). Pure simulation core (no asyncio); ``flightd.vo.evaluate`` and the tests drive it.

Frames: world NED (the room of ``flightd.vo.synth``), body FRD, camera optical, forward camera
(``synth.T_body_cam_forward``).

Vehicle: p̈ = a_act + w, where a_act follows the commanded acceleration through a first-order lag
(τ = ``actuator_tau_s``, the attitude loop) and w is an Ornstein-Uhlenbeck gust. The attitude is the
multirotor's: body z along -(a - g) (thrust opposes the specific force) at a fixed yaw, so the
camera tilts with every acceleration. The IMU measures exactly that motion (gyro = the rate between
consecutive attitudes, accel = R_wbᵀ (a - g)) plus noise and constant biases.

Controller: a_cmd = a_ref + k_p (p_ref - p̂) + k_d (v_ref - v̂) + k_i ∫(p_ref - p̂) dt, clipped to the
acceleration limits (integral clamped against wind-up), with (p̂, v̂) from the UKF only. The
reference stops at every waypoint (trapezoidal speed per segment), as a mission would for a square
survey path.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flightd.vo.classical import ClassicalConfig, ClassicalOdometry
from flightd.vo.dataset import SEVEN_SCENES, Intrinsics, RgbdFrame
from flightd.vo.synth import DepthNoise, RoomScene, T_body_cam_forward
from flightd.vo.ukf import GRAVITY_NED_MPS2, ImuNoise, VisualInertialUkf, log_so3

__all__ = ["FlightConfig", "FlightResult", "PathReference", "fly_path", "path_deviation_m", "square_path"]

F64 = NDArray[np.float64]


def square_path(center_ne_m: tuple[float, float], side_m: float, altitude_m: float) -> F64:
    """Closed square (5 waypoints, NED) around ``center_ne_m`` at ``altitude_m`` above the floor."""
    cn, ce = center_ne_m
    h = side_m / 2.0
    z = -altitude_m
    return np.array(
        [
            [cn - h, ce - h, z],
            [cn + h, ce - h, z],
            [cn + h, ce + h, z],
            [cn - h, ce + h, z],
            [cn - h, ce - h, z],
        ]
    )


class PathReference:
    """p_ref(t), v_ref(t), a_ref(t) along a polyline, stopping at every waypoint.

    Each segment is a trapezoidal speed profile with cruise ``speed_mps`` and ``accel_mps2``
    (triangular on short segments); ``hold_s`` of hover before the first and after the last.
    """

    def __init__(self, waypoints_m: F64, speed_mps: float, accel_mps2: float, hold_s: float = 1.0) -> None:
        self.wps = np.asarray(waypoints_m, dtype=np.float64)
        if self.wps.ndim != 2 or self.wps.shape[1] != 3 or len(self.wps) < 2:
            raise ValueError(f"waypoints_m: expected (K>=2, 3), got {self.wps.shape}")
        if not (speed_mps > 0 and accel_mps2 > 0):
            raise ValueError(f"speed_mps and accel_mps2 must be > 0, are {speed_mps}, {accel_mps2}")
        self.hold_s = hold_s
        self._segs: list[tuple[float, F64, F64, float, float, float]] = []  # t0, p0, dir, L, v, t_acc
        t = hold_s
        for a, b in itertools.pairwise(self.wps):
            L = float(np.linalg.norm(b - a))
            if L < 1e-9:
                continue
            v = min(speed_mps, math.sqrt(L * accel_mps2))  # triangular when too short to cruise
            t_acc = v / accel_mps2
            dur = 2 * t_acc + (L - v * t_acc) / v
            self._segs.append((t, a, (b - a) / L, L, v, t_acc))
            t += dur
        self.accel = accel_mps2
        self.t_end_s = t
        self.duration_s = t + hold_s

    def __call__(self, t_s: float) -> tuple[F64, F64, F64]:
        z = np.zeros(3)
        if t_s < self.hold_s or not self._segs:
            return self.wps[0].copy(), z, z.copy()
        for t0, p0, d, L, v, t_acc in self._segs:
            t_cruise = (L - v * t_acc) / v
            dur = 2 * t_acc + t_cruise
            if t_s < t0 + dur:
                tau = t_s - t0
                a = self.accel
                if tau < t_acc:
                    s, sd, sdd = 0.5 * a * tau * tau, a * tau, a
                elif tau < t_acc + t_cruise:
                    s, sd, sdd = 0.5 * v * t_acc + v * (tau - t_acc), v, 0.0
                else:
                    r = dur - tau
                    s, sd, sdd = L - 0.5 * a * r * r, a * r, -a
                return p0 + d * s, d * sd, d * sdd
        return self.wps[-1].copy(), z, z.copy()


def path_deviation_m(p_m: F64, waypoints_m: F64) -> F64:
    """Distance of each point (N,3) to the polyline (K,3)."""
    P = np.asarray(p_m, dtype=np.float64).reshape(-1, 3)
    best = np.full(len(P), np.inf)
    for a, b in itertools.pairwise(waypoints_m):
        ab = b - a
        L2 = float(ab @ ab)
        u = np.zeros(len(P)) if L2 < 1e-18 else np.clip((P - a) @ ab / L2, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(P - (a + u[:, None] * ab), axis=1))
    return best


def _attitude(a_world: F64, yaw_rad: float) -> F64:
    """R_world_body of a multirotor whose thrust produces a_world at heading yaw (body z = -f̂)."""
    f = a_world - GRAVITY_NED_MPS2  # specific force in the world
    z_b = -f / np.linalg.norm(f)
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = np.cross(y_b, z_b)
    return np.column_stack([x_b, y_b, z_b])


@dataclass(frozen=True)
class FlightConfig:
    side_m: float = 2.0
    altitude_m: float = 1.5
    center_ne_m: tuple[float, float] = (4.0, 3.0)  # centre of the default 8 x 6 m room
    speed_mps: float = 0.5
    ref_accel_mps2: float = 0.5
    hold_s: float = 1.0  # hover before the first and after the last waypoint
    yaw_rad: float = math.pi / 2  # face east: the long wall 2-4 m away fills the view
    fps: float = 30.0
    imu_rate_hz: float = 200.0
    # PID with the triple pole at ω = 2 rad/s: kd = 3ω, kp = 3ω², ki = ω³ (the integral takes out the
    # slow gust; the 0.08 s attitude lag leaves ~40° of phase margin at the ~6 rad/s crossover).
    kp_per_s2: float = 12.0
    kd_per_s: float = 6.0
    ki_per_s3: float = 8.0
    max_integral_mps2: float = 0.5  # anti-windup: the integral alone never commands more than this
    max_accel_xy_mps2: float = 3.0  # ~17 deg tilt
    max_accel_z_mps2: float = 2.0
    actuator_tau_s: float = 0.08
    gust_sigma_mps2: float = 0.1
    gust_tau_s: float = 2.0
    gyro_bias_radps: tuple[float, float, float] = (0.002, -0.0015, 0.001)
    accel_bias_mps2: tuple[float, float, float] = (0.03, -0.02, 0.04)
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    vo: ClassicalConfig = field(default_factory=ClassicalConfig)
    intrinsics: Intrinsics = SEVEN_SCENES
    scene_seed: int = 7
    room_size_m: tuple[float, float, float] = (8.0, 6.0, 3.0)
    depth_sigma_mm_at_1m: float = 1.5  # Kinect-like depth noise, as in the evaluation sequences
    depth_invalid_fraction: float = 0.02
    seed: int = 0


@dataclass
class FlightResult:
    t_s: F64
    p_true_m: F64  # (N,3) at IMU rate
    p_est_m: F64
    waypoints_m: F64
    max_dev_m: float
    mean_dev_m: float
    max_est_err_m: float
    mean_est_err_m: float
    frames: int
    vo_failures: int
    ukf_rejected: int
    ukf_resets: int
    ms_per_frame_vo: float
    ms_per_frame_ukf: float


def fly_path(
    cfg: FlightConfig | None = None,
    *,
    scene: RoomScene | None = None,
    progress: Callable[[int], None] | None = None,
) -> FlightResult:
    """Fly ``square_path`` on the UKF estimate; deviation of the TRUE position from the path."""
    cfg = cfg or FlightConfig()
    rng = np.random.default_rng(cfg.seed)
    scene = scene or RoomScene(cfg.scene_seed, size_m=cfg.room_size_m, n_pillars=0)
    wps = square_path(cfg.center_ne_m, cfg.side_m, cfg.altitude_m)
    along = [a + (b - a) * u for a, b in itertools.pairwise(wps) for u in np.linspace(0.0, 1.0, 21)]
    clearance_m = min(scene.clearance_m(q) for q in along)
    if clearance_m < 0.3:
        raise ValueError(
            f"fly_path: the path passes {clearance_m:.2f} m from a wall or obstacle (need 0.3 m)"
        )
    ref = PathReference(wps, cfg.speed_mps, cfg.ref_accel_mps2, cfg.hold_s)
    T_bc = T_body_cam_forward()
    depth_noise = DepthNoise(cfg.seed, cfg.depth_sigma_mm_at_1m, cfg.depth_invalid_fraction)
    dt = 1.0 / cfg.imu_rate_hz
    n_steps = math.ceil(ref.duration_s / dt)
    sg = cfg.imu_noise.gyro_radps_sqrthz * math.sqrt(cfg.imu_rate_hz)
    sa = cfg.imu_noise.accel_mps2_sqrthz * math.sqrt(cfg.imu_rate_hz)
    bg = np.array(cfg.gyro_bias_radps)
    ba = np.array(cfg.accel_bias_mps2)
    gust_k = math.exp(-dt / cfg.gust_tau_s)
    gust_drive = cfg.gust_sigma_mps2 * math.sqrt(1.0 - gust_k * gust_k)

    p = wps[0].copy()
    v = np.zeros(3)
    a_act = np.zeros(3)
    gust = np.zeros(3)
    integ = np.zeros(3)  # k_i ∫ e_p dt, m/s²
    a = a_act + gust
    R = _attitude(a, cfg.yaw_rad)

    ukf = VisualInertialUkf(T_bc, cfg.imu_noise)
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = R, p
    ukf.initialize(T0, v)  # the take-off point is known; from here on no absolute fix
    vo = ClassicalOdometry(cfg.vo)

    def render(k: int) -> RgbdFrame:
        T_wb = np.eye(4)
        T_wb[:3, :3], T_wb[:3, 3] = R, p
        T_wc = T_wb @ T_bc
        color, depth = scene.render(T_wc, cfg.intrinsics, depth_noise=depth_noise, noise_key=k)
        return RgbdFrame(k, color, depth, T_wc)

    frame_step = cfg.imu_rate_hz / cfg.fps
    next_frame = 1
    prev = render(0)
    ts, pt, pe = [], [], []
    vo_fail = 0
    vo_ms = 0.0
    ukf_s = 0.0
    for i in range(n_steps):
        t = i * dt
        s = ukf.state()
        p_ref, v_ref, a_ref = ref(t)
        ts.append(t)
        pt.append(p.copy())
        pe.append(s.p_world_m.copy())
        e_p = p_ref - s.p_world_m
        integ = np.clip(integ + cfg.ki_per_s3 * dt * e_p, -cfg.max_integral_mps2, cfg.max_integral_mps2)
        a_cmd = a_ref + cfg.kp_per_s2 * e_p + cfg.kd_per_s * (v_ref - s.v_world_mps) + integ
        n_xy = math.hypot(a_cmd[0], a_cmd[1])
        if n_xy > cfg.max_accel_xy_mps2:
            a_cmd[:2] *= cfg.max_accel_xy_mps2 / n_xy
        a_cmd[2] = float(np.clip(a_cmd[2], -cfg.max_accel_z_mps2, cfg.max_accel_z_mps2))
        # Next step's acceleration (attitude lag and gust), so the gyro sees the true rate.
        a_act_next = a_act + (a_cmd - a_act) * (dt / cfg.actuator_tau_s)
        gust_next = gust_k * gust + gust_drive * rng.normal(size=3)
        a_next = a_act_next + gust_next
        R_next = _attitude(a_next, cfg.yaw_rad)
        gyro = log_so3(R.T @ R_next) / dt + bg + rng.normal(0.0, sg, 3)
        accel = R.T @ (a - GRAVITY_NED_MPS2) + ba + rng.normal(0.0, sa, 3)
        # Truth: the same zero-order-hold integration the filter uses.
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        a_act, gust, a, R = a_act_next, gust_next, a_next, R_next
        t0 = time.perf_counter()
        ukf.predict_imu(gyro, accel, dt)
        ukf_s += time.perf_counter() - t0
        if i + 1 >= round(next_frame * frame_step):
            curr = render(next_frame)
            r = vo.estimate(prev, curr, cfg.intrinsics)
            vo_ms += r.debug.get("ms", 0.0)
            t0 = time.perf_counter()
            if r.ok and r.covariance_6x6 is not None:
                ukf.update_relative(r.T_prev_curr, r.covariance_6x6)
            else:
                vo_fail += 1
                ukf.skip_relative()  # no motion measurement: the next one is relative to this frame
            ukf_s += time.perf_counter() - t0
            prev = curr
            next_frame += 1
            if progress is not None:
                progress(1)
    p_true = np.array(pt)
    p_est = np.array(pe)
    dev = path_deviation_m(p_true, wps)
    est_err = np.linalg.norm(p_est - p_true, axis=1)
    n_frames = next_frame - 1
    s = ukf.state()
    return FlightResult(
        t_s=np.array(ts),
        p_true_m=p_true,
        p_est_m=p_est,
        waypoints_m=wps,
        max_dev_m=float(dev.max()),
        mean_dev_m=float(dev.mean()),
        max_est_err_m=float(est_err.max()),
        mean_est_err_m=float(est_err.mean()),
        frames=n_frames,
        vo_failures=vo_fail,
        ukf_rejected=s.rejected,
        ukf_resets=s.resets,
        ms_per_frame_vo=vo_ms / max(n_frames, 1),
        ms_per_frame_ukf=1e3 * ukf_s / max(n_frames, 1),
    )
