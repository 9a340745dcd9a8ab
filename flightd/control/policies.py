"""Motion policies for the wall task (thesis 3.2, A.5, and its outlook), each a small named function (pure).

Every policy maps `PolicyInputs` (plain values, no bus) to `PolicyOutput(name, a, M)` with
a = (linear m/s^2, angular rad/s^2) and M (6, 6) PSD, both in body FRD about the body origin
(flightd.control.resolve mixes them). The policies are chosen by name from `REGISTRY` through the
profile's `PoliciesConfig`; a policy whose inputs are missing or non-finite returns a zero metric
(no influence) and says why in `note`.

Frames: body FRD (x forward, y right, z down); camera OpenCV optical (x right, y down, z forward);
`T_body_cam` maps camera points into body, p_body = R_bc p_cam + t_bc. The wall normal `n` (unit,
body) points from the wall towards the vehicle; the end-effector axis `u` (unit, body, default +x)
should point into the wall, u = -n. Rotation-induced terms (ω × (ω × r), α × r between the body
origin, the camera and the tip) are neglected, as the thesis neglects J̇ ν̇ (slow rotations).

visual_servo (thesis 3.2.1, A.5): normalised image coordinates s = (X/Z, Y/Z) of the target
p_cam = (X, Y, Z), and s* of the end-effector tip (fixed in the image, it rides the camera arm).
The image moves with the camera twist ν = (v, ω) (camera frame) as ṡ = L(s, Z) ν,

    L = [ -1/Z   0    x/Z   x y      -(1 + x²)   y ]
        [  0    -1/Z  y/Z   1 + y²   -x y       -x ]

(the thesis writes the same matrix with columns ordered (ω, v)). PD in image coordinates,
s̈_des = -kp (s - s*) - kd ṡ, with ṡ = L ν from the measured twist (no differencing of pixels),
and with s̈ ≈ L ν̇ (J̇ ν neglected) the camera acceleration is ν̇ = L⁺ s̈_des, L⁺ = Lᵀ (L Lᵀ)⁻¹,
with one of three Jacobians (`jacobian`):
- "wall_plane" (default): a_cam = (L_v P_c)⁺ s̈_des, L_v the translational 2x3 block and
  P_c = R_bcᵀ P R_bc the wall projector in camera axes: the wall-parallel acceleration that
  realises s̈_des exactly (L_v a_cam = s̈_des while L_v P_c has rank 2, i.e. the wall is not seen
  edge-on), so the metric below removes nothing from it;
- "translational" (thesis A.5 with the 2x3 block): a_cam = L_v⁺ s̈_des, whose normal component the
  metric then discards; off the image centre (x/Z, y/Z terms) this couples the two image axes;
- "full" (thesis A.5): ν̇ = L⁺ s̈_des with the 2x6 L; its angular part is reported but carries
  zero metric (attitude belongs to normal keeping and stabilisation).
It is rotated into body, a_lin = R_bc a_cam (α = R_bc α_cam), with metric
M = m · blockdiag(P, 0), P = I - n nᵀ (thesis eq. 3.2): it acts only parallel to the wall.

normal_keeping (3.2.2): rotate u onto t = -n. Rotation vector r = θ k, k = (u × t)/|u × t|,
θ = atan2(|u × t|, u · t); α = kp r - kd ω; M = m · blockdiag(0, I - t tᵀ) (the two rotational
DoF orthogonal to the axis).

distance_keeping (3.2.3, automatic from ToF as the outlook asks): d = distance of the tip to the
wall along n, d* = standoff. Slow approach profile: ḋ_ref = -sat(e / τ) with e = d - d*,
sat limited to approach_speed (towards the wall) and retreat_speed (away); ḋ = n · v;
a_lin = kv (ḋ_ref - ḋ) n; M = m · blockdiag(n nᵀ, 0).

stabilisation (3.2.2 "stay horizontal"): the rotation about t that normal keeping leaves free.
r_level = rotation vector taking body z onto world down g_b (both body); α = (t tᵀ)(kp r_level - kd ω);
M = m · blockdiag(0, t tᵀ).

damping: a = -kd (v, ω), M = m I₆ with a small m, so it only fills directions nobody else owns.

integral (outlook: static offsets): lateral error of the target from the tip ray at the target
depth, e_cam = Z (s - s*, 0) (metres, camera), e = P R_bc e_cam (body, parallel to the wall);
I ← clamp(I + e dt, |I| ≤ max_accel / ki) only while |e| < engage_radius (anti-windup by
clamping and conditional integration); a_lin = ki I, M = m · blockdiag(P, 0). State lives in
`IntegralAction`, which `reset()` clears (target lost, mode change).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.control.resolve import DIM, FRAME_BODY, PolicyOutput
from flightd.schema import ConfigError, param, section

FloatArray = NDArray[np.float64]

MIN_DEPTH_M = 0.05  # the interaction matrix has 1/Z: a target closer than this is treated as invalid
EPS_AXIS = 1e-9  # |u × t| below this: axes parallel (θ = 0) or antiparallel (any perpendicular axis)


# --- inputs ------------------------------------------------------------------------------------------


def _vec(v: ArrayLike) -> FloatArray:
    return np.asarray(v, dtype=np.float64).reshape(3)


@dataclass(frozen=True, slots=True, eq=False)
class PolicyInputs:
    """What the policies read, all plain values; NaN or None means "not available"."""

    dt_s: float  # time since the previous policy step (from the data's timestamps), for integrators
    v_body_mps: FloatArray  # (3,) body-origin velocity, expressed in body FRD
    w_body_radps: FloatArray  # (3,) body rates, FRD
    T_body_cam: FloatArray  # (4, 4) RGB camera optical frame -> body (RigExtrinsics.T_body_cam(angle))
    p_tip_cam_m: FloatArray  # (3,) end-effector tip in the camera frame (RigExtrinsics.p_tip_cam())
    p_target_cam_m: FloatArray | None = None  # (3,) target estimate in the camera frame
    n_wall_body: FloatArray | None = None  # (3,) unit wall normal in body, wall -> vehicle
    wall_distance_m: float = math.nan  # tip-to-wall distance along n (ToF plane fit)
    down_body: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # world down in body
    ee_axis_body: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # tip axis in body
    standoff_override_m: float | None = None  # the mission's current standoff, else the profile's
    approach_speed_limit_mps: float = math.nan  # the mission's current approach speed, if lower
    push_mps2: float = math.nan  # contact hold: press the tip onto the wall with this acceleration
    p_ned_m: FloatArray | None = None  # (3,) vehicle position, world NED (hover's anchor)
    R_ned_body: FloatArray | None = None  # (3, 3) attitude, body -> NED
    owned_linear_body: FloatArray | None = None  # (3, 3) projector on the linear directions others own


def down_in_body(q_wxyz: tuple[float, float, float, float]) -> FloatArray:
    """World down (NED +z) expressed in body FRD for attitude q (body -> world): R(q)ᵀ e_z."""
    w, x, y, z = q_wxyz
    # third row of R(q), i.e. R^T e_z
    return np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


# --- helpers -----------------------------------------------------------------------------------------


def _finite(*xs: Any) -> bool:
    return all(x is not None and bool(np.all(np.isfinite(np.asarray(x, dtype=np.float64)))) for x in xs)


def _unit(v: FloatArray) -> FloatArray | None:
    n = float(np.linalg.norm(v))
    if not (math.isfinite(n) and n > 1e-9):
        return None
    return v / n


def _opt_unit(v: ArrayLike | None) -> FloatArray | None:
    """The unit vector along v (3,), or None when v is missing, non-finite or ~zero."""
    if v is None or not _finite(v):
        return None
    return _unit(_vec(v))


def _idle(name: str, note: str) -> PolicyOutput:
    return PolicyOutput(name, np.zeros(DIM), np.zeros((DIM, DIM)), FRAME_BODY, note)


def _out(name: str, a: FloatArray, M: FloatArray) -> PolicyOutput:
    """The output, or an idle one if anything went non-finite on the way."""
    if not _finite(a, M):
        return _idle(name, "non-finite result")
    return PolicyOutput(name, a, M, FRAME_BODY)


def _guarded(fn: Callable[..., PolicyOutput]) -> Callable[..., PolicyOutput]:
    """Numerical failures on absurd (finite but huge) inputs make the policy idle, never raise or warn."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> PolicyOutput:
        with np.errstate(all="ignore"):
            try:
                return fn(*args, **kwargs)
            except np.linalg.LinAlgError:
                name = kwargs.get("name", fn.__defaults__[-1] if fn.__defaults__ else fn.__name__)
                return _idle(str(name), "numerical failure")

    return run


