"""Rigid-body dynamics of a fully actuated (omnidirectional) hexacopter, plus its sensor models.

Pure and deterministic: no clock, no I/O; time advances only in `Vehicle.step()`, by the fixed
step of `VehicleConfig.physics_rate_hz`. Randomness (gusts, odometry and IMU noise) comes from
numpy Generators seeded from the scenario seed, one stream for the process and one for the
measurements, so changing what is measured never changes the true trajectory.

Frames: world is local NED (x north, y east, z down, origin on the ground, ground = plane z_ned = 0,
"above ground" is z_ned < 0); body is FRD; quaternions are (w, x, y, z), Hamilton, rotating body
vectors into NED. Body rates `w_frd_radps` are in FRD.

Model
- Translation: the rotors make a specific force `f_ned` that follows its target with a first-order
  lag `accel_tau_s`: target = a_cmd - g when armed (gravity compensated, so a zero command hovers),
  0 when disarmed (the vehicle falls). The command is clamped to the acceleration limits and cut by a
  speed governor at the airframe speed limits. Net acceleration
      a = f + g + drag_per_s * (v_wind - v) + F_ext / m
  with v_wind = mean + Ornstein-Uhlenbeck gust, and F_ext from the optional `contact_force` hook.
- Ground: z_ned <= 0. Pressing down on it gives a normal force and Coulomb friction.
- Attitude (independent of translation on this airframe): the target is tilt-limited, its error
  gives a body-rate demand (P, rate-limited) that the rates follow with a first-order lag
  `rate_tau_s` and an angular-acceleration limit: a second-order, rate-limited response.
- Odometry estimate = truth + white noise, plus a random-walk drift on position (optionally reset
  every `reset_interval_s`, counted by `reset_counter`). IMU = specific force R^T (a - g) in FRD
  (reads -9.8 m/s^2 on z at rest) and body rates, each with white noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flightd.geometry import (  # noqa: F401  (re-exported: the sim's modules and tests use them from here)
    IDENTITY_Q,
    ZERO3,
    Quat,
    Vec3,
    limit_tilt,
    q_conj,
    q_from_euler,
    q_from_rotvec,
    q_mul,
    q_normalized,
    q_rotate,
    q_rotate_inv,
    q_tilt_rad,
    q_to_euler,
    q_to_rotvec,
    q_yaw,
)
from flightd.sim.scenario import OdometryConfig, ServoConfig, VehicleConfig, WindConfig

G_MPS2 = 9.80665  # standard gravity, +z in NED

GROUND_CONTACT_M = 1e-3  # closer to the ground than this counts as touching it (float slack)
ON_GROUND_HEIGHT_M = 0.03  # `on_ground` for the land detector: this low ...
ON_GROUND_MAX_VZ_MPS = 0.2  # ... and not moving vertically faster than this
SPEED_GOVERNOR_GAIN_PER_S = 2.0  # pull-back acceleration per m/s of speed over the airframe limit
MAG_FIELD_NED_GAUSS: Vec3 = (0.21, 0.015, 0.43)  # roughly central Europe; only for HIGHRES_IMU


def _finite3(v: Vec3) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


class GaussPool:
    """Standard normal draws from one numpy Generator, fetched in blocks (one numpy call per block)."""

    BLOCK = 4096

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def draw(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._rng.standard_normal(self.BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


class ContactForce(Protocol):
    """Hook for external forces, e.g. the end effector touching the wall (spring contact).

    Called once per physics step with the true state; returns the force on the vehicle in NED,
    newtons. Torques are not modelled yet (attitude stays under full authority).
    """

    def __call__(self, p_ned_m: Vec3, v_ned_mps: Vec3, q_wxyz: Quat) -> Vec3: ...


@dataclass(frozen=True, slots=True)
class Estimate:
    """What the simulated estimator reports and the autopilot controls on: world NED, body FRD."""

    p_ned_m: Vec3
    v_ned_mps: Vec3
    q_wxyz: Quat
    w_frd_radps: Vec3
    reset_counter: int


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Accelerometer (specific force, gravity included) and gyro, body FRD."""

    accel_frd_mps2: Vec3
    gyro_frd_radps: Vec3


@dataclass(frozen=True, slots=True)
class TrueState:
    t_s: float
    p_ned_m: Vec3
    v_ned_mps: Vec3
    a_ned_mps2: Vec3
    q_wxyz: Quat
    w_frd_radps: Vec3
    wind_ned_mps: Vec3
    on_ground: bool


class EstimatorHook(Protocol):
    """Replaces the estimate after each step (e.g. vision fusion when GPS-denied): gets the step's
    sim time, the default estimate (AHRS attitude and rates), the IMU sample and the step length."""

    def step(self, t_s: float, ahrs: Estimate, imu: ImuSample, dt_s: float) -> Estimate: ...


