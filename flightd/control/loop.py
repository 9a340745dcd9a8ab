"""The control-loop task: steps the core on every odometry sample (200 Hz), or when odometry is
late, and moves its outputs onto the link.

Subscribes: odometry (Odometry), vehicle_status (VehicleStatus), operator_commands (queue).
Publishes: setpoint (Setpoint), control_state (ControlState), frame_latency (FrameTrace: a camera
frame's trace completed by the first setpoint sent after the tracker's estimate had it).
Requests to the autopilot (arm, offboard, hold, land, takeoff) run as background tasks, one per kind at a
time, so the loop never waits on the radio.
"""

from __future__ import annotations

import asyncio
import collections
import collections.abc
import math
import statistics
import time
from dataclasses import replace
from typing import Any, Protocol

from flightd.bus import Bus
from flightd.clock import Clock
from flightd.control.core import ControlCore, MissionWorld, Request
from flightd.latency import LatencyStats
from flightd.log import get_logger
from flightd.msgs import (
    ContactSensor,
    ControlState,
    FrameTrace,
    MissionStatus,
    Odometry,
    OperatorCommand,
    OperatorCommandKind,
    ServoState,
    Setpoint,
    VehicleStatus,
    WallPlane,
)
from flightd.priority import raise_thread_priority
from flightd.tracking.core import TrackEstimate

log = get_logger("flightd.control")

STATE_PUBLISH_PERIOD_S = 0.1
LIMITED_LOG_PERIOD_S = 1.0  # "setpoint limited" at most this often
MISSION_LOG_PERIOD_S = 0.5  # the "mission" log line: what the mission sees and commands  # control_state at 10 Hz besides every change
STAMP_TRUST_S = 2.0  # odometry stamped further than this from the link clock is not the loop's time
SHUTDOWN_HOLD_S = 0.3  # hold setpoints streamed before the autopilot is asked to hold
SHUTDOWN_COMMAND_TIMEOUT_S = 2.0  # the hold-mode request on shutdown, all attempts
SHUTDOWN_COMMAND_RETRIES = 2
LATE_STEP_S = 0.25  # a wall-clock gap between steps this long is logged
STEP_GAP_WINDOW = 4096  # control steps whose wall-clock gaps status() reports (~20 s at 200 Hz)


class AutopilotLink(Protocol):
    connected: bool

    def send_setpoint(self, sp: Setpoint) -> None: ...

    async def set_servo(self, angle_rad: float) -> bool: ...

    async def command(self, msg: Any, *, retries: int = ..., timeout_s: float = ...) -> int: ...

    @property
    def flavour(self) -> Any: ...