def _linear_metric(P3: FloatArray, gain: float) -> FloatArray:
    M = np.zeros((DIM, DIM))
    M[:3, :3] = gain * P3
    return M


def _angular_metric(P3: FloatArray, gain: float) -> FloatArray:
    M = np.zeros((DIM, DIM))
    M[3:, 3:] = gain * P3
    return M


def interaction_matrix(x: float, y: float, Z_m: float) -> FloatArray:
    """Image Jacobian (2, 6) of a normalised point (x, y) at depth Z: ṡ = L (v_cam, ω_cam)."""
    iz = 1.0 / Z_m
    return np.array(
        [
            [-iz, 0.0, x * iz, x * y, -(1.0 + x * x), y],
            [0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x],
        ]
    )


def rotation_vector_between(u: FloatArray, t: FloatArray) -> FloatArray:
    """Rotation vector r (|r| = angle, rad) of the shortest rotation taking unit u onto unit t."""
    c = u @ t
    cr = np.cross(u, t)
    s = float(np.linalg.norm(cr))
    if s < EPS_AXIS:
        if c > 0:
            return np.zeros(3)
        # antiparallel: half a turn about any axis perpendicular to u
        k = np.cross(u, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(k) < 1e-6:
            k = np.cross(u, np.array([0.0, 1.0, 0.0]))
        return math.pi * k / np.linalg.norm(k)
    return math.atan2(s, c) * cr / s


def wall_projector(inp: PolicyInputs) -> FloatArray | None:
    """P = I - n nᵀ in body; with no wall normal, I - u uᵀ about the end-effector axis (thesis 3.2.1)."""
    n = _opt_unit(inp.n_wall_body)
    if n is None:
        n = _opt_unit(inp.ee_axis_body)
    if n is None:
        return None
    return np.eye(3) - np.outer(n, n)


def _image_error(inp: PolicyInputs, min_depth_m: float) -> tuple[FloatArray, FloatArray, float] | None:
    """(s, s*, Z): normalised target and tip coordinates and the target depth, or None if unusable."""
    if inp.p_target_cam_m is None or not _finite(inp.p_target_cam_m, inp.p_tip_cam_m):
        return None
    p = _vec(inp.p_target_cam_m)
    tip = _vec(inp.p_tip_cam_m)
    if p[2] < min_depth_m or tip[2] < min_depth_m:
        return None
    return p[:2] / p[2], tip[:2] / tip[2], float(p[2])


# --- configs -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VisualServoConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    kp_1ps2: float = param(
        2.0, "1/s^2", 0.0, 100.0, "PD stiffness on the normalised image error", tunable=True
    )
    kd_1ps: float = param(2.5, "1/s", 0.0, 100.0, "PD damping on the image velocity L ν", tunable=True)
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m P (parallel to the wall)")
    jacobian: str = param(
        "wall_plane",
        "",
        doc="pinv of L_v P (wall_plane), of the 2x3 L_v (translational, thesis) or of the full 2x6 L",
        choices=("wall_plane", "translational", "full"),
    )
    min_depth_m: float = param(MIN_DEPTH_M, "m", 0.01, 5.0, "targets nearer than this are not servoed (1/Z)")
    max_speed_mps: float = param(
        0.3, "m/s", 0.01, 5.0, "the PD's image-velocity reference is capped at this metric speed (Z |s_dot|)"
    )


