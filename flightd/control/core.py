"""The control-loop core (pure): one `step()` per odometry sample, or per missed deadline.

Inputs: time, the latest odometry (None when none arrived in time), what the autopilot says of
itself, whether the link is up, and at most one operator command. Outputs: the setpoint to stream
(always finite and within limits), the autopilot requests to make (arm, offboard, hold, land) and
the control state with its reason.

Modes: IDLE (nothing streamed) -> ENTERING (hold setpoints stream; arm and ask for offboard once
they have streamed for `offboard_entry_s`) -> ACTIVE (the plan runs) -> DONE (holds the last point;
after a land, streams nothing once the autopilot has taken it: left offboard, landed or disarmed).
HOLD is entered from any streaming mode when odometry goes stale, the link drops, the autopilot
leaves offboard, a plan step fails, the controller diverges or the operator says so; it is left
only by an operator ENGAGE. A disarm by the autopilot while streaming goes back to IDLE and stays
there (nothing re-arms by itself) until an operator ENGAGE.

Safety rules kept here (each has a test):
- The hold point is a pose the vehicle really had: the last fresh one when a hold begins, and
  after a loss of odometry or link, the first fresh one when it returns (so nothing moves on
  recovery). While the autopilot flies the vehicle itself (not in offboard) or it is on the
  ground, the hold point follows the vehicle.
- Odometry is checked before it is believed (`OdometryGate`): non-finite values, and position or
  velocity jumps that the last state and a physical acceleration bound cannot explain, are
  rejected and counted. A jump that stays consistent for `JUMP_CONFIRM_S` is a new frame: the
  vehicle holds there. A change of `reset_counter` is the estimator's own reset: the hold point
  and the plan shift with it instead of the jump being flown.
- Every setpoint passes the limit gate and then the speed governor: an acceleration never pushes
  the vehicle's speed past `max_velocity_mps`, and above it the command brakes.
- A divergence monitor: speed past 1.5x its limit, or a tracking error past `DIVERGE_ERROR_M`, is a
  fault that holds with zero-velocity setpoints (the autopilot damps), not with the loop that
  diverged.
The controller of plan steps and holds is a PD on position around the plan reference.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass, replace

from flightd.control.limits import Limits, clamp_norm, enforce
from flightd.control.plan import PlanRunner, PlanStep
from flightd.geometry import is_finite_vec, quat_from_yaw, yaw_from_quat
from flightd.mission.controller import ControllerOutput, MissionController
from flightd.mission.core import RETRY_STATES, MissionCommand, MissionCommandKind, MissionState
from flightd.msgs import (
    ZERO3,
    ControlMode,
    ControlState,
    Odometry,
    OperatorCommand,
    OperatorCommandKind,
    Setpoint,
    SetpointKind,
    Vec3,
    VehicleStatus,
)
from flightd.tracking.core import TrackEstimate

JUMP_POSITION_M = 0.5  # position innovation always allowed (estimator noise, small corrections)
JUMP_VELOCITY_MPS = 2.0  # velocity innovation always allowed
PHYSICAL_ACCEL_MPS2 = 12.0  # no multicopter accelerates harder than this
PHYSICAL_SPEED_MPS = 8.0  # nor moves faster than this while flown by this daemon's limits
FUTURE_STAMP_S = 1.0  # odometry stamped this far past the loop's time is not believed
JUMP_CONFIRM_S = 0.25  # a jump that stays self-consistent this long is a new frame, not a glitch
SPEED_GOVERNOR_TAU_S = 0.3  # the governor lets speed approach its limit at this time constant
DIVERGE_SPEED_FACTOR = 1.5  # true speed past this multiple of max_velocity (plus the margin) is divergence
DIVERGE_SPEED_MARGIN_MPS = 0.25
DIVERGE_ERROR_M = 1.0  # plan or hold tracking error past this is divergence
DIVERGE_PERSIST_S = 0.05  # both must hold this long (a single noisy sample is no fault)
DIVERGE_WINDOW_S = 1.0  # the tracking error's peak per window ...
DIVERGE_GROWTH = 1.3  # ... growing by this factor window after window ...
DIVERGE_GROWTH_WINDOWS = 3  # ... this many windows in a row ...
DIVERGE_GROWTH_FLOOR_M = 0.15  # ... to a peak above this is a growing oscillation


class Request(enum.StrEnum):
    ARM = "arm"
    OFFBOARD = "offboard"
    HOLD_MODE = "hold_mode"
    LAND_MODE = "land_mode"
    TAKEOFF = "takeoff"  # the autopilot's own takeoff to `ControlCore.takeoff_alt_m` above the start


@dataclass(frozen=True, slots=True)
class CoreConfig:
    setpoint_kind: SetpointKind
    kp_pos: float
    kd_vel: float
    kp_vel_mode: float
    limits: Limits
    odometry_timeout_s: float
    offboard_entry_s: float
    request_retry_s: float
    auto_engage: bool
    max_offset_m: float
    ref_accel_mps2: float = 0.8
    # The autopilot leaves the ground only by its own takeoff command and drops it for any setpoint
    # (ArduCopter GUIDED): a takeoff step from the ground is then the autopilot's climb.
    takeoff_by_autopilot: bool = False
    # A mission interrupted by stale odometry resumes into its recovery (back off, retry) once
    # odometry has been fresh this long with the vehicle still offboard and armed; 0: never.
    resume_after_loss_s: float = 1.0


@dataclass(frozen=True, slots=True, eq=False)
class MissionWorld:
    """What the mission controller reads besides odometry (latest values from the bus)."""

    target: TrackEstimate | None
    arm_angle_rad: float
    contact_force_n: float


@dataclass(frozen=True, slots=True)
class StepResult:
    setpoint: Setpoint | None
    requests: tuple[Request, ...]
    state: ControlState
    changed: bool
    note: str = ""  # what the limit gate changed, if anything
    mission: ControllerOutput | None = None  # this tick's mission step, when one ran


class GateVerdict(enum.StrEnum):
    ACCEPT = "accept"
    REJECT = "reject"  # a glitch: counted and ignored
    NEW_FRAME = "new_frame"  # a jump that proved consistent: the estimate lives elsewhere now
    RESET = "reset"  # the estimator says it reset (reset_counter): shift by `delta`


class OdometryGate:
    """Decides whether an odometry sample is believed (pure).

    A sample is consistent with a previous one when its position lies within
    JUMP_POSITION_M + min(a dt^2, v_max dt) of the constant-velocity prediction and its velocity within
    JUMP_VELOCITY_MPS + a dt, with a and v_max the physical bounds. Rejected samples are chained: when
    they agree with each other for JUMP_CONFIRM_S, the chain is accepted as a new frame."""

    def __init__(self) -> None:
        self.last: Odometry | None = None
        self.rejected = 0
        self.new_frames = 0
        self.resets = 0
        self.delta: Vec3 = ZERO3
        self._chain: Odometry | None = None  # the last rejected sample
        self._chain_t0 = 0.0

    def forget(self) -> None:
        self.last, self._chain = None, None

    @staticmethod
    def consistent(prev: Odometry, o: Odometry) -> bool:
        dt = o.t_s - prev.t_s
        if dt < 0.0:
            return False
        pred = tuple(prev.p_ned_m[i] + prev.v_ned_mps[i] * dt for i in range(3))
        tol_p = JUMP_POSITION_M + min(PHYSICAL_ACCEL_MPS2 * dt * dt, PHYSICAL_SPEED_MPS * dt)
        tol_v = JUMP_VELOCITY_MPS + PHYSICAL_ACCEL_MPS2 * dt
        return math.dist(pred, o.p_ned_m) <= tol_p and math.dist(prev.v_ned_mps, o.v_ned_mps) <= tol_v

    def check(self, o: Odometry, now_s: float) -> GateVerdict:
        if not _plausible(o) or o.t_s > now_s + FUTURE_STAMP_S:
            # a sample stamped ahead of the loop's time is a broken or forged stamp
            self.rejected += 1
            return GateVerdict.REJECT
        last = self.last
        if last is None:
            self.last = o
            return GateVerdict.ACCEPT
        if o.reset_counter != last.reset_counter:
            dt = max(0.0, o.t_s - last.t_s)
            pred = tuple(last.p_ned_m[i] + last.v_ned_mps[i] * dt for i in range(3))
            self.delta = (o.p_ned_m[0] - pred[0], o.p_ned_m[1] - pred[1], o.p_ned_m[2] - pred[2])
            self.last, self._chain = o, None
            self.resets += 1
            return GateVerdict.RESET
        if self.consistent(last, o):
            self.last, self._chain = o, None
            return GateVerdict.ACCEPT
        self.rejected += 1
        chain = self._chain
        if chain is None or not self.consistent(chain, o):
            self._chain, self._chain_t0 = o, o.t_s
            return GateVerdict.REJECT
        self._chain = o
        if o.t_s - self._chain_t0 >= JUMP_CONFIRM_S:
            self.delta = (
                o.p_ned_m[0] - last.p_ned_m[0],
                o.p_ned_m[1] - last.p_ned_m[1],
                o.p_ned_m[2] - last.p_ned_m[2],
            )
            self.last, self._chain = o, None
            self.new_frames += 1
            return GateVerdict.NEW_FRAME
        return GateVerdict.REJECT


class ControlCore:
    def __init__(
        self, config: CoreConfig, plan: list[PlanStep], mission: MissionController | None = None
    ) -> None:
        self.cfg = config
        self.plan_steps = plan
        self.mission = mission
        self._mission_cmds: list[MissionCommand] = []
        self._mission_running = False  # a mission plan step is being flown (ACTIVE)
        self._mission_suspended = False  # held on stale odometry; the mission waits in RECOVER
        self._plan_suspended = False  # held on stale odometry in a plan step; the plan waits
        self._fresh_since: float | None = None  # odometry fresh again since (while suspended)
        self.manual_rate_mps = 0.0
        self._last_mission_out: ControllerOutput | None = None
        self.mode = ControlMode.IDLE
        self.reason = "waiting for engage" if not config.auto_engage else "waiting for link and odometry"
        self.hold_p: Vec3 = ZERO3
        self.hold_yaw = 0.0
        self.runner: PlanRunner | None = None
        self._entering_since: float | None = None
        self._last_request_t: dict[Request, float] = {}
        self._last_odom: Odometry | None = None
        self._last_t: float | None = None
        self._engaged = config.auto_engage
        self.gate = OdometryGate()
        self.limited = 0
        self.takeoff_alt_m = 0.0  # what Request.TAKEOFF asks for, metres above the start
        self._takeoff: tuple[int, float] | None = None  # (plan step index, start t_s) of an autopilot climb
        self._takeoff_done = -1  # the plan step whose autopilot climb has finished
        self.governed = 0
        self._reanchor_on_fresh = False  # after a loss: the hold moves to the first fresh pose
        self._armed_seen = False  # armed while streaming: a later disarm is the autopilot's doing
        self._diverging_since: float | None = None
        self._peaks: list[float] = []  # tracking-error peak of each finished window, newest last
        self._window: tuple[float, float] = (math.nan, 0.0)  # (start, peak) of the current one
        self._blind = False  # holding with zero-velocity setpoints (after divergence)
        self._landing = False  # DONE by a land (the plan's or the operator's): the autopilot lands

    # --- helpers ----------------------------------------------------------------------------------

    def _set(self, mode: ControlMode, reason: str) -> bool:
        if mode is self.mode and reason == self.reason:
            return False
        self.mode, self.reason = mode, reason
        return True

    def _due(self, req: Request, t_s: float) -> bool:
        last = self._last_request_t.get(req)
        if last is None or not 0.0 <= t_s - last < self.cfg.request_retry_s:
            self._last_request_t[req] = t_s
            return True
        return False

    @property
    def rejected_odometry(self) -> int:
        return self.gate.rejected

    def _fresh(self, t_s: float, odom: Odometry | None) -> tuple[Odometry | None, bool]:
        """The latest believed odometry if it is fresh, and whether this sample changed the frame."""
        reframed = False
        if odom is not None:
            verdict = self.gate.check(odom, t_s)
            if verdict is GateVerdict.ACCEPT:
                self._last_odom = odom
            elif verdict is GateVerdict.RESET:
                self._last_odom = odom
                self._shift_frame(self.gate.delta)
            elif verdict is GateVerdict.NEW_FRAME:
                self._last_odom = odom
                reframed = True
        last = self._last_odom
        if last is None or t_s - last.t_s > self.cfg.odometry_timeout_s:
            return None, reframed
        return last, reframed

    def _shift_frame(self, delta: Vec3) -> None:
        """The estimator reset by `delta`: the references move with it, so nothing flies the jump."""
        self.hold_p = (self.hold_p[0] + delta[0], self.hold_p[1] + delta[1], self.hold_p[2] + delta[2])
        if self.runner is not None:
            self.runner.shift(delta)

    def _enter_hold(self, reason: str, odom: Odometry | None) -> bool:
        if odom is not None and self.mode is not ControlMode.HOLD:
            self.hold_p = odom.p_ned_m
        return self._set(ControlMode.HOLD, reason)

    def _enter_loss_hold(self, reason: str) -> bool:
        """A hold for lost odometry or link: at the last believed pose, re-anchored on recovery."""
        if self._last_odom is not None and not self._reanchor_on_fresh:
            self.hold_p = self._last_odom.p_ned_m
        self._reanchor_on_fresh = True
        if reason == ODOMETRY_STALE_REASON and self.mode is ControlMode.ACTIVE and not self._mission_running:
            step = self.runner.current_step if self.runner is not None else None
            self._plan_suspended = step is not None and step.action not in ("land", "mission")
            self._fresh_since = None
        return self._set(ControlMode.HOLD, reason)

    def _pd(
        self, t_s: float, odom: Odometry, p_ref: Vec3, v_ref: Vec3, yaw: float, why: str, a_ref: Vec3 = ZERO3
    ) -> Setpoint:
        c = self.cfg
        e_p = (p_ref[0] - odom.p_ned_m[0], p_ref[1] - odom.p_ned_m[1], p_ref[2] - odom.p_ned_m[2])
        q = quat_from_yaw(yaw)
        if c.setpoint_kind is SetpointKind.POSITION:
            # The autopilot's own position controller closes the loop on the reference, with the
            # reference's velocity and acceleration as feed-forward (ArduCopter GUIDED pos+vel+accel).
            return Setpoint(t_s, SetpointKind.POSITION, a_ref, v_ref, p_ref, yaw, q, why)
        if c.setpoint_kind is SetpointKind.VELOCITY:
            v = (
                v_ref[0] + c.kp_vel_mode * e_p[0],
                v_ref[1] + c.kp_vel_mode * e_p[1],
                v_ref[2] + c.kp_vel_mode * e_p[2],
            )
            return Setpoint(t_s, SetpointKind.VELOCITY, ZERO3, v, p_ref, yaw, q, why)
        e_v = (v_ref[0] - odom.v_ned_mps[0], v_ref[1] - odom.v_ned_mps[1], v_ref[2] - odom.v_ned_mps[2])
        # a = a_ref + kp (p_ref - p) + kd (v_ref - v)
        a = tuple(a_ref[i] + c.kp_pos * e_p[i] + c.kd_vel * e_v[i] for i in range(3))
        return Setpoint(t_s, SetpointKind.ACCELERATION, a, v_ref, p_ref, yaw, q, why)  # type: ignore[arg-type]

    @staticmethod
    def _blind_hold(t_s: float, p: Vec3, yaw: float, why: str) -> Setpoint:
        # Without fresh odometry we cannot damp ourselves: ask for zero velocity, the autopilot damps.
        return Setpoint(t_s, SetpointKind.VELOCITY, ZERO3, ZERO3, p, yaw, None, why)

    # --- the step ---------------------------------------------------------------------------------

    def step(
        self,
        t_s: float,
        odom: Odometry | None,
        vehicle: VehicleStatus | None,
        link_ok: bool,
        command: OperatorCommand | None = None,
        world: MissionWorld | None = None,
    ) -> StepResult:
        dt = 0.0 if self._last_t is None else max(0.0, min(0.1, t_s - self._last_t))
        self._last_t = t_s
        fresh, reframed = self._fresh(t_s, odom)
        changed = False
        requests: list[Request] = []
        offboard = vehicle is not None and _is_offboard_mode(vehicle)
        armed = vehicle is not None and vehicle.armed

        if command is not None:
            changed |= self._on_command(command, fresh, requests)

        streaming = self.mode in (ControlMode.ENTERING, ControlMode.ACTIVE, ControlMode.DONE)
        if reframed and fresh is not None and self.mode is not ControlMode.IDLE:
            # The estimate jumped and stayed there: a new frame. Hold where it now says we are.
            jump = math.dist(self.gate.delta, ZERO3)
            self.hold_p, self._reanchor_on_fresh = fresh.p_ned_m, False
            changed |= self._set(ControlMode.HOLD, f"odometry jumped {jump:.2f} m: holding in the new frame")
        if self.mode is not ControlMode.IDLE and link_ok and vehicle is not None:
            if armed:
                self._armed_seen = True
            elif self._armed_seen:
                changed |= self._on_disarmed(t_s)
        # A loss is watched while streaming, and in a hold not already waiting out an earlier one
        watch_loss = streaming or (self.mode is ControlMode.HOLD and not self._reanchor_on_fresh)
        if watch_loss and not link_ok:
            changed |= self._enter_loss_hold("autopilot link lost")
        elif watch_loss and fresh is None:
            changed |= self._enter_loss_hold(ODOMETRY_STALE_REASON)
        elif self.mode is ControlMode.ACTIVE and not offboard:
            mode = vehicle.mode if vehicle is not None else "unknown"
            changed |= self._enter_hold(f"autopilot left offboard (now {mode})", fresh)
        if self.mode is ControlMode.HOLD and fresh is not None and link_ok:
            landed = vehicle is not None and vehicle.landed_state == MAV_LANDED_STATE_ON_GROUND
            if self._reanchor_on_fresh or not offboard or landed:
                # Back from a loss, flown by the autopilot itself, or on the ground: the hold is
                # where the vehicle is, so nothing moves when setpoints are followed again.
                self.hold_p = fresh.p_ned_m
                self._reanchor_on_fresh = False
        if (
            fresh is not None
            and offboard
            and self.mode in (ControlMode.ACTIVE, ControlMode.HOLD, ControlMode.DONE)
        ):
            changed |= self._monitor_divergence(t_s, fresh)

        if self.mode is ControlMode.IDLE and self._engaged and link_ok and fresh is not None:
            changed |= self._start_entering(t_s, fresh)

        if self.mode is ControlMode.ENTERING and fresh is not None:
            assert self._entering_since is not None
            if t_s < self._entering_since:  # the autopilot clock stepped back: start the count again
                self._entering_since = t_s
            if offboard and armed:
                if self.runner is None:
                    self.runner = PlanRunner(self.plan_steps, self.hold_p, self.cfg.ref_accel_mps2)
                else:
                    self.runner.restart_from(self.hold_p)
                changed |= self._set(ControlMode.ACTIVE, "offboard active, plan running")
            else:
                if not armed and self._due(Request.ARM, t_s):
                    requests.append(Request.ARM)
                if (
                    t_s - self._entering_since >= self.cfg.offboard_entry_s
                    and not offboard
                    and self._due(Request.OFFBOARD, t_s)
                ):
                    requests.append(Request.OFFBOARD)

        sp: Setpoint | None = None
        mission_out: ControllerOutput | None = None
        if self._mission_running and self.mode is not ControlMode.ACTIVE and self.mission is not None:
            if link_ok and self._may_suspend_mission():
                # Stale odometry is transient (a starved machine, a short estimator gap): the
                # mission backs off into RECOVER and the core resumes it once odometry is back.
                if not self._mission_suspended:
                    self.mission.suspend(t_s, self.reason)
                    self._mission_suspended, self._fresh_since = True, None
                    changed = True
                changed |= self._resume_mission(t_s, fresh, link_ok, offboard and armed)
            else:
                # Left ACTIVE mid-mission otherwise (link, operator, divergence; the link lost
                # while waiting out stale odometry): the mission aborts,
                # so a resume starts from ACQUIRE at the standoff, never half-way into an approach.
                self.mission.abort(t_s, self.reason, link_ok, fresh is not None)
                self._mission_running = self._mission_suspended = False
                changed = True
        elif self._plan_may_resume(link_ok):
            # The same transient loss in a plan step (a takeoff, a move): once odometry is back the
            # step restarts from where the vehicle is and flies on to its own goal.
            changed |= self._resume_plan(t_s, fresh, link_ok, offboard and armed)
        else:
            self._plan_suspended = False
        climbing = False  # the autopilot flies its own takeoff: no setpoint may interrupt it
        if self.mode is ControlMode.ACTIVE and fresh is not None and self.cfg.takeoff_by_autopilot:
            climbing, failed = self._autopilot_takeoff(t_s, fresh, vehicle, requests)
            if failed:
                changed |= self._enter_hold(failed, fresh)
        if self.mode is ControlMode.ACTIVE and fresh is not None and not climbing:
            assert self.runner is not None
            ref = self.runner.update(t_s, fresh.p_ned_m, dt)
            if ref.mission and self.mission is None:
                ref = replace(
                    ref,
                    mission=False,
                    failed="plan has a mission step but no mission controller (perception off)",
                )
            if ref.mission:
                sp, mission_out = self._mission_step(t_s, fresh, link_ok, world)
                if mission_out is not None and mission_out.mission.land:
                    # The mission gave up after its last retry, backed off: the autopilot lands.
                    self._mission_running = False
                    requests.append(Request.LAND_MODE)
                    self.hold_p, self._landing = fresh.p_ned_m, True
                    self.hold_yaw = yaw_from_quat(fresh.q_wxyz)
                    changed |= self._set(ControlMode.DONE, f"mission gave up: {mission_out.mission.reason}")
            elif ref.failed:
                changed |= self._enter_hold(ref.failed, fresh)
            elif ref.land:
                requests.append(Request.LAND_MODE)
                self.hold_p = ref.p_ned_m
                self._landing = True
                changed |= self._set(ControlMode.DONE, "plan finished with land")
            elif ref.finished:
                self.hold_p = ref.p_ned_m
                changed |= self._set(ControlMode.DONE, "plan finished, holding")
            else:
                sp = self._pd(
                    t_s, fresh, ref.p_ned_m, ref.v_ned_mps, self.hold_yaw, ref.step_name, ref.a_ned_mps2
                )
        if (
            sp is None
            and not climbing
            and not self._autopilot_landing(vehicle)
            and self.mode
            in (
                ControlMode.ENTERING,
                ControlMode.ACTIVE,
                ControlMode.DONE,
                ControlMode.HOLD,
            )
        ):
            if fresh is not None and not (self._blind and self.mode is ControlMode.HOLD):
                sp = self._pd(t_s, fresh, self.hold_p, ZERO3, self.hold_yaw, self.mode.value)
            else:
                why = "odometry stale" if fresh is None else "divergence hold"
                sp = self._blind_hold(t_s, self.hold_p, self.hold_yaw, why)

        note = ""
        if sp is not None:
            sp, note = enforce(sp, self.cfg.limits, self.hold_p)
            if fresh is not None and sp.kind is SetpointKind.ACCELERATION:
                a = govern_speed(sp.a_ned_mps2, fresh.v_ned_mps, self.cfg.limits)
                if a != sp.a_ned_mps2:
                    sp = replace(sp, a_ned_mps2=a)
                    self.governed += 1
                    if math.dist(fresh.v_ned_mps, ZERO3) > self.cfg.limits.max_velocity_mps:
                        # braking back under the limit is worth a line; easing into it is not
                        note = f"{note}, speed above limit: braking" if note else "speed above limit: braking"
            if note:
                self.limited += 1
        runner = self.runner
        state = ControlState(
            t_s=t_s,
            mode=self.mode,
            reason=self.reason,
            step_index=runner.index if runner else -1,
            step_name=runner.steps[runner.index].name if runner and runner.index < len(runner.steps) else "",
            hold_p_ned_m=self.hold_p,
        )
        return StepResult(sp, tuple(requests), state, changed, note, mission_out)

    def _on_disarmed(self, t_s: float) -> bool:
        """The autopilot disarmed while we streamed (pilot kill switch, ground station, its own
        landing or failsafe): stop streaming, and arm again only when an operator engages."""
        was = self.mode
        self._armed_seen = False
        self._engaged = False
        self._blind = False
        self._diverging_since = None
        why = "landed and disarmed" if was is ControlMode.DONE else f"autopilot disarmed (was {was.value})"
        return self._set(ControlMode.IDLE, why)

    def _monitor_divergence(self, t_s: float, fresh: Odometry) -> bool:
        """Speed or tracking error past its bound for DIVERGE_PERSIST_S holds (blind: zero velocity)."""
        lim = self.cfg.limits
        speed = math.dist(fresh.v_ned_mps, ZERO3)
        speed_bound = DIVERGE_SPEED_FACTOR * lim.max_velocity_mps + DIVERGE_SPEED_MARGIN_MPS
        why, trend = "", False
        if speed > speed_bound:
            why = f"speed {speed:.2f} m/s above {speed_bound:.2f}"
        elif not self._mission_running and not self._blind and not self._autopilot_climbing():
            ref = (
                self.runner.ref_p
                if self.runner is not None and self.mode is ControlMode.ACTIVE
                else self.hold_p
            )
            err = math.dist(ref, fresh.p_ned_m)
            if err > DIVERGE_ERROR_M:
                why = f"tracking error {err:.2f} m above {DIVERGE_ERROR_M:.2f}"
            elif self._error_growing(t_s, err):
                why, trend = "tracking error growing window after window", True
        if not why:
            self._diverging_since = None
            return False
        if self._diverging_since is None:
            self._diverging_since = t_s
        if self._blind or not (trend or t_s - self._diverging_since >= DIVERGE_PERSIST_S):
            return False  # a trend needs no further wait; a bound must persist
        self._blind = True
        self.hold_p = fresh.p_ned_m
        self._reanchor_on_fresh = False
        return self._set(ControlMode.HOLD, f"divergence: {why}; autopilot damps")

    def _error_growing(self, t_s: float, err: float) -> bool:
        """Peaks of the tracking error per DIVERGE_WINDOW_S growing window after window (the
        window in progress counts as soon as its peak so far has grown enough)."""
        t0, peak = self._window
        if not t0 <= t_s < t0 + 10 * DIVERGE_WINDOW_S:  # first sample, or time stepped: start over
            self._window, self._peaks = (t_s, err), []
            return False
        if t_s - t0 < DIVERGE_WINDOW_S:
            peak = max(peak, err)
            self._window = (t0, peak)
        else:
            self._peaks = [*self._peaks[-DIVERGE_GROWTH_WINDOWS + 2 :], peak]
            self._window = (t_s, peak := err)
        p = [*self._peaks, peak]
        return (
            len(p) == DIVERGE_GROWTH_WINDOWS
            and p[-1] > DIVERGE_GROWTH_FLOOR_M
            and all(b > DIVERGE_GROWTH * a for a, b in itertools.pairwise(p))
        )

    def _mission_step(
        self, t_s: float, fresh: Odometry, link_ok: bool, world: MissionWorld | None
    ) -> tuple[Setpoint, ControllerOutput | None]:
        """One tick of a mission plan step: a mission solve at mission_control.rate_hz, and the last
        command again in between (the vehicle's acceleration lag needs no more; the loop keeps its
        time for the rest). The mission runs on the data's time (the odometry stamp), like the
        tracker and the sensor frames it combines: the link clock's estimate can lead it when the
        autopilot runs slower than real time."""
        assert self.mission is not None and self.runner is not None
        if not self._mission_running:
            self._mission_running = True
            self._last_mission_out = None
            self.mission.start(fresh)
            self._mission_cmds.insert(0, MissionCommand(MissionCommandKind.ENGAGE, source="plan"))
        last = self._last_mission_out
        period_s = 1.0 / self.mission.cfg.rate_hz
        if (
            last is not None
            and not self._mission_cmds
            and 0.0 <= fresh.t_s - last.setpoint.t_s < period_s * 0.999
        ):
            return replace(last.setpoint, t_s=t_s), None
        w = world or MissionWorld(None, 0.0, math.nan)
        cmds, self._mission_cmds = self._mission_cmds, []
        out = self.mission.step(
            fresh.t_s,
            fresh,
            w.target,
            w.arm_angle_rad,
            w.contact_force_n,
            link_ok,
            cmds,
            self.manual_rate_mps,
        )
        self._last_mission_out = out
        if out.mission.state is MissionState.DONE:
            self._mission_running = False
            self.runner.finish_mission_step(fresh.p_ned_m)
            self.hold_p = fresh.p_ned_m
            self.hold_yaw = yaw_from_quat(fresh.q_wxyz)
        return out.setpoint, out

    def _may_suspend_mission(self) -> bool:
        """Only a loss hold for stale odometry, in a mission attempt (or its recovery), waits to
        resume; any other hold, or one whose reason changed (operator, link), is final."""
        if self.cfg.resume_after_loss_s <= 0.0 or self.mode is not ControlMode.HOLD:
            return False
        if self.reason != ODOMETRY_STALE_REASON:
            return False
        assert self.mission is not None
        return self._mission_suspended or self.mission.core.state in RESUMABLE_MISSION_STATES

    def _back_for(self, t_s: float, fresh: Odometry | None, link_ok: bool, flying: bool) -> float | None:
        """How long odometry has been fresh again, once that is resume_after_loss_s with the vehicle
        still flying offboard (else None, and a gap starts the count again)."""
        if fresh is None or not link_ok or not flying or self._reanchor_on_fresh:
            self._fresh_since = None
            return None
        if self._fresh_since is None:
            self._fresh_since = t_s
        back_s = t_s - self._fresh_since
        if back_s < self.cfg.resume_after_loss_s:
            return None
        self._fresh_since = None
        return back_s

    def _resume_mission(self, t_s: float, fresh: Odometry | None, link_ok: bool, flying: bool) -> bool:
        back_s = self._back_for(t_s, fresh, link_ok, flying)
        if back_s is None:
            return False
        assert self.mission is not None
        self._mission_suspended = False
        state = self.mission.core.state.value
        return self._set(ControlMode.ACTIVE, f"odometry back for {back_s:.1f} s: mission resumes ({state})")

    def _plan_may_resume(self, link_ok: bool) -> bool:
        """A loss hold for stale odometry taken in a plan step (not the mission's, not land) waits to
        resume; the link lost while waiting, or any other reason for the hold, makes it final."""
        if self.cfg.resume_after_loss_s <= 0.0 or self.mode is not ControlMode.HOLD or self._mission_running:
            return False
        if not self._plan_suspended or self.reason != ODOMETRY_STALE_REASON or self.runner is None:
            return False
        if not link_ok:
            self._plan_suspended = False
            return False
        return True

    def _resume_plan(self, t_s: float, fresh: Odometry | None, link_ok: bool, flying: bool) -> bool:
        back_s = self._back_for(t_s, fresh, link_ok, flying)
        if back_s is None or fresh is None:
            return False
        assert self.runner is not None
        self._plan_suspended = False
        self.runner.restart_from(fresh.p_ned_m)
        step = self.runner.steps[self.runner.index].name
        return self._set(ControlMode.ACTIVE, f"odometry back for {back_s:.1f} s: plan resumes ({step})")

    def _autopilot_landing(self, vehicle: VehicleStatus | None) -> bool:
        """DONE by a land that the autopilot has taken (it left offboard), or that is over (on the
        ground, or disarmed): nothing to steer. A hold towards the last hover point would only pull
        against its descent, and on the ground be clamped by the limit gate tick after tick. Until
        the autopilot takes the land, the hold streams on (offboard must not lose its setpoints)."""
        if not (self._landing and self.mode is ControlMode.DONE and vehicle is not None):
            return False
        return (
            not _is_offboard_mode(vehicle)
            or not vehicle.armed
            or vehicle.landed_state == MAV_LANDED_STATE_ON_GROUND
        )

    def _autopilot_climbing(self) -> bool:
        """The autopilot flies its own takeoff: the plan reference waits on the ground meanwhile."""
        return self._takeoff is not None and self.mode is ControlMode.ACTIVE

    def _autopilot_takeoff(
        self, t_s: float, odom: Odometry, vehicle: VehicleStatus | None, requests: list[Request]
    ) -> tuple[bool, str]:
        """A takeoff step begun on the ground, flown by the autopilot: ask for its takeoff (again every
        request_retry_s until the vehicle rises), stream nothing while it climbs, and hand the plan
        back to setpoints at the step's goal once within tolerance. Returns (climbing, failure)."""
        runner = self.runner
        assert runner is not None
        i = runner.index
        step = runner.steps[i] if i < len(runner.steps) else None
        if step is None or step.action != "takeoff" or i == self._takeoff_done:
            self._takeoff = None
            return False, ""
        if self._takeoff is None or self._takeoff[0] != i:
            if vehicle is None or vehicle.landed_state == LANDED_STATE_IN_AIR:
                return False, ""  # already flying: setpoints fly the step
            self._takeoff = (i, t_s)
            self._last_request_t.pop(Request.TAKEOFF, None)
        start_z = runner.ref_p[2]
        climbed = start_z - odom.p_ned_m[2]
        # Done at the step's altitude, or when the autopilot says its takeoff is over (in the air,
        # no longer taking off) and it stopped short: setpoints fly the rest to the goal.
        finished = vehicle is not None and vehicle.landed_state == LANDED_STATE_IN_AIR
        if climbed >= step.altitude_m - step.tolerance_m or (finished and climbed > TAKEOFF_LEFT_GROUND_M):
            runner.reach_goal(self._takeoff[1])
            self._takeoff, self._takeoff_done = None, i
            return False, ""
        if t_s - self._takeoff[1] > step.timeout_s:
            self._takeoff = None
            return False, f"{step.name}: the autopilot's takeoff did not climb within {step.timeout_s:g}s"
        if climbed < TAKEOFF_LEFT_GROUND_M and self._due(Request.TAKEOFF, t_s):
            self.takeoff_alt_m = step.altitude_m
            requests.append(Request.TAKEOFF)
        return True, ""

    def _start_entering(self, t_s: float, odom: Odometry) -> bool:
        self._takeoff, self._takeoff_done = None, -1  # a takeoff step starts over from here
        self._landing = False
        self._blind = False
        self._diverging_since = None
        self._reanchor_on_fresh = False
        self.hold_p = odom.p_ned_m
        self.hold_yaw = yaw_from_quat(odom.q_wxyz)
        self._entering_since = t_s
        self._last_request_t.clear()
        return self._set(ControlMode.ENTERING, "streaming setpoints before offboard")

    def _mission_command(self, cmd: OperatorCommand) -> MissionCommand | None:
        """The mission's reading of an operator command (None: not a mission command)."""
        K, MK = OperatorCommandKind, MissionCommandKind
        x = cmd.extra
        if cmd.kind is K.SELECT_TARGET:
            return MissionCommand(
                MK.SELECT_TARGET, track_id=int(x.get("target_index", -1)), source=cmd.source
            )
        if cmd.kind is K.SET_STANDOFF:
            return MissionCommand(
                MK.SET_STANDOFF, standoff_m=float(x.get("standoff_m", math.nan)), source=cmd.source
            )
        if cmd.kind is K.MANUAL_DISTANCE:
            on = bool(x.get("manual", 0.0))
            rate = float(x.get("distance_rate_mps", 0.0))
            self.manual_rate_mps = rate if on and math.isfinite(rate) else 0.0
            return MissionCommand(MK.MANUAL_DISTANCE_ON if on else MK.MANUAL_DISTANCE_OFF, source=cmd.source)
        return None

    def _on_command(self, cmd: OperatorCommand, fresh: Odometry | None, requests: list[Request]) -> bool:
        mc = self._mission_command(cmd)
        if mc is not None:
            if self.mission is None:
                return self._set(self.mode, f"{cmd.kind} refused: no mission controller (perception off)")
            self._mission_cmds.append(mc)
            return False
        if self._mission_running and self.mode is ControlMode.ACTIVE:
            # While a mission step flies, engage and abort are the mission's: ABORT backs the tip
            # off to the standoff and hovers (the core stays in offboard), ENGAGE starts a new run.
            if cmd.kind is OperatorCommandKind.HOLD and not cmd.extra.get("autopilot_hold"):
                self._mission_cmds.append(MissionCommand(MissionCommandKind.ABORT, source=cmd.source))
                return False
            if cmd.kind is OperatorCommandKind.ENGAGE:
                self._mission_cmds.append(MissionCommand(MissionCommandKind.ENGAGE, source=cmd.source))
                return False
        if cmd.kind is OperatorCommandKind.ENGAGE:
            self._engaged = True
            if self.mode in (ControlMode.HOLD, ControlMode.IDLE, ControlMode.DONE):
                if fresh is None:
                    return self._set(self.mode, "engage refused: no fresh odometry")
                was_hold = self.mode is ControlMode.HOLD
                hold_p = self.hold_p
                changed = self._start_entering(self._last_t or fresh.t_s, fresh)
                if was_hold:
                    self.hold_p = hold_p  # resume from where we were holding, not from the drifted pose
                return changed
            return False
        if cmd.kind is OperatorCommandKind.HOLD:
            changed = self._enter_hold(f"operator hold ({cmd.source})", fresh)
            requests.append(Request.HOLD_MODE) if cmd.extra.get("autopilot_hold") else None
            return changed
        if cmd.kind is OperatorCommandKind.MOVE:
            off = cmd.offset_ned_m
            if not is_finite_vec(off) or math.dist(off, ZERO3) > self.cfg.max_offset_m:
                return self._set(self.mode, f"move refused: offset {off} beyond {self.cfg.max_offset_m} m")
            self.hold_p = (self.hold_p[0] + off[0], self.hold_p[1] + off[1], self.hold_p[2] + off[2])
            if self.runner is not None:
                self.runner.shift(off)
            return True
        if cmd.kind is OperatorCommandKind.LAND:
            requests.append(Request.LAND_MODE)
            self._landing = True
            return self._set(ControlMode.DONE, f"operator land ({cmd.source})")
        return False


def _is_offboard_mode(v: VehicleStatus) -> bool:
    return v.mode in ("OFFBOARD", "GUIDED")


ODOMETRY_STALE_REASON = "odometry stale"
RESUMABLE_MISSION_STATES = RETRY_STATES | {MissionState.RECOVER}
LANDED_STATE_IN_AIR = 2  # VehicleStatus.landed_state (MAV_LANDED_STATE_IN_AIR)
TAKEOFF_LEFT_GROUND_M = 0.1  # risen this far: the autopilot's takeoff is under way, stop asking
MAV_LANDED_STATE_ON_GROUND = 1


def govern_speed(a: Vec3, v: Vec3, limits: Limits) -> Vec3:
    """`a` with its component along the velocity capped so that speed relaxes toward (never past)
    max_velocity at SPEED_GOVERNOR_TAU_S: above the limit the along-track part brakes. The result
    stays within max_accel (the braking term is clamped with the rest)."""
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if speed < 1e-3:
        return a
    u = (v[0] / speed, v[1] / speed, v[2] / speed)
    along = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
    allowed = (limits.max_velocity_mps - speed) / SPEED_GOVERNOR_TAU_S
    if along <= allowed:
        return a
    d = allowed - along
    out = (a[0] + d * u[0], a[1] + d * u[1], a[2] + d * u[2])
    return clamp_norm(out, limits.max_accel_mps2)


MAX_PLAUSIBLE_POSITION_M = 1e5  # farther than this from the origin is a broken estimate
MAX_PLAUSIBLE_SPEED_MPS = 1e3


def _plausible(o: Odometry) -> bool:
    if not (
        is_finite_vec(o.p_ned_m)
        and is_finite_vec(o.v_ned_mps)
        and is_finite_vec(o.q_wxyz)
        and is_finite_vec(o.w_frd_radps)
        and math.isfinite(o.t_s)
    ):
        return False
    if max(abs(c) for c in o.p_ned_m) > MAX_PLAUSIBLE_POSITION_M:
        return False
    if max(abs(c) for c in o.v_ned_mps) > MAX_PLAUSIBLE_SPEED_MPS:
        return False
    n = math.sqrt(sum(c * c for c in o.q_wxyz))
    return abs(n - 1.0) < 0.1