class Vehicle:
    """The simulated airframe. `step()` advances one physics step of `dt_s`."""

    def __init__(
        self,
        cfg: VehicleConfig,
        wind: WindConfig,
        odometry: OdometryConfig,
        seed: int,
        contact_force: ContactForce | None = None,
    ) -> None:
        self.cfg = cfg
        self.wind_cfg = wind
        self.odo_cfg = odometry
        self.contact_force = contact_force
        self.step_us = 1_000_000 // cfg.physics_rate_hz
        self.dt_s = self.step_us * 1e-6
        self.steps = 0

        process_ss, measure_ss = np.random.SeedSequence(seed).spawn(2)
        self._process = GaussPool(np.random.default_rng(process_ss))
        self._measure = GaussPool(np.random.default_rng(measure_ss))

        dt = self.dt_s
        self._lag_alpha = 1.0 - math.exp(-dt / cfg.accel_tau_s)  # exact first-order lag over one step
        self._gust_phi = math.exp(-dt / wind.gust_tau_s)  # exact OU discretisation
        self._gust_kick = math.sqrt(1.0 - self._gust_phi * self._gust_phi)
        self._max_tilt_rad = math.radians(cfg.max_tilt_deg)
        self._max_rate_radps = math.radians(cfg.max_rate_dps)
        self._max_ang_accel = math.radians(cfg.max_ang_accel_dps2)

        px, py, pz = cfg.initial_p_ned_m
        self.px, self.py, self.pz = float(px), float(py), min(0.0, float(pz))
        self.vx = self.vy = self.vz = 0.0
        self.q: Quat = q_from_euler(0.0, 0.0, math.radians(cfg.initial_yaw_deg))
        self.wx = self.wy = self.wz = 0.0
        # Rotor specific force, NED. Starts at rest on the ground (motors off) or hovering in the air.
        self.fx = self.fy = 0.0
        self.fz = 0.0 if self.pz >= -GROUND_CONTACT_M else -G_MPS2
        self.ax = self.ay = self.az = 0.0
        self.gx = self.gy = self.gz = 0.0  # gust velocity, NED

        self._drift: list[float] = [0.0, 0.0, 0.0]
        self.reset_counter = 0
        self._next_reset_s = odometry.reset_interval_s if odometry.reset_interval_s > 0.0 else math.inf
        self._estimate = self._make_estimate()
        self._imu = self._make_imu()
        self.estimator: EstimatorHook | None = None  # set by the autopilot for a GPS-denied scenario

    # --- state access ----------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def p_ned_m(self) -> Vec3:
        return (self.px, self.py, self.pz)

    @property
    def v_ned_mps(self) -> Vec3:
        return (self.vx, self.vy, self.vz)

    @property
    def a_ned_mps2(self) -> Vec3:
        return (self.ax, self.ay, self.az)

    @property
    def w_frd_radps(self) -> Vec3:
        return (self.wx, self.wy, self.wz)

    @property
    def wind_ned_mps(self) -> Vec3:
        m = self.wind_cfg.mean_ned_mps
        return (m[0] + self.gx, m[1] + self.gy, m[2] + self.gz)

    @property
    def on_ground(self) -> bool:
        """Low and slow enough for the land detector to call it touching the ground."""
        return self.pz >= -ON_GROUND_HEIGHT_M and abs(self.vz) <= ON_GROUND_MAX_VZ_MPS

    def truth(self) -> TrueState:
        return TrueState(
            self.t_s,
            self.p_ned_m,
            self.v_ned_mps,
            self.a_ned_mps2,
            self.q,
            self.w_frd_radps,
            self.wind_ned_mps,
            self.on_ground,
        )

    def estimate(self) -> Estimate:
        """The estimator output of the current step (the same object until the next step)."""
        return self._estimate

    def imu(self) -> ImuSample:
        return self._imu

    # --- dynamics ---------------------------------------------------------------------------------

    def step(
        self,
        a_cmd_ned_mps2: Vec3,
        q_sp_wxyz: Quat,
        w_ff_frd_radps: Vec3 = ZERO3,
        *,
        armed: bool = True,
    ) -> None:
        """Advance one step. a_cmd is the gravity-compensated acceleration demand (0 = hover).

        Non-finite inputs are treated as "no demand": zero acceleration, keep the current attitude.
        """
        cfg = self.cfg
        dt = self.dt_s
        ax, ay, az = a_cmd_ned_mps2 if _finite3(a_cmd_ned_mps2) else ZERO3

        # Acceleration limits: horizontal norm, and separate up / down limits.
        h = math.hypot(ax, ay)
        if h > cfg.max_accel_xy_mps2:
            k = cfg.max_accel_xy_mps2 / h
            ax *= k
            ay *= k
        az = min(cfg.max_accel_down_mps2, max(-cfg.max_accel_up_mps2, az))

        # Speed governor: no push beyond the airframe speed limit, a pull back when over it.
        vx, vy, vz = self.vx, self.vy, self.vz
        vh = math.hypot(vx, vy)
        if vh > cfg.max_speed_xy_mps:
            ux, uy = vx / vh, vy / vh
            want = -(vh - cfg.max_speed_xy_mps) * SPEED_GOVERNOR_GAIN_PER_S
            along = ax * ux + ay * uy
            if along > want:
                ax -= (along - want) * ux
                ay -= (along - want) * uy
        if abs(vz) > cfg.max_speed_z_mps:
            want_z = -math.copysign((abs(vz) - cfg.max_speed_z_mps) * SPEED_GOVERNOR_GAIN_PER_S, vz)
            if (vz > 0.0 and az > want_z) or (vz < 0.0 and az < want_z):
                az = want_z

        # Rotor force lag towards a - g (gravity compensation) or towards zero when disarmed.
        alpha = self._lag_alpha
        if armed:
            tfx, tfy, tfz = ax, ay, az - G_MPS2
        else:
            tfx = tfy = tfz = 0.0
        self.fx += alpha * (tfx - self.fx)
        self.fy += alpha * (tfy - self.fy)
        self.fz += alpha * (tfz - self.fz)

        # Wind gusts (OU) and drag.
        wcfg = self.wind_cfg
        if wcfg.gust_std_mps > 0.0:
            kick = self._gust_kick * wcfg.gust_std_mps
            self.gx = self._gust_phi * self.gx + kick * self._process.draw()
            self.gy = self._gust_phi * self.gy + kick * self._process.draw()
        if wcfg.gust_std_z_mps > 0.0:
            self.gz = self._gust_phi * self.gz + self._gust_kick * wcfg.gust_std_z_mps * self._process.draw()
        mean = wcfg.mean_ned_mps
        kd = cfg.drag_per_s
        anx = self.fx + kd * (mean[0] + self.gx - vx)
        any_ = self.fy + kd * (mean[1] + self.gy - vy)
        anz = self.fz + G_MPS2 + kd * (mean[2] + self.gz - vz)

        if self.contact_force is not None:
            fe = self.contact_force(self.p_ned_m, self.v_ned_mps, self.q)
            if _finite3(fe):
                inv_m = 1.0 / cfg.mass_kg
                anx += fe[0] * inv_m
                any_ += fe[1] * inv_m
                anz += fe[2] * inv_m

        # Ground: pressing down on it gives a normal force and Coulomb friction.
        if self.pz >= -GROUND_CONTACT_M and anz >= 0.0 and vz >= 0.0:
            normal = anz
            anz = 0.0
            vz = 0.0
            cap = cfg.ground_friction * normal
            if math.hypot(vx, vy) <= cap * dt:
                ah = math.hypot(anx, any_)
                if ah <= cap:  # static friction holds
                    vx = vy = anx = any_ = 0.0
                else:
                    anx -= cap * anx / ah
                    any_ -= cap * any_ / ah
            else:
                vh = math.hypot(vx, vy)
                anx -= cap * vx / vh
                any_ -= cap * vy / vh

        # Semi-implicit Euler.
        vx += anx * dt
        vy += any_ * dt
        vz += anz * dt
        self.px += vx * dt
        self.py += vy * dt
        self.pz += vz * dt
        if self.pz > 0.0:
            self.pz = 0.0
            vz = min(vz, 0.0)
        self.vx, self.vy, self.vz = vx, vy, vz
        self.ax, self.ay, self.az = anx, any_, anz

        self._step_attitude(q_sp_wxyz, w_ff_frd_radps, dt, armed)

        self.steps += 1
        self._step_drift()
        self._estimate = self._make_estimate()
        self._imu = self._make_imu()
        if self.estimator is not None:
            self._estimate = self.estimator.step(self.t_s, self._estimate, self._imu, dt)

    def _step_attitude(self, q_sp: Quat, w_ff: Vec3, dt: float, armed: bool) -> None:
        cfg = self.cfg
        q = self.q
        if not armed:
            # No control torque: the rates die out (rotor and ground damping), the attitude stays.
            dx = dy = dz = 0.0
        else:
            dx, dy, dz = self._rate_demand(q, q_sp, w_ff)
        inv_tau = 1.0 / cfg.rate_tau_s
        ex, ey, ez = (dx - self.wx) * inv_tau, (dy - self.wy) * inv_tau, (dz - self.wz) * inv_tau
        n = math.sqrt(ex * ex + ey * ey + ez * ez)
        if n > self._max_ang_accel:
            k = self._max_ang_accel / n
            ex, ey, ez = ex * k, ey * k, ez * k
        self.wx += ex * dt
        self.wy += ey * dt
        self.wz += ez * dt
        # q <- q * exp(w dt): body rates rotate the body frame.
        self.q = q_normalized(q_mul(q, q_from_rotvec(self.wx * dt, self.wy * dt, self.wz * dt)))

    def _rate_demand(self, q: Quat, q_sp: Quat, w_ff: Vec3) -> Vec3:
        """Body-rate demand: P on the tilt-limited attitude error plus feedforward, norm-limited."""
        cfg = self.cfg
        if not (
            math.isfinite(q_sp[0])
            and math.isfinite(q_sp[1])
            and math.isfinite(q_sp[2])
            and math.isfinite(q_sp[3])
        ):
            q_sp = q
        q_sp = limit_tilt(q_normalized(q_sp), self._max_tilt_rad)
        if not _finite3(w_ff):
            w_ff = ZERO3
        # Error rotation in the body frame: q_err = q^-1 * q_sp.
        rx, ry, rz = q_to_rotvec(q_mul(q_conj(q), q_sp))
        kp = cfg.att_gain_per_s
        dx, dy, dz = kp * rx + w_ff[0], kp * ry + w_ff[1], kp * rz + w_ff[2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n > self._max_rate_radps:
            k = self._max_rate_radps / n
            dx, dy, dz = dx * k, dy * k, dz * k
        return (dx, dy, dz)

    # --- measurement models -----------------------------------------------------------------------

    def _step_drift(self) -> None:
        sigma = self.odo_cfg.pos_drift_m_per_sqrt_s * math.sqrt(self.dt_s)
        d = self._drift
        m = self._measure
        d[0] += sigma * m.draw()
        d[1] += sigma * m.draw()
        d[2] += sigma * m.draw()
        if self.t_s >= self._next_reset_s:
            d[0] = d[1] = d[2] = 0.0
            self.reset_counter += 1
            self._next_reset_s += self.odo_cfg.reset_interval_s

    def _make_estimate(self) -> Estimate:
        o = self.odo_cfg
        m = self._measure.draw
        sp, sv = o.pos_std_m, o.vel_std_mps
        sa, sw = math.radians(o.att_std_deg), math.radians(o.rate_std_dps)
        d = self._drift
        p = (self.px + d[0] + sp * m(), self.py + d[1] + sp * m(), self.pz + d[2] + sp * m())
        v = (self.vx + sv * m(), self.vy + sv * m(), self.vz + sv * m())
        q = q_normalized(q_mul(self.q, q_from_rotvec(sa * m(), sa * m(), sa * m())))
        w = (self.wx + sw * m(), self.wy + sw * m(), self.wz + sw * m())
        return Estimate(p, v, q, w, self.reset_counter)

    def _make_imu(self) -> ImuSample:
        o = self.odo_cfg
        m = self._measure.draw
        sa, sg = o.accel_std_mps2, math.radians(o.gyro_std_dps)
        fx, fy, fz = q_rotate_inv(self.q, (self.ax, self.ay, self.az - G_MPS2))
        acc = (fx + sa * m(), fy + sa * m(), fz + sa * m())
        gyro = (self.wx + sg * m(), self.wy + sg * m(), self.wz + sg * m())
        return ImuSample(acc, gyro)

    def mag_frd_gauss(self) -> Vec3:
        return q_rotate_inv(self.q, MAG_FIELD_NED_GAUSS)


class ServoActuator:
    """Arm tilt servo: moves towards its target at most `rate_limit_dps`, within the PWM's angle range."""

    def __init__(self, cfg: ServoConfig) -> None:
        self.cfg = cfg
        self.min_rad = math.radians(min(cfg.angle_at_pwm_min_deg, cfg.angle_at_pwm_max_deg))
        self.max_rad = math.radians(max(cfg.angle_at_pwm_min_deg, cfg.angle_at_pwm_max_deg))
        self.rate_radps = math.radians(cfg.rate_limit_dps)
        self.angle_rad = math.radians(cfg.initial_angle_deg)
        self.target_rad = self.angle_rad

    def command(self, angle_rad: float) -> None:
        if math.isfinite(angle_rad):
            self.target_rad = min(self.max_rad, max(self.min_rad, angle_rad))

    def step(self, dt_s: float) -> None:
        err = self.target_rad - self.angle_rad
        lim = self.rate_radps * dt_s
        self.angle_rad += max(-lim, min(lim, err))