@dataclass(frozen=True)
class NormalKeepingConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    kp_1ps2: float = param(6.0, "1/s^2", 0.0, 200.0, "stiffness on the axis misalignment angle", tunable=True)
    kd_1ps: float = param(4.0, "1/s", 0.0, 200.0, "damping on the body rates", tunable=True)
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m (I - t tᵀ) on the angular block")


@dataclass(frozen=True)
class DistanceKeepingConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    standoff_m: float = param(0.5, "m", 0.0, 5.0, "tip-to-wall distance to hold (0 = contact)", tunable=True)
    approach_speed_mps: float = param(
        0.15, "m/s", 0.0, 2.0, "fastest motion towards the wall (slow, predictable)"
    )
    retreat_speed_mps: float = param(0.5, "m/s", 0.0, 3.0, "fastest motion away from the wall")
    time_constant_s: float = param(
        2.0, "s", 0.05, 60.0, "distance error / this = reference speed before the limit"
    )
    kv_1ps: float = param(
        2.0, "1/s", 0.0, 100.0, "gain from speed error to acceleration along n", tunable=True
    )
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m n nᵀ on the linear block")


@dataclass(frozen=True)
class StabilisationConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    kp_1ps2: float = param(
        4.0, "1/s^2", 0.0, 200.0, "stiffness on the roll about the wall normal", tunable=True
    )
    kd_1ps: float = param(3.0, "1/s", 0.0, 200.0, "damping on the rate about the wall normal", tunable=True)
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m t tᵀ on the angular block")


