"""The mission controller (pure): from odometry, the target estimate, the ToF wall plane and the
contact sensor to one setpoint per control tick, through the mission state machine and the mixed
motion policies. No asyncio, no bus, no clock: `step()` gets everything it reads.

Per tick:
1. geometry: the wall plane (kept in world NED since its ToF frame, so it moves with the vehicle
   between frames) and the target, both in body FRD and camera; the tip's distance to the wall
   along n; the alignment error Z |s - s*| (target vs the tip's image ray, metres at target depth);
2. the mission core steps on those (flightd.mission.core) and says which policies weigh how much
   and what the tip-to-wall distance reference is;
3. every enabled policy runs on the same `PolicyInputs`; hover last, holding the linear directions
   the others leave free (`owned_projector`); the metric-weighted resolve mixes them
   (flightd.control.resolve) into a* = (linear, angular) in body FRD about the body origin;
4. a* becomes a setpoint: linear acceleration rotated into NED, with a speed governor at the
   velocity limit; the angular acceleration integrates into a body-rate command and that into an
   attitude target for the fully actuated airframe (a "rate-integrated attitude": the autopilot's
   attitude loop tracks it, and with no angular demand the attitude target simply stays).

Policy weights: the mission's four (visual_servo, normal_keeping, distance, damping) scale the
profile's weights; `integral` rides with the visual servo, `stabilisation` with normal keeping,
`distance_keeping` with distance; `hover` always runs (its metric lives only where no one else acts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from flightd.control.limits import Limits
from flightd.control.policies import (
    PoliciesConfig,
    Policy,
    PolicyInputs,
    PositionHold,
    build_policies,
    down_in_body,
    owned_projector,
    policy_weights,
    reset_all,
)
from flightd.control.resolve import PolicyDebug, PolicyOutput, ResolveConfig, resolve
from flightd.geometry import (
    Quat,
    Vec3,
    q_conj,
    q_from_rotvec,
    q_mul,
    q_normalized,
    q_tilt_rad,
    q_to_rotvec,
    q_yaw,
)
from flightd.mission.core import (
    TARGET_STATES,
    DistanceMode,
    MissionCommand,
    MissionCommandKind,
    MissionConfig,
    MissionCore,
    MissionInputs,
    MissionOutput,
    MissionState,
    PolicyWeights,
)
from flightd.msgs import Odometry, Setpoint, SetpointKind, WallPlane
from flightd.perception.extrinsics import RigExtrinsics, apply_T, inv_T, rot_from_quat
from flightd.schema import param
from flightd.tracking.core import TargetState, TrackEstimate

FloatArray = NDArray[np.float64]

MISSION_POLICY_GROUP: dict[str, str] = {
    "visual_servo": "visual_servo",
    "integral": "visual_servo",
    "normal_keeping": "normal_keeping",
    "stabilisation": "normal_keeping",
    "distance_keeping": "distance",
    "damping": "damping",
}
APPROACH_RECOVERY_FACTOR = 3.0  # in APPROACH the tip may close in at this x the reference speed ...
APPROACH_RECOVERY_MIN_MPS = 0.03  # ... and at least this fast
SPEED_GOVERNOR_GAIN_PER_S = 2.0
RELEASE_TRACK = -1  # lock_track_id: back to the tracker's own selection  # braking acceleration per m/s over the velocity limit
SEARCH_YAW_KP_PER_S2 = 4.0  # ACQUIRE's heading sweep: heading error to yaw acceleration ...
SEARCH_YAW_KD_PER_S = 4.0  # ... and rate error to yaw acceleration


@dataclass(frozen=True)
class MissionControlConfig:
    """How the mission controller reads its sensors and shapes its output (profile `mission_control`)."""

    contact_force_threshold_n: float = param(
        0.2, "N", 0.0, 100.0, "tip force sensor reading above this counts as contact", tunable=True
    )
    contact_push_mps2: float = param(
        0.5, "m/s^2", 0.0, 3.0, "preload pressing the seated tip in CONTACT / HOLD (x mass = force)"
    )
    search_push_mps2: float = param(
        0.1,
        "m/s^2",
        0.0,
        3.0,
        "lighter preload while the tip touches beside the hole, so the servo can slide it in",
    )
    rate_hz: float = param(
        50.0,
        "Hz",
        5.0,
        1000.0,
        "mission and policy steps per second (odometry arrives at 200 Hz; the "
        "vehicle's 80 ms acceleration lag needs no more, and the loop keeps time for everything else)",
    )
    plane_timeout_s: float = param(0.5, "s", 0.05, 10.0, "a ToF wall plane older than this is unknown")
    plane_min_inliers: float = param(0.3, "", 0.0, 1.0, "plane fits with fewer inliers are ignored")
    max_rate_cmd_radps: float = param(0.6, "rad/s", 0.01, 5.0, "largest body-rate command")
    max_attitude_lead_rad: float = param(
        0.15, "rad", 0.01, 1.0, "the attitude target leads the measured attitude by at most this"
    )
    max_tilt_margin_rad: float = param(
        0.1, "rad", 0.0, 1.0, "measured tilt beyond the limit by more than this aborts (limits_exceeded)"
    )
    max_speed_margin: float = param(
        1.5, "", 1.0, 10.0, "measured speed above this x the velocity limit aborts (limits_exceeded)"
    )


@dataclass(frozen=True, slots=True)
class PlaneBody:
    """The wall plane in body FRD at its ToF frame's time: n . x + d = 0, n from the wall towards
    the vehicle. Between frames it moves with the vehicle's velocity (not with the odometry's
    position, whose white noise would enter the distance)."""

    t_s: float
    n_body: FloatArray
    d_m: float


@dataclass(frozen=True, slots=True, eq=False)
class ControllerOutput:
    setpoint: Setpoint
    mission: MissionOutput
    debug: PolicyDebug
    outputs: tuple[PolicyOutput, ...]
    wall_distance_m: float
    align_error_m: float
    contact: bool
    a_body: FloatArray = field(default_factory=lambda: np.zeros(6))
    lock_track_id: int | None = None  # ask the tracker to follow this track (RELEASE_TRACK: let go)
    square_error_deg: float = math.nan  # tip axis to the wall normal; NaN: no wall plane


def plane_to_body(plane: WallPlane, T_body_cam: FloatArray) -> PlaneBody | None:
    """A camera-frame ToF plane fit into body FRD."""
    n_c = np.asarray(plane.n_cam, dtype=np.float64)
    if not (plane.valid and np.all(np.isfinite(n_c)) and math.isfinite(plane.d_m)):
        return None
    R_bc, t_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    n_b = R_bc @ n_c
    return PlaneBody(plane.t_s, n_b, plane.d_m - float(n_b @ t_bc))


class MissionController:
    """Mission core + policies + resolve -> setpoint. One instance per daemon; `start()` per run."""

    def __init__(
        self,
        mission: MissionConfig,
        policies: PoliciesConfig,
        rig: RigExtrinsics,
        limits: Limits,
        config: MissionControlConfig | None = None,
        resolve_config: ResolveConfig | None = None,
    ) -> None:
        self.cfg = config or MissionControlConfig()
        self.mission_cfg = mission
        self.core = MissionCore(mission)
        self.policies_cfg = policies
        self.policies: dict[str, Policy] = build_policies(policies)
        self.base_weights = policy_weights(policies)
        self.rig = rig
        self.limits = limits
        self.resolve_cfg = resolve_config or ResolveConfig()
        self.plane: PlaneBody | None = None
        self._plane_t_s = -math.inf
        self.q_cmd: Quat | None = None
        self.w_cmd = np.zeros(3)
        self._last_t: float | None = None
        self._last_state = self.core.state
        self._run_start_p: FloatArray | None = None
        self._search_yaw0: float | None = None  # heading where this ACQUIRE started (its sweep's centre)
        self.last: ControllerOutput | None = None
        self._rig_cache: tuple[float, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] | None = None

    # --- inputs ---------------------------------------------------------------------------------

    def on_plane(self, plane: WallPlane, arm_angle_rad: float) -> None:
        """Keep the newest usable ToF plane, in body coordinates."""
        if plane.t_s <= self._plane_t_s or plane.inlier_ratio < self.cfg.plane_min_inliers:
            return
        pb = plane_to_body(plane, self.rig.T_body_cam(arm_angle_rad))
        if pb is not None:
            self.plane, self._plane_t_s = pb, plane.t_s

    def retune(self, policies: PoliciesConfig, config: MissionControlConfig) -> None:
        """Operator PARAM_SET of a policy gain or weight: the policies are built anew between two
        ticks (integrators and the hover anchor start afresh)."""
        built = build_policies(policies)  # raises before anything changes
        self.policies_cfg, self.policies, self.base_weights = policies, built, policy_weights(policies)
        self.cfg = config

    def start(self, odom: Odometry) -> None:
        """A fresh attitude command from the measured state; the hover anchor where we are."""
        self.q_cmd = odom.q_wxyz
        self.w_cmd = np.asarray(odom.w_frd_radps, dtype=np.float64).copy()
        reset_all(self.policies)

    def _rig_at(self, arm_angle_rad: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """T_body_cam, tip in body, tip in camera, tip axis in body at this arm angle (cached: the
        arm moves rarely and the loop runs at 200 Hz)."""
        if self._rig_cache is None or self._rig_cache[0] != arm_angle_rad:
            a = arm_angle_rad
            self._rig_cache = (
                a,
                (
                    self.rig.T_body_cam(a),
                    self.rig.p_tip_body(a),
                    self.rig.p_tip_cam(),
                    self.rig.T_body_arm(a)[:3, 0],
                ),
            )
        return self._rig_cache[1]

    def suspend(self, t_s: float, reason: str) -> None:
        """The control core holds on stale odometry and will resume: an attempt backs off into
        RECOVER (a retry, if one is left), a recovery goes on waiting it out."""
        self.core.interrupt(t_s, reason)
        self.q_cmd = None  # re-anchored on the attitude odometry gives when it is back
        self._last_t = None

    def abort(self, t_s: float, reason: str, link_ok: bool, odometry_fresh: bool) -> None:
        """The control core left the mission (hold): abort it, so a resume starts from ACQUIRE."""
        self.core.step(
            MissionInputs(
                t_s=t_s,
                target_valid=False,
                target_state=TargetState.NEVER_SEEN,
                wall_distance_m=math.nan,
                align_error_m=math.nan,
                link_ok=link_ok,
                odometry_fresh=odometry_fresh,
                limits_ok=True,
                commands=(MissionCommand(MissionCommandKind.ABORT, source=f"control: {reason}"),),
            )
        )
        self.q_cmd = None
        self._last_t = None

    # --- the step ---------------------------------------------------------------------------------

    def step(
        self,
        t_s: float,
        odom: Odometry,
        target: TrackEstimate | None,
        arm_angle_rad: float,
        contact_force_n: float,
        link_ok: bool,
        commands: Sequence[MissionCommand] = (),
        manual_rate_mps: float = 0.0,
    ) -> ControllerOutput:
        dt = 0.0 if self._last_t is None else max(0.0, min(0.1, t_s - self._last_t))
        self._last_t = t_s
        if self.q_cmd is None:
            self.start(odom)
        R_wb = rot_from_quat(odom.q_wxyz)
        T_bc, p_tip_b, p_tip_c, ee_axis_b = self._rig_at(arm_angle_rad)
        p_w = np.asarray(odom.p_ned_m, dtype=np.float64)

        v_b = R_wb.T @ np.asarray(odom.v_ned_mps, dtype=np.float64)
        n_b: FloatArray | None = None
        wall_d = square_deg = math.nan
        pl = self.plane
        age_s = t_s - pl.t_s if pl is not None else math.inf
        if pl is not None and age_s <= self.cfg.plane_timeout_s:
            n_b = pl.n_body
            # The body moved by v age since the frame: d' = d + (n . v) age, as the distance
            # policy's d_dot = n . v (n points out of the wall, so flying at it shrinks d).
            d_b = pl.d_m + float(n_b @ v_b) * max(0.0, age_s)
            wall_d = float(n_b @ p_tip_b) + d_b
            # Square: the tip axis points into the wall, against its outward normal.
            square_deg = math.degrees(math.acos(max(-1.0, min(1.0, -float(n_b @ ee_axis_b)))))

        p_target_c: FloatArray | None = None
        align = math.nan
        if target is not None and target.valid:
            p_target_c = apply_T(inv_T(T_bc), np.asarray(target.p_body_frd_m, dtype=np.float64))
            if p_target_c[2] > 1e-3 and p_tip_c[2] > 1e-3:
                s = p_target_c[:2] / p_target_c[2]
                s_star = p_tip_c[:2] / p_tip_c[2]
                align = float(p_target_c[2] * np.linalg.norm(s - s_star))
            else:
                p_target_c = None

        contact = math.isfinite(contact_force_n) and contact_force_n > self.cfg.contact_force_threshold_n
        speed = math.sqrt(sum(c * c for c in odom.v_ned_mps))
        limits_ok = (
            q_tilt_rad(odom.q_wxyz) <= self.limits.max_tilt_rad + self.cfg.max_tilt_margin_rad
            and speed <= self.limits.max_velocity_mps * self.cfg.max_speed_margin
        )
        mo = self.core.step(
            MissionInputs(
                t_s=t_s,
                target_valid=p_target_c is not None,
                target_state=target.state if target is not None else TargetState.NEVER_SEEN,
                wall_distance_m=wall_d,
                align_error_m=align,
                link_ok=link_ok,
                odometry_fresh=True,
                limits_ok=limits_ok,
                contact=contact,
                manual_rate_mps=manual_rate_mps,
                commands=tuple(commands),
                target_why=target_why(target),
                normal_error_deg=square_deg,
            )
        )
        lock: int | None = None
        retried = False
        for e in mo.events:
            if e.to_state is MissionState.ACQUIRE and e.from_state is not MissionState.RECOVER:
                self._run_start_p = p_w.copy()  # where this run looks for its target from
            elif e.to_state is MissionState.RECOVER:
                self._return_to_start(p_w, R_wb, n_b)
            retried |= e.from_state is MissionState.RECOVER and e.to_state is MissionState.ACQUIRE
            if e.to_state is MissionState.ACQUIRE:
                self._search_yaw0 = q_yaw(odom.q_wxyz)
        if mo.state is not self._last_state:
            if mo.state not in TARGET_STATES:
                reset_all([p for n, p in self.policies.items() if n != "hover"])
            if mo.state is MissionState.ALIGN and target is not None and target.valid:
                lock = target.track_id  # follow this one target from here on, whatever else appears
            elif mo.state is MissionState.ACQUIRE and retried:
                # A retry goes for the same hole: keep the lock (the tracker takes a new track where
                # the lost one was). Released, the aim selection would look for a hole on the
                # optical axis, which aligning on the tip (below the axis) has moved off it.
                pass
            elif mo.state in (MissionState.ABORT, MissionState.DONE, MissionState.ACQUIRE):
                lock = RELEASE_TRACK
            self._last_state = mo.state

        inp = PolicyInputs(
            dt_s=dt,
            v_body_mps=v_b,
            w_body_radps=np.asarray(odom.w_frd_radps, dtype=np.float64),
            T_body_cam=T_bc,
            p_tip_cam_m=p_tip_c,
            p_target_cam_m=p_target_c,
            n_wall_body=n_b,
            wall_distance_m=wall_d,
            down_body=down_in_body(odom.q_wxyz),
            ee_axis_body=ee_axis_b,
            standoff_override_m=mo.distance_ref_m,
            approach_speed_limit_mps=self._approach_limit(mo),
            push_mps2=self._push(mo, wall_d),
            p_ned_m=p_w,
            R_ned_body=R_wb,
        )
        weights = self._weights(mo.weights)
        others = [p(inp) for n, p in self.policies.items() if n != "hover"]
        outputs = list(others)
        hover = self.policies.get("hover")
        if isinstance(hover, PositionHold):
            owned = owned_projector(others, weights, hover.cfg.owned_threshold)
            outputs.append(hover(replace(inp, owned_linear_body=owned)))
        a_star, debug = resolve(outputs, weights, self.resolve_cfg)
        if mo.state is MissionState.ACQUIRE and self.mission_cfg.search_yaw_max_deg > 0:
            a_star = a_star.copy()
            a_star[5] += self._search_yaw_accel(odom, mo)
        sp = self._setpoint(t_s, odom, R_wb, a_star, dt, mo)
        out = ControllerOutput(
            sp, mo, debug, tuple(outputs), wall_d, align, contact, a_star, lock, square_deg
        )
        self.last = out
        return out

    def _search_yaw_accel(self, odom: Odometry, mo: MissionOutput) -> float:
        """Yaw acceleration (body z, FRD: + clockwise from above) that follows the search sweep."""
        if self._search_yaw0 is None:
            self._search_yaw0 = q_yaw(odom.q_wxyz)
        err = self._search_yaw0 + mo.search_yaw_rad - q_yaw(odom.q_wxyz)
        err = math.atan2(math.sin(err), math.cos(err))
        rate_err = mo.search_yaw_rate_radps - float(odom.w_frd_radps[2])
        return SEARCH_YAW_KP_PER_S2 * err + SEARCH_YAW_KD_PER_S * rate_err

    def _return_to_start(self, p_w: FloatArray, R_wb: FloatArray, n_b: FloatArray | None) -> None:
        """RECOVER: the hover anchor goes back, parallel to the wall, to where the run started
        looking (its view of the target), at the current wall distance; the distance policy flies
        the normal. Without a wall normal the hover keeps holding where the vehicle is."""
        hover = self.policies.get("hover")
        start = self._run_start_p
        if not isinstance(hover, PositionHold) or start is None or n_b is None:
            return
        n_w = R_wb @ n_b
        hover.anchor_ned_m = start + n_w * float(n_w @ (p_w - start))

    def _push(self, mo: MissionOutput, wall_d: float) -> float:
        if mo.distance_mode is not DistanceMode.CONTACT_HOLD:
            return math.nan
        c = self.mission_cfg
        seated = math.isfinite(wall_d) and wall_d <= c.contact_distance_m + c.touch_tolerance_m
        return self.cfg.contact_push_mps2 if seated or not c.require_seated else self.cfg.search_push_mps2

    def _approach_limit(self, mo: MissionOutput) -> float:
        """In APPROACH the tip closes in no faster than the mission's reference moves."""
        if mo.distance_mode is not DistanceMode.APPROACH:
            return math.nan
        c = self.mission_cfg
        final = mo.distance_ref_m <= c.final_approach_distance_m
        speed = c.final_approach_speed_mps if final else c.approach_speed_mps
        # Room above the reference's own speed to win back what a gust took, but no ramming.
        return max(APPROACH_RECOVERY_FACTOR * speed, APPROACH_RECOVERY_MIN_MPS)

    def _weights(self, w: PolicyWeights) -> dict[str, float]:
        group = {
            "visual_servo": w.visual_servo,
            "normal_keeping": w.normal_keeping,
            "distance": w.distance,
            "damping": w.damping,
        }
        out: dict[str, float] = {}
        for name, base in self.base_weights.items():
            g = MISSION_POLICY_GROUP.get(name)
            out[name] = base * (group[g] if g is not None else 1.0)
        return out

    def _setpoint(
        self, t_s: float, odom: Odometry, R_wb: FloatArray, a_star: FloatArray, dt: float, mo: MissionOutput
    ) -> Setpoint:
        cfg = self.cfg
        a_ned = R_wb @ a_star[:3]
        v = np.asarray(odom.v_ned_mps, dtype=np.float64)
        speed = float(np.linalg.norm(v))
        if speed > self.limits.max_velocity_mps:
            # Governor: no push beyond the velocity limit, and a pull back.
            u = v / speed
            along = float(a_ned @ u)
            want = -(speed - self.limits.max_velocity_mps) * SPEED_GOVERNOR_GAIN_PER_S
            if along > want:
                a_ned = a_ned - (along - want) * u
        # Rate-integrated attitude target.
        w = self.w_cmd + a_star[3:] * dt
        n = float(np.linalg.norm(w))
        if n > cfg.max_rate_cmd_radps:
            w = w * (cfg.max_rate_cmd_radps / n)
        if not np.all(np.isfinite(w)):
            w = np.zeros(3)
        self.w_cmd = w
        q_cmd = self.q_cmd if self.q_cmd is not None else odom.q_wxyz
        q_cmd = q_normalized(q_mul(q_cmd, q_from_rotvec(*(w * dt))))
        lead = np.asarray(q_to_rotvec(q_mul(q_conj(odom.q_wxyz), q_cmd)))
        lead_n = float(np.linalg.norm(lead))
        if lead_n > cfg.max_attitude_lead_rad:  # anti-windup: the target stays near the vehicle
            lead = lead * (cfg.max_attitude_lead_rad / lead_n)
            q_cmd = q_normalized(q_mul(odom.q_wxyz, q_from_rotvec(*lead)))
        self.q_cmd = q_cmd
        a: Vec3 = (float(a_ned[0]), float(a_ned[1]), float(a_ned[2]))
        return Setpoint(
            t_s,
            SetpointKind.ACCELERATION,
            a,
            odom.v_ned_mps,
            odom.p_ned_m,
            q_yaw(q_cmd),
            q_cmd,
            f"mission {mo.state}",
        )

    def status(self) -> dict[str, object]:
        last = self.last
        if last is None:
            return {"state": str(self.core.state)}
        mo = last.mission
        return {
            "state": str(mo.state),
            "reason": mo.reason,
            "waiting_for": mo.waiting_for,
            "distance_mode": str(mo.distance_mode),
            "distance_ref_m": round(mo.distance_ref_m, 4),
            "wall_distance_m": _r(last.wall_distance_m),
            "align_error_m": _r(last.align_error_m),
            "contact": last.contact,
            "manual": mo.manual_distance,
            "standoff_m": mo.standoff_m,
            "attempt": mo.attempt,
            "retries": mo.retries,
        }

    def policies_view(self) -> dict[str, object]:
        """Each policy's live acceleration, metric eigenvalues and weight, and the resolved command."""
        last = self.last
        if last is None:
            return {"policies": [], "resolved": None, "state": str(self.core.state)}
        by_name = {o.name: o for o in last.outputs}
        rows = []
        for term in last.debug.terms:
            o = by_name.get(term.name)
            rows.append(
                {
                    "name": term.name,
                    "weight": round(term.weight, 4),
                    "used": term.used,
                    "a": [round(float(x), 4) for x in (o.a if o is not None else np.zeros(6))],
                    "a_norm": _r(term.a_norm),
                    "metric_eig": [round(float(x), 4) for x in term.eig_M],
                    "note": term.reason,
                }
            )
        return {
            "state": str(last.mission.state),
            "policies": rows,
            "resolved": [round(float(x), 4) for x in last.debug.a],
            "rejected": dict(last.debug.rejected),
            "clamped": list(last.debug.clamped),
        }


def target_why(target: TrackEstimate | None) -> str:
    """Why the tracker follows this target, for the mission's reason (empty when none)."""
    if target is None or not target.valid or not target.chosen_by:
        return ""
    out = f"track {target.track_id}, chosen by {target.chosen_by}"
    if math.isfinite(target.evidence):
        out += f": block evidence {target.evidence:.2f} over {target.evidence_hits} detections"
    return out


def _r(x: float) -> float | None:
    return round(x, 4) if math.isfinite(x) else None


__all__ = [
    "ControllerOutput",
    "MissionControlConfig",
    "MissionController",
    "MissionState",
    "PlaneBody",
    "plane_to_body",
]