class ControlTask:
    INPUTS = (Odometry, VehicleStatus, OperatorCommand)
    OUTPUTS = (Setpoint, ControlState, FrameTrace)

    def __init__(
        self,
        core: ControlCore,
        link: AutopilotLink,
        bus: Bus,
        clock: Clock,
        *,
        setpoint_rate_hz: float,
        odometry_timeout_s: float,
        servo_angle_rad: float | None,
    ) -> None:
        self.core = core
        self.link = link
        self.clock = clock
        self.odometry = bus.topic("odometry", Odometry)
        self.vehicle = bus.topic("vehicle_status", VehicleStatus)
        self.commands = bus.queue("operator_commands")
        self.t_setpoint = bus.topic("setpoint", Setpoint)
        self.t_state = bus.topic("control_state", ControlState)
        # The mission's inputs (latest values) and outputs.
        self.target = bus.topic("target_estimate", TrackEstimate)
        self.servo = bus.topic("servo_state", ServoState)
        self.contact = bus.topic("contact", ContactSensor)
        self._planes = bus.topic("wall_plane", WallPlane).subscribe()
        self.t_mission = bus.topic("mission_status", MissionStatus)
        self.tracker_commands = bus.queue("tracker_commands")
        self._last_mission_t = -math.inf
        self._last_mission_state = ""
        self._last_mission_log_t = -math.inf
        self._last_limited_log_t = -math.inf
        self._limited_since_log = 0
        self.contact_timeout_s = 0.5  # an older force reading counts as unknown
        self.setpoint_period_s = 1.0 / setpoint_rate_hz
        self.odometry_timeout_s = odometry_timeout_s
        self.servo_angle_rad = servo_angle_rad
        self._last_sent_t = -math.inf
        self._last_state_t = -math.inf
        self._inflight: dict[Request, asyncio.Task[None]] = {}
        self._servo_sent_for_connection = False
        self._servo_task: asyncio.Task[bool] | None = None
        self.steps = 0
        self.sent = 0
        # Wall-clock gaps between steps (the last STEP_GAP_WINDOW): what a busy process costs the loop
        self.step_gaps_s: collections.deque[float] = collections.deque(maxlen=STEP_GAP_WINDOW)
        self._last_step_mono = math.nan
        self._rate_window: tuple[float, int] = (math.nan, 0)
        self.loop_rate_hz = 0.0
        self._last_step_index = -1
        # Latency trace: frames the tracker's latest estimate includes, completed by the next setpoint.
        self._traces = bus.topic("frame_trace", FrameTrace).subscribe()
        self._pending_traces: list[FrameTrace] = []
        self.t_latency = bus.topic("frame_latency", FrameTrace)
        self.latency = LatencyStats()

    async def run(self) -> None:
        raise_thread_priority()  # the event loop's thread: the links, the tracker and this loop
        sub = self.odometry.subscribe()
        while True:
            odom: Odometry | None
            try:
                async with asyncio.timeout(self.odometry_wait_s()):
                    odom = await sub.next()
            except TimeoutError:
                # A busy machine may have kept this process off the CPU past the timeout while the
                # samples waited in the socket: let the pending reads run (two loop passes: one
                # to poll the socket, one to run its callbacks) before calling odometry stale.
                await asyncio.sleep(0)
                await asyncio.sleep(0)
                odom = sub.poll()
            self.step_once(odom)

    def step_timeout_s(self) -> float:
        """Autopilot seconds without odometry before the loop steps without it."""
        return min(self.odometry_timeout_s, self.setpoint_period_s)

    def odometry_wait_s(self) -> float:
        """How long (wall clock) to wait for a sample before stepping without one: a setpoint
        period of autopilot time (a SITL at 20x shortens it by 20), so staleness is found within
        one period of the odometry timeout. Waiting the whole timeout could step just before it
        ran out and find staleness only one more timeout later (a hold 0.4 s after the last
        sample instead of 0.2 s, seen against the ArduCopter SITL)."""
        rate = max(getattr(self.clock, "rate", 1.0), 1e-3)
        return self.step_timeout_s() / rate

    def step_once(self, odom: Odometry | None) -> None:
        # A fresh sample's own stamp is the time (the autopilot's clock, exactly); the link clock's
        # estimate is used only when none came, and can run ahead when the autopilot slows down
        # (a SITL below real time), which would make streaming odometry look stale.
        now_s = self.clock.now_s()
        t_s = odom.t_s if odom is not None and math.isfinite(odom.t_s) else now_s
        if abs(t_s - now_s) > STAMP_TRUST_S * max(getattr(self.clock, "rate", 1.0), 1.0):
            # A stamp this far from the clock is broken (or forged): it must not be the loop's
            # time, or one sample stamped 1e6 s ahead would end every timed plan step. The core
            # still sees the sample, and its odometry gate rejects and counts it.
            t_s = now_s
        self._measure_rate(t_s)
        cmd = self.commands.get_nowait()
        world = self._mission_world(t_s)
        if (trace := self._traces.poll()) is not None:  # one sequence compare when none is new
            self._pending_traces.append(trace)
        by_ap = bool(getattr(self.link.flavour, "takeoff_by_command", False))
        if self.core.cfg.takeoff_by_autopilot is not by_ap:  # known once the autopilot is heard
            self.core.cfg = replace(self.core.cfg, takeoff_by_autopilot=by_ap)
        res = self.core.step(t_s, odom, self.vehicle.latest(), self.link.connected, cmd, world)
        computed_t_s = self.clock.now_s() if self._pending_traces else math.nan
        if res.mission is not None:
            self._publish_mission(t_s, res.mission)
        self.steps += 1
        mono = time.monotonic()
        if math.isfinite(self._last_step_mono):
            gap_s = mono - self._last_step_mono
            self.step_gaps_s.append(gap_s)
            if gap_s > LATE_STEP_S:  # the loop's own thread was held (the process off the CPU, the GIL)
                log.warning("control step late", gap_s=round(gap_s, 3), steps=self.steps)
        self._last_step_mono = mono
        if res.changed:
            log.info(
                "control state",
                mode=str(res.state.mode),
                reason=res.state.reason,
                t_s=round(t_s, 4),
                step=res.state.step_name or None,
            )
        if res.note:
            # At most one line a second (with the count): a limit that binds every tick would
            # otherwise spend the loop's time writing logs.
            self._limited_since_log += 1
            if _elapsed(t_s, self._last_limited_log_t) >= LIMITED_LOG_PERIOD_S:
                log.warning("setpoint limited", note=res.note, count=self._limited_since_log)
                self._last_limited_log_t = t_s
                self._limited_since_log = 0
        if res.state.step_index != self._last_step_index and self.core.runner is not None:
            self._last_step_index = res.state.step_index
            log.info(
                "plan step",
                index=res.state.step_index,
                name=res.state.step_name or "done",
                t_s=round(t_s, 4),
                ref_p_ned_m=[round(c, 4) for c in self.core.runner.ref_p],
            )
        if res.changed or _elapsed(t_s, self._last_state_t) >= STATE_PUBLISH_PERIOD_S:
            self._last_state_t = t_s
            st = res.state
            self.t_state.publish(
                ControlState(
                    st.t_s,
                    st.mode,
                    st.reason,
                    st.step_index,
                    st.step_name,
                    st.hold_p_ned_m,
                    self.loop_rate_hz,
                )
            )
        if res.setpoint is not None and (
            res.changed or _elapsed(t_s, self._last_sent_t) >= self.setpoint_period_s * 0.999
        ):
            self._last_sent_t = t_s
            self.link.send_setpoint(res.setpoint)
            if self._pending_traces:
                self._complete_traces(computed_t_s)
            self.t_setpoint.publish(res.setpoint)
            self.sent += 1
        for req in res.requests:
            self._request(req)
        self._servo_keepalive()

    def _complete_traces(self, computed_t_s: float) -> None:
        # A step that sent nothing leaves its traces to the next one that sends: that setpoint is
        # the first from the estimate (the latest estimate still has the frame's detections in it).
        sent_t_s = self.clock.now_s()
        for tr in self._pending_traces:
            done = replace(tr, control_t_s=computed_t_s, sent_t_s=sent_t_s)
            self.latency.add(done)
            self.t_latency.publish(done)
        self._pending_traces.clear()

    def _mission_world(self, t_s: float) -> MissionWorld | None:
        mission = self.core.mission
        if mission is None:
            return None
        servo = self.servo.latest()
        arm = servo.angle_rad if servo is not None else (self.servo_angle_rad or 0.0)
        while (plane := self._planes.poll()) is not None:
            mission.on_plane(plane, arm)
        c = self.contact.latest()
        force = c.force_n if c is not None and 0.0 <= t_s - c.t_s <= self.contact_timeout_s else math.nan
        return MissionWorld(self.target.latest(), arm, force)

    def _publish_mission(self, t_s: float, out: Any) -> None:
        mo = out.mission
        for e in mo.events:
            log.info(
                "mission state",
                from_state=str(e.from_state),
                state=str(e.to_state),
                reason=e.reason,
                attempt=e.attempt,
                t_s=round(e.t_s, 4),
                wall_distance_m=_round(out.wall_distance_m),
                align_error_m=_round(out.align_error_m),
            )
        for note in mo.notes:
            log.warning("mission command refused", note=note)
        if mo.select_track_id is not None:
            self.tracker_commands.put(mo.select_track_id)  # the operator's choice
        if out.lock_track_id is not None:
            self.tracker_commands.put(out.lock_track_id)  # the mission's lock (-1: release)
        if _elapsed(t_s, self._last_mission_log_t) >= MISSION_LOG_PERIOD_S:
            self._last_mission_log_t = t_s
            mission = self.core.mission
            n = mission.plane.n_body if mission is not None and mission.plane is not None else None
            tgt = self.target.latest()
            log.info(
                "mission",
                t_s=round(t_s, 3),
                state=str(mo.state),
                waiting_for=mo.waiting_for,
                wall_distance_m=_round(out.wall_distance_m),
                distance_ref_m=_round(mo.distance_ref_m),
                align_error_m=_round(out.align_error_m),
                n_wall_body=[round(float(c), 3) for c in n] if n is not None else None,
                target_id=tgt.track_id if tgt is not None else -1,
                target_body_m=[round(c, 3) for c in tgt.p_body_frd_m]
                if tgt is not None and tgt.valid
                else None,
                a_body=[round(float(c), 3) for c in out.a_body],
            )
        state = str(mo.state)
        if state != self._last_mission_state or _elapsed(t_s, self._last_mission_t) >= STATE_PUBLISH_PERIOD_S:
            self._last_mission_t = t_s
            self._last_mission_state = state
            tgt = self.target.latest()
            self.t_mission.publish(
                MissionStatus(
                    t_s,
                    state,
                    mo.reason,
                    mo.waiting_for,
                    out.wall_distance_m,
                    out.align_error_m,
                    mo.distance_ref_m,
                    out.contact,
                    mo.manual_distance,
                    mo.standoff_m,
                    tgt.track_id if tgt is not None and tgt.valid else -1,
                )
            )

    def _measure_rate(self, t_s: float) -> None:
        t0, n = self._rate_window
        if not math.isfinite(t0) or t_s < t0:
            self._rate_window = (t_s, 0)
            return
        n += 1
        if t_s - t0 >= 1.0:
            self.loop_rate_hz = n / (t_s - t0)
            self._rate_window = (t_s, 0)
        else:
            self._rate_window = (t0, n)

    def _servo_keepalive(self) -> None:
        if self.servo_angle_rad is None:
            return
        if self.link.connected and not self._servo_sent_for_connection:
            # Acknowledged command in the background (the link logs the result), as _request does.
            self._servo_task = asyncio.create_task(self.link.set_servo(self.servo_angle_rad), name="servo")
            self._servo_sent_for_connection = True
        elif not self.link.connected:
            self._servo_sent_for_connection = False

    def _request(self, req: Request) -> None:
        running = self._inflight.get(req)
        if running is not None and not running.done():
            return
        self._inflight[req] = asyncio.create_task(self._do_request(req), name=f"request {req}")

    async def _do_request(self, req: Request) -> None:
        fl = self.link.flavour
        alt_m = self.core.takeoff_alt_m
        msg = {
            Request.ARM: fl.arm,
            Request.OFFBOARD: fl.set_offboard,
            Request.HOLD_MODE: fl.set_hold,
            Request.LAND_MODE: fl.set_land,
            Request.TAKEOFF: lambda: fl.takeoff(alt_m),
        }[req]()
        try:
            await self.link.command(msg, retries=1)
            log.info("autopilot request accepted", request=str(req))
        except Exception as e:  # refused or unanswered: the core asks again after request_retry_s
            log.warning("autopilot request refused", request=str(req), error=str(e))

    async def shutdown_hold(self) -> None:
        """Hold in place, then ask the autopilot itself to hold: what SIGTERM does before exit.

        The autopilot's hold is the flavour's (ArduPilot: BRAKE, which holds whatever the pilot's
        sticks say). A disarmed vehicle is left in its mode: there is nothing to hold."""
        self.commands.put(OperatorCommand(self.clock.now_s(), OperatorCommandKind.HOLD, source="shutdown"))
        deadline = self.clock.now_s() + SHUTDOWN_HOLD_S
        while self.clock.now_s() < deadline:
            self.step_once(self.odometry.latest())
            await asyncio.sleep(0.02)
        vehicle = self.vehicle.latest()
        armed = vehicle is None or vehicle.armed
        if self.link.connected and self.core.mode.value != "idle" and armed:
            try:
                async with asyncio.timeout(SHUTDOWN_COMMAND_TIMEOUT_S):
                    await self.link.command(self.link.flavour.set_hold(), retries=SHUTDOWN_COMMAND_RETRIES)
                log.info("autopilot asked to hold before exit")
            except Exception as e:  # exit anyway: the autopilot's own failsafe takes over
                log.warning("autopilot hold before exit refused", error=str(e) or type(e).__name__)

    def status(self) -> dict[str, Any]:
        return {
            "mode": str(self.core.mode),
            "reason": self.core.reason,
            "steps": self.steps,
            "setpoints_sent": self.sent,
            "loop_rate_hz": round(self.loop_rate_hz, 1),
            "limited": self.core.limited,
            "rejected_odometry": self.core.rejected_odometry,
            "odometry_new_frames": self.core.gate.new_frames,
            "odometry_resets": self.core.gate.resets,
            "speed_governed": self.core.governed,
            "frames_traced": self.latency.traces,
            **step_gap_summary(self.step_gaps_s),
        }


def step_gap_summary(gaps: collections.abc.Collection[float]) -> dict[str, Any]:
    """Median, 99th percentile and largest wall-clock gap between control steps (ms), and how many
    were late (over LATE_STEP_S), over the gaps given."""
    if not gaps:
        return {
            "step_gaps": 0,
            "step_gap_median_ms": None,
            "step_gap_p99_ms": None,
            "step_gap_max_ms": None,
            "steps_late": 0,
        }
    ordered = sorted(gaps)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    return {
        "step_gaps": len(gaps),
        "step_gap_median_ms": round(statistics.median(gaps) * 1e3, 2),
        "step_gap_p99_ms": round(p99 * 1e3, 1),
        "step_gap_max_ms": round(ordered[-1] * 1e3, 1),
        "steps_late": sum(1 for g in ordered if g > LATE_STEP_S),
    }


def _round(x: float) -> float | None:
    return round(x, 4) if math.isfinite(x) else None


def _elapsed(t_s: float, last_s: float) -> float:
    """Time since `last_s`; a clock that stepped back (autopilot reboot) counts as long ago."""
    return t_s - last_s if t_s >= last_s else math.inf