@dataclass(frozen=True)
class DampingConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    kd_1ps: float = param(1.0, "1/s", 0.0, 100.0, "a = -kd (v, ω) on all six axes", tunable=True)
    metric_gain: float = param(0.01, "", 0.0, 1e4, "small, so damping only fills directions no policy owns")


@dataclass(frozen=True)
class IntegralConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    ki_1ps3: float = param(
        0.5, "1/s^3", 0.0, 100.0, "a = ki ∫ e dt on the wall-parallel offset", tunable=True
    )
    max_accel_mps2: float = param(0.5, "m/s^2", 0.0, 10.0, "anti-windup: |ki I| is clamped to this")
    engage_radius_m: float = param(0.10, "m", 0.0, 5.0, "integrate only while the offset is below this")
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m P (parallel to the wall)")


# --- the policies ------------------------------------------------------------------------------------


@_guarded
def visual_servo(inp: PolicyInputs, cfg: VisualServoConfig, name: str = "visual_servo") -> PolicyOutput:
    """IBVS: PD in normalised image coordinates, ν̇ = L⁺ s̈_des, metric P = I - n nᵀ (see module docstring)."""
    err = _image_error(inp, cfg.min_depth_m)
    if err is None:
        return _idle(name, "no target")
    if not _finite(inp.T_body_cam, inp.v_body_mps, inp.w_body_radps):
        return _idle(name, "no state")
    P = wall_projector(inp)
    if P is None:
        return _idle(name, "no axis")
    s, s_star, Z = err
    T = np.asarray(inp.T_body_cam, dtype=np.float64)
    R_bc, t_bc = T[:3, :3], T[:3, 3]
    w_b = _vec(inp.w_body_radps)
    v_cam = R_bc.T @ (_vec(inp.v_body_mps) + np.cross(w_b, t_bc))
    w_cam = R_bc.T @ w_b
    L = interaction_matrix(float(s[0]), float(s[1]), Z)
    s_dot = L @ np.concatenate([v_cam, w_cam])
    # PD written as a velocity loop, s̈ = kd (ṡ_ref - ṡ) with ṡ_ref = -(kp / kd)(s - s*): the same law
    # while ṡ_ref is small, and a far target is approached at max_speed_mps instead of flat out.
    if cfg.kd_1ps > 0.0:
        s_dot_ref = -(cfg.kp_1ps2 / cfg.kd_1ps) * (s - s_star)
        cap = cfg.max_speed_mps / Z
        n_ref = float(np.linalg.norm(s_dot_ref))
        if n_ref > cap:
            s_dot_ref *= cap / n_ref
        s_ddot = cfg.kd_1ps * (s_dot_ref - s_dot)
    else:
        s_ddot = -cfg.kp_1ps2 * (s - s_star)
    a = np.zeros(DIM)
    if cfg.jacobian == "full":
        nu_dot = np.linalg.pinv(L) @ s_ddot
        a[:3], a[3:] = R_bc @ nu_dot[:3], R_bc @ nu_dot[3:]
    elif cfg.jacobian == "translational":
        a[:3] = R_bc @ (np.linalg.pinv(L[:, :3]) @ s_ddot)
    else:  # "wall_plane": the wall-parallel camera acceleration that realises s̈_des exactly
        P_cam = R_bc.T @ P @ R_bc
        a[:3] = R_bc @ (np.linalg.pinv(L[:, :3] @ P_cam) @ s_ddot)
    return _out(name, a, _linear_metric(P, cfg.metric_gain))


@_guarded
def normal_keeping(inp: PolicyInputs, cfg: NormalKeepingConfig, name: str = "normal_keeping") -> PolicyOutput:
    """Align the end-effector axis u with -n: α = kp r(u → -n) - kd ω, metric on I - t tᵀ (angular)."""
    if not _finite(inp.n_wall_body, inp.ee_axis_body, inp.w_body_radps):
        return _idle(name, "no wall normal")
    n = _opt_unit(inp.n_wall_body)
    u = _opt_unit(inp.ee_axis_body)
    if n is None or u is None:
        return _idle(name, "degenerate axis")
    t = -n
    r = rotation_vector_between(u, t)
    a = np.zeros(DIM)
    a[3:] = cfg.kp_1ps2 * r - cfg.kd_1ps * _vec(inp.w_body_radps)
    return _out(name, a, _angular_metric(np.eye(3) - np.outer(t, t), cfg.metric_gain))


@_guarded
def distance_keeping(
    inp: PolicyInputs, cfg: DistanceKeepingConfig, name: str = "distance_keeping"
) -> PolicyOutput:
    """Hold the tip at the standoff along n with a speed-limited approach; metric n nᵀ (linear)."""
    if not _finite(inp.n_wall_body, inp.wall_distance_m, inp.v_body_mps):
        return _idle(name, "no wall distance")
    n = _opt_unit(inp.n_wall_body)
    if n is None:
        return _idle(name, "degenerate normal")
    standoff = cfg.standoff_m
    if inp.standoff_override_m is not None and math.isfinite(inp.standoff_override_m):
        standoff = max(0.0, float(inp.standoff_override_m))
    d_dot = float(n @ _vec(inp.v_body_mps))
    a = np.zeros(DIM)
    if math.isfinite(inp.push_mps2):
        # Contact hold: no distance reference (the tip is on the surface); damp the normal speed
        # and press with a small constant preload so the seated peg stays seated.
        a[:3] = (-cfg.kv_1ps * d_dot - max(0.0, float(inp.push_mps2))) * n
        return _out(name, a, _linear_metric(np.outer(n, n), cfg.metric_gain))
    e_m = float(inp.wall_distance_m) - standoff
    approach = cfg.approach_speed_mps
    if math.isfinite(inp.approach_speed_limit_mps):
        approach = min(approach, max(0.0, float(inp.approach_speed_limit_mps)))
    d_dot_ref = min(cfg.retreat_speed_mps, max(-approach, -e_m / cfg.time_constant_s))
    a[:3] = cfg.kv_1ps * (d_dot_ref - d_dot) * n
    return _out(name, a, _linear_metric(np.outer(n, n), cfg.metric_gain))


@_guarded
def stabilisation(inp: PolicyInputs, cfg: StabilisationConfig, name: str = "stabilisation") -> PolicyOutput:
    """Level the rotation about t = -n (or about u without a wall): α = t tᵀ (kp r_level - kd ω)."""
    if not _finite(inp.down_body, inp.w_body_radps):
        return _idle(name, "no attitude")
    n = _opt_unit(inp.n_wall_body)
    t = -n if n is not None else _opt_unit(inp.ee_axis_body)
    g = _unit(_vec(inp.down_body))
    if t is None or g is None:
        return _idle(name, "degenerate axis")
    r_level = rotation_vector_between(np.array([0.0, 0.0, 1.0]), g)
    Ptt = np.outer(t, t)
    a = np.zeros(DIM)
    a[3:] = Ptt @ (cfg.kp_1ps2 * r_level - cfg.kd_1ps * _vec(inp.w_body_radps))
    return _out(name, a, _angular_metric(Ptt, cfg.metric_gain))


@_guarded
def damping(inp: PolicyInputs, cfg: DampingConfig, name: str = "damping") -> PolicyOutput:
    """a = -kd (v, ω) with a small isotropic metric."""
    if not _finite(inp.v_body_mps, inp.w_body_radps):
        return _idle(name, "no state")
    a = -cfg.kd_1ps * np.concatenate([_vec(inp.v_body_mps), _vec(inp.w_body_radps)])
    return _out(name, a, cfg.metric_gain * np.eye(DIM))


class IntegralAction:
    """Integral of the wall-parallel offset of the target from the tip ray (body, m·s), with anti-windup."""

    def __init__(self, cfg: IntegralConfig, name: str = "integral") -> None:
        self.cfg = cfg
        self.name = name
        self.I_body_ms = np.zeros(3)

    def reset(self) -> None:
        self.I_body_ms = np.zeros(3)

    def __call__(self, inp: PolicyInputs) -> PolicyOutput:
        return self.update(inp)

    def update(self, inp: PolicyInputs) -> PolicyOutput:
        with np.errstate(all="ignore"):
            return self._update(inp)

    def _update(self, inp: PolicyInputs) -> PolicyOutput:
        cfg = self.cfg
        err = _image_error(inp, MIN_DEPTH_M)
        P = wall_projector(inp)
        if err is None or P is None or not _finite(inp.T_body_cam):
            return _idle(self.name, "no target")  # hold the integral: a brief dropout keeps the trim
        s, s_star, Z = err
        R_bc = np.asarray(inp.T_body_cam, dtype=np.float64)[:3, :3]
        e_body = P @ (R_bc @ np.array([Z * (s[0] - s_star[0]), Z * (s[1] - s_star[1]), 0.0]))
        dt = float(inp.dt_s)
        if math.isfinite(dt) and 0.0 < dt < 1.0 and float(np.linalg.norm(e_body)) < cfg.engage_radius_m:
            self.I_body_ms = self.I_body_ms + e_body * dt
        if cfg.ki_1ps3 > 0.0:
            I_max = cfg.max_accel_mps2 / cfg.ki_1ps3
            n_I = float(np.linalg.norm(self.I_body_ms))
            if n_I > I_max:
                self.I_body_ms = self.I_body_ms * (I_max / n_I)
        if not _finite(self.I_body_ms):
            self.reset()
        a = np.zeros(DIM)
        a[:3] = cfg.ki_1ps3 * (P @ self.I_body_ms)
        return _out(self.name, a, _linear_metric(P, cfg.metric_gain))


@dataclass(frozen=True)
class HoverConfig:
    weight: float = param(1.0, "", 0.0, 100.0, "resolve weight w_i", tunable=True)
    kp_1ps2: float = param(2.0, "1/s^2", 0.0, 100.0, "stiffness towards the hover anchor", tunable=True)
    kd_1ps: float = param(2.5, "1/s", 0.0, 100.0, "damping of the vehicle's velocity", tunable=True)
    metric_gain: float = param(1.0, "", 0.0, 1e4, "scale m of the metric m (I - O) on the free directions")
    owned_threshold: float = param(
        0.05, "", 0.0, 1.0, "a direction counts as owned by other policies above this metric eigenvalue"
    )


class PositionHold:
    """Hover: hold the position in the linear directions no other policy owns (ACQUIRE, ABORT, DONE).

    The anchor follows the vehicle along the owned directions (projector O from the other policies'
    metrics), so when a policy lets go of a direction the vehicle holds where it is, not where the
    anchor was set long ago. a = kp R^T (anchor - p) - kd v, metric m (I - O): no fight with owners.
    """

    def __init__(self, cfg: HoverConfig, name: str = "hover") -> None:
        self.cfg = cfg
        self.name = name
        self.anchor_ned_m: FloatArray | None = None

    def reset(self) -> None:
        self.anchor_ned_m = None

    def __call__(self, inp: PolicyInputs) -> PolicyOutput:
        cfg = self.cfg
        if not _finite(inp.p_ned_m, inp.R_ned_body, inp.v_body_mps):
            return _idle(self.name, "no position")
        p = _vec(inp.p_ned_m)  # type: ignore[arg-type]
        R = np.asarray(inp.R_ned_body, dtype=np.float64).reshape(3, 3)
        O_b = np.zeros((3, 3))
        if inp.owned_linear_body is not None and _finite(inp.owned_linear_body):
            O_b = np.asarray(inp.owned_linear_body, dtype=np.float64).reshape(3, 3)
        if self.anchor_ned_m is None or not _finite(self.anchor_ned_m):
            self.anchor_ned_m = p.copy()
        O_w = R @ O_b @ R.T
        self.anchor_ned_m = self.anchor_ned_m + O_w @ (p - self.anchor_ned_m)
        free = np.eye(3) - O_b
        a = np.zeros(DIM)
        a[:3] = free @ (cfg.kp_1ps2 * (R.T @ (self.anchor_ned_m - p)) - cfg.kd_1ps * _vec(inp.v_body_mps))
        return _out(self.name, a, _linear_metric(0.5 * (free + free.T), cfg.metric_gain))


def owned_projector(
    outputs: Sequence[PolicyOutput], weights: Mapping[str, float], threshold: float
) -> FloatArray:
    """Projector onto the linear directions where the weighted metrics sum above `threshold`."""
    S = np.zeros((3, 3))
    for out in outputs:
        M = np.asarray(out.M, dtype=np.float64)
        w = float(weights.get(out.name, 1.0))
        if M.shape == (DIM, DIM) and np.all(np.isfinite(M)) and math.isfinite(w) and w > 0.0:
            S += w * M[:3, :3]
    lam, V = np.linalg.eigh(0.5 * (S + S.T))
    V_owned = V[:, lam > threshold]
    return V_owned @ V_owned.T


# --- registry and profile selection ------------------------------------------------------------------

Policy = Callable[[PolicyInputs], PolicyOutput]


@dataclass(frozen=True)
class PolicySpec:
    config: type[Any]
    make: Callable[[Any, str], Policy]  # (config, name) -> policy callable
    doc: str


def _pure(fn: Callable[..., PolicyOutput]) -> Callable[[Any, str], Policy]:
    def make(cfg: Any, name: str) -> Policy:
        return functools.partial(fn, cfg=cfg, name=name)

    return make


REGISTRY: dict[str, PolicySpec] = {
    "visual_servo": PolicySpec(VisualServoConfig, _pure(visual_servo), "IBVS parallel to the wall"),
    "normal_keeping": PolicySpec(NormalKeepingConfig, _pure(normal_keeping), "end-effector axis onto -n"),
    "distance_keeping": PolicySpec(DistanceKeepingConfig, _pure(distance_keeping), "standoff along n"),
    "stabilisation": PolicySpec(StabilisationConfig, _pure(stabilisation), "roll about n level"),
    "damping": PolicySpec(DampingConfig, _pure(damping), "small damping on all axes"),
    "integral": PolicySpec(IntegralConfig, lambda cfg, name: IntegralAction(cfg, name), "static offsets"),
    "hover": PolicySpec(HoverConfig, lambda cfg, name: PositionHold(cfg, name), "hold free directions"),
}


@dataclass(frozen=True)
class PoliciesConfig:
    """`control.policies` in a profile: which policies run, and each one's parameters."""

    enabled: tuple[str, ...] = param(
        ("visual_servo", "normal_keeping", "distance_keeping", "stabilisation", "damping"),
        "",
        doc="policies to run, by registry name",
        choices=tuple(REGISTRY),
    )
    visual_servo: VisualServoConfig = section(VisualServoConfig, "image-based visual servoing")
    normal_keeping: NormalKeepingConfig = section(NormalKeepingConfig, "axis alignment with the wall normal")
    distance_keeping: DistanceKeepingConfig = section(DistanceKeepingConfig, "standoff from ToF depth")
    stabilisation: StabilisationConfig = section(StabilisationConfig, "rotation about the wall normal")
    damping: DampingConfig = section(DampingConfig, "damping on all axes")
    integral: IntegralConfig = section(IntegralConfig, "integral action on wall-parallel offsets")
    hover: HoverConfig = section(HoverConfig, "position hold in the directions no other policy owns")

    def validate(self) -> None:
        unknown = [p for p in self.enabled if p not in REGISTRY]
        if unknown:
            raise ConfigError(f"enabled: unknown policy {unknown[0]!r}; known: {', '.join(REGISTRY)}")
        if len(set(self.enabled)) != len(self.enabled):
            raise ConfigError(f"enabled: each policy at most once, is {list(self.enabled)}")


def build_policies(cfg: PoliciesConfig) -> dict[str, Policy]:
    """Instantiate the enabled policies (name -> callable) from the registry; no if/else on names."""
    cfg.validate()
    built: dict[str, Policy] = {}
    for name in cfg.enabled:
        spec, section_cfg = REGISTRY[name], getattr(cfg, name)
        if not isinstance(section_cfg, spec.config):
            raise ConfigError(f"{name}: expected {spec.config.__name__}, is {type(section_cfg).__name__}")
        built[name] = spec.make(section_cfg, name)
    return built


def policy_weights(cfg: PoliciesConfig) -> dict[str, float]:
    """name -> resolve weight w_i of the enabled policies."""
    return {name: float(getattr(cfg, name).weight) for name in cfg.enabled}


def evaluate(policies: Mapping[str, Policy], inp: PolicyInputs) -> list[PolicyOutput]:
    """Run every policy on the same inputs, in registry order of `policies`."""
    return [policy(inp) for policy in policies.values()]


def reset_all(policies: Mapping[str, Policy] | Sequence[Policy]) -> None:
    """Clear the state of stateful policies (integrators) after a target loss or a mode change."""
    items = policies.values() if isinstance(policies, Mapping) else policies
    for p in items:
        reset = getattr(p, "reset", None)
        if callable(reset):
            reset()
