"""Wiring: `build()` is the only place that knows the whole task graph; `App.run()` runs it.

Tasks run under one asyncio.TaskGroup, so a crashed task ends the daemon loudly. The shutdown
trigger (SIGTERM / SIGINT in the CLI) makes the control loop hold and asks the autopilot to hold
before the tasks are cancelled.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

from flightd.bus import Bus
from flightd.clock import LinkClock
from flightd.config import Profile
from flightd.control.core import ControlCore, CoreConfig
from flightd.control.limits import Limits
from flightd.control.loop import ControlTask
from flightd.control.plan import PlanStep
from flightd.link.connection import LinkConfig, MavlinkConnection
from flightd.link.flavours import ServoMapping
from flightd.link.signing import SigningConfig, UnsignedPolicy, default_state_path, load_key
from flightd.lockstep import LockstepAgent, LockstepClock, LockstepPipeline
from flightd.log import get_logger
from flightd.mission.controller import MissionController
from flightd.msgs import SetpointKind
from flightd.notify import LoopWatchdog, SystemdNotifier
from flightd.operator.params import ParamTable
from flightd.operator.server import (
    MAV_AUTOPILOT_GENERIC,
    MAV_AUTOPILOT_INVALID,
    OperatorServer,
    OperatorServerConfig,
)
from flightd.paths import under_state_directory
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import DepthFusion, NormalEstimation
from flightd.perception.detector import make_detector
from flightd.perception.extrinsics import RigExtrinsics
from flightd.perception.task import PerceptionTask
from flightd.record.live import LiveServer
from flightd.record.publish import RecordSettings
from flightd.record.task import RecorderTask
from flightd.record.timebase import UnixTime
from flightd.schema import ConfigError
from flightd.sensors.sources import (
    OpenCVCamera,
    ReplaySource,
    SevenScenesReplay,
    SimRgbdClient,
    SimSensorClient,
)
from flightd.tracking.core import TargetTracker
from flightd.tracking.task import TrackingTask
from flightd.vo.task import make_vision_odometry

log = get_logger("flightd.app")

# Python hands the GIL over every 5 ms by default: a perception thread between two OpenCV calls
# could then hold the 200 Hz loop for a whole period. 1 ms bounds that wait (tools/bench_loop.py).
GIL_SWITCH_INTERVAL_S = 0.001
SENSOR_REPORT_PERIOD_S = 5.0  # sensor health and perception counters in the log this often


def link_config(profile: Profile) -> LinkConfig:
    ap = profile.autopilot
    signing = None
    state_file = None
    if ap.signing.key_file:
        signing = SigningConfig(
            key=load_key(ap.signing.key_file),
            link_id=ap.signing.link_id,
            sign_outgoing=ap.signing.sign_outgoing,
            unsigned=UnsignedPolicy(ap.signing.unsigned),
        )
        state_file = ap.signing_state_file or str(default_state_path(ap.signing.key_file, "autopilot"))
    s = profile.servo
    servo = ServoMapping(
        servo_instance=s.servo_instance,
        actuator_index=s.actuator_index,
        method=s.method,
        angle_min_rad=math.radians(s.angle_min_deg),
        angle_max_rad=math.radians(s.angle_max_deg),
        pwm_min_us=s.pwm_min_us,
        pwm_max_us=s.pwm_max_us,
    )
    return LinkConfig(
        url=ap.url,
        system_id=ap.system_id,
        component_id=ap.component_id,
        target_system=ap.target_system,
        target_component=ap.target_component,
        heartbeat_timeout_s=ap.heartbeat_timeout_s,
        odometry_rate_hz=ap.odometry_rate_hz,
        attitude_rate_hz=ap.attitude_rate_hz,
        imu_rate_hz=ap.imu_rate_hz,
        signing=signing,
        signing_state_file=state_file,
        servo=servo,
    )


def core_config(profile: Profile) -> CoreConfig:
    c = profile.control
    return CoreConfig(
        setpoint_kind=SetpointKind(c.setpoint_kind),
        kp_pos=c.gains.kp_pos,
        kd_vel=c.gains.kd_vel,
        kp_vel_mode=c.gains.kp_vel_mode,
        limits=Limits(
            c.limits.max_accel_mps2,
            c.limits.max_velocity_mps,
            math.radians(c.limits.max_tilt_deg),
            c.limits.max_altitude_m,
        ),
        odometry_timeout_s=c.odometry_timeout_s,
        offboard_entry_s=c.offboard_entry_s,
        request_retry_s=c.request_retry_s,
        auto_engage=c.auto_engage,
        max_offset_m=c.limits.max_offset_m,
        ref_accel_mps2=c.ref_accel_mps2,
        resume_after_loss_s=c.resume_after_loss_s,
    )


def plan_steps(profile: Profile) -> list[PlanStep]:
    return [
        PlanStep(
            s.action, s.duration_s, s.altitude_m, s.offset_ned_m, s.speed_mps, s.tolerance_m, s.timeout_s
        )
        for s in profile.control.plan
    ]


@dataclass
class App:
    profile: Profile
    bus: Bus
    clock: LinkClock
    link: MavlinkConnection
    control: ControlTask
    notifier: SystemdNotifier
    sensors: list[Any] = field(default_factory=list)  # camera / ToF backends with an async run()
    perception: PerceptionTask | None = None
    recorder: RecorderTask | None = None
    tracking: TrackingTask | None = None
    operator: OperatorServer | None = None
    vision_odometry: Any = None  # flightd.vo.task.VisionOdometryTask when the profile enables it
    lockstep: LockstepAgent | None = None  # stepped by `flightd sim --lockstep` (see flightd.lockstep)
    _opened: bool = field(default=False, init=False, repr=False)

    async def open(self) -> None:
        """Bind the autopilot and operator links (run() does it first if not done). A bind that
        fails (a port in use) raises ConfigError naming the profile key and the URL."""
        if self._opened:
            return
        try:
            await self.link.start()
        except OSError as e:
            raise ConfigError(f"autopilot.url {self.profile.autopilot.url}: {_os_reason(e)}") from None
        if self.operator is not None:
            try:
                await self.operator.start()
            except OSError as e:
                with contextlib.suppress(Exception):
                    await self.link.close()
                raise ConfigError(f"operator.url {self.profile.operator.url}: {_os_reason(e)}") from None
        self._opened = True

    async def _wait_autopilot(self) -> bool:
        try:
            await self.link.wait_heartbeat(self.profile.autopilot.connect_timeout_s)
        except TimeoutError:
            return False
        return True

    async def _service_loop(self) -> None:
        """systemd: STATUS on every control-state change, WATCHDOG=1 only while the loop steps."""
        gate = LoopWatchdog()
        period_s = self.notifier.watchdog_s / 2 if self.notifier.watchdog_s else 1.0
        last_status = ""
        last_report = time.monotonic()
        while True:
            # Wall-clock period: the watchdog is systemd's, not the autopilot's.
            await asyncio.sleep(period_s)
            if time.monotonic() - last_report >= SENSOR_REPORT_PERIOD_S:
                last_report = time.monotonic()
                self._report_sensors()
            if self.notifier.watchdog_s and gate.should_feed(self.control.steps):
                self.notifier.watchdog()
            st = self.control.status()
            why = self.link.waiting_for()  # systemctl status shows why the autopilot is not heard
            text = f"{st['mode']}: {st['reason']} (link {'up' if self.link.connected else 'down: ' + why})"
            if text != last_status:
                self.notifier.status(text)
                last_status = text

    def _report_sensors(self) -> None:
        """Sensor health and perception counters, and a warning for every source that stalled."""
        for src in self.sensors:
            st = src.status()
            log.info("sensors", **st)
            for name, h in st.items():
                if h["state"] in ("stalled", "dead"):
                    log.warning(
                        "sensor source unhealthy", source=name, state=h["state"], received=h["received"]
                    )
        if self.perception is not None:
            log.info("perception", **self.perception.status())
        if self.tracking is not None:
            log.info("tracking", **self.tracking.status())
        if self.vision_odometry is not None:
            log.info("vision odometry", **self.vision_odometry.status())

    async def run(self, shutdown_trigger: Callable[[], Coroutine[Any, Any, object]]) -> None:
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        await self.open()  # binds now: a port clash refuses start-up
        if self.recorder is not None and self.profile.record.autostart:
            self.recorder.start()
        if self.recorder is not None and self.profile.live.enabled:
            try:
                self.recorder.start_live()
            except (OSError, RuntimeError) as e:  # the SDK raises RuntimeError for a bind failure
                # A viewer must not keep the vehicle on the ground: warn and fly without it.
                live = self.profile.live
                log.warning("live view not served", host=live.host, port=live.port, error=str(e))
        self.notifier.ready(f"waiting for autopilot on {self.profile.autopilot.url}")
        try:
            async with asyncio.TaskGroup() as tg:
                # In lockstep the agent steps control, perception and tracking itself, tick by tick.
                stepped = self.lockstep.run() if self.lockstep is not None else self.control.run()
                control = tg.create_task(stepped, name="control loop")
                service = tg.create_task(self._service_loop(), name="systemd notify")
                extras = [
                    tg.create_task(src.run(), name=f"sensor {type(src).__name__}") for src in self.sensors
                ]
                if self.perception is not None and self.lockstep is None:
                    extras.append(tg.create_task(self.perception.run(), name="perception"))
                if self.tracking is not None and self.lockstep is None:
                    extras.append(tg.create_task(self.tracking.run(), name="tracking"))
                if self.operator is not None:
                    extras.append(tg.create_task(self.operator.run(), name="operator link"))
                if self.vision_odometry is not None:
                    extras.append(tg.create_task(self.vision_odometry.run(), name="vision odometry"))
                stopper = tg.create_task(shutdown_trigger(), name="shutdown trigger")
                # SIGTERM must work while we still wait for the autopilot, too.
                heard = tg.create_task(self._wait_autopilot(), name="wait for autopilot")
                await asyncio.wait({heard, stopper}, return_when=asyncio.FIRST_COMPLETED)
                if heard.done() and not heard.result():
                    log.error(
                        "no autopilot heartbeat",
                        url=self.profile.autopilot.url,
                        timeout_s=self.profile.autopilot.connect_timeout_s,
                    )
                    for t in (control, stopper, service, *extras):
                        t.cancel()
                    raise TimeoutError("no autopilot heartbeat")
                heard.cancel()
                await stopper
                log.info("shutting down: holding first")
                self.notifier.stopping()
                await self.control.shutdown_hold()
                for t in (control, service, *extras):
                    t.cancel()
        finally:
            if self.recorder is not None:
                await self.recorder.close()
            with contextlib.suppress(Exception):
                await self.link.close()
            if self.operator is not None:
                await self.operator.close()
            log.info(
                "stopped",
                link=self.link.status(),
                control=self.control.status(),
                lockstep=self.lockstep.status() if self.lockstep is not None else None,
            )


def _os_reason(e: OSError) -> str:
    # asyncio's create_server wraps the errno in a long sentence; the errno's own text is enough.
    if e.errno and e.errno > 0:
        return os.strerror(e.errno).lower()
    return e.strerror or str(e)  # getaddrinfo's errors have negative codes and their own text


def make_mission(profile: Profile) -> MissionController:
    """The mission controller: the mission core, the profile's policies and the rig they act through."""
    profile.mission.validate()
    return MissionController(
        profile.mission,
        profile.control.policies,
        RigExtrinsics(profile.perception.rig),
        core_config(profile).limits,
        profile.mission_control,
        profile.control.resolve,
    )


def build(profile: Profile, *, clock: LinkClock | None = None) -> App:
    bus = Bus()
    if profile.autopilot.lockstep_port:
        check_lockstep(profile)
        clock = LockstepClock()
    clock = clock or LinkClock()
    link = MavlinkConnection(link_config(profile), bus, clock)
    mission = make_mission(profile) if profile.perception.enabled else None
    core = ControlCore(core_config(profile), plan_steps(profile), mission)
    servo = math.radians(profile.servo.initial_angle_deg) if profile.servo.enabled else None
    control = ControlTask(
        core,
        link,
        bus,
        clock,
        setpoint_rate_hz=profile.control.setpoint_rate_hz,
        odometry_timeout_s=profile.control.odometry_timeout_s,
        servo_angle_rad=servo,
    )
    sensors = make_sensors(profile, bus, clock)
    perception = make_perception(profile, bus, clock=clock) if profile.perception.enabled else None
    tracking = None
    if profile.perception.enabled:
        p = profile.perception
        tracking = TrackingTask(
            bus,
            TargetTracker(p.tracking),
            RigExtrinsics(p.rig),
            link,
            p.landing_target_rate_hz,
            math.radians(profile.servo.initial_angle_deg),
            clock=clock,
        )
    recorder = make_recorder(profile, bus, clock, link, tracking, mission)
    link.raw_listeners.append(recorder.on_mavlink)
    operator = (
        make_operator(
            profile, bus, clock, control, recorder, link=link, perception=perception, tracking=tracking
        )
        if profile.operator.enabled
        else None
    )
    vision_odometry = None
    if profile.vision_odometry.enabled:
        vision_odometry = make_vision_odometry(profile.vision_odometry, bus, link)
        sensors.append(make_rgbd_source(profile, bus, clock))
        if operator is not None:
            operator.providers["vision_odometry"] = vision_odometry.status
    app = App(
        profile,
        bus,
        clock,
        link,
        control,
        SystemdNotifier(),
        sensors,
        perception,
        recorder,
        tracking,
        operator,
        vision_odometry,
    )
    if isinstance(clock, LockstepClock):
        app.lockstep = make_lockstep(profile, clock, link, app)
    return app


def make_recorder(
    profile: Profile,
    bus: Bus,
    clock: LinkClock,
    link: MavlinkConnection,
    tracking: TrackingTask | None,
    mission: MissionController | None,
) -> RecorderTask:
    """The recorder and live view: Unix time on the autopilot's clock, the rig's transforms, the
    rectified camera, the tracker's tracks and the mission's policies beside the bus topics."""
    unix = UnixTime(clock, lambda: link.unix_offset_s)
    lv = profile.live
    live = LiveServer(None, lv.host, lv.port, lv.backlog) if lv.enabled else None  # type: ignore[arg-type]

    def policies() -> tuple[float, dict[str, Any]] | None:
        view = mission.policies_view() if mission is not None else None
        return (clock.now_s(), view) if view and view.get("policies") else None

    return RecorderTask(
        bus,
        # Under the systemd unit a relative directory goes under $STATE_DIRECTORY (/var/lib/flightd).
        under_state_directory(profile.record.directory),
        replay_inputs=profile.record.replay_inputs,
        settings=RecordSettings.of(profile.record),
        rig=RigExtrinsics(profile.perception.rig),
        lens=camera_model(profile),
        now_ns=unix.now_ns,
        unix_offset_s=unix.offset,
        arm_angle_rad=math.radians(profile.servo.initial_angle_deg),
        tracks=tracking.tracker.tracks if tracking is not None else None,
        policies=policies if mission is not None else None,
        live=live,
    )


def check_lockstep(profile: Profile) -> None:
    """What lockstep cannot step refuses start-up (one line naming the key)."""
    url = link_config(profile).url
    if not url.startswith("udp"):
        raise ConfigError(f"autopilot.lockstep_port needs a udp autopilot.url (flightd sim), not {url}")
    if profile.vision_odometry.enabled:
        raise ConfigError("autopilot.lockstep_port: vision odometry is not stepped in lockstep; turn one off")
    s = profile.sensors
    if profile.perception.enabled and (s.camera != "sim" or s.tof != "sim"):
        raise ConfigError("autopilot.lockstep_port needs sensors.camera and sensors.tof: sim")


def make_lockstep(profile: Profile, clock: LockstepClock, link: MavlinkConnection, app: App) -> LockstepAgent:
    sim_client = next((s for s in app.sensors if isinstance(s, SimSensorClient)), None)
    pipeline = LockstepPipeline(app.bus, app.control, app.perception, app.tracking)
    agent = LockstepAgent(
        link.url.host or "127.0.0.1",
        profile.autopilot.lockstep_port,
        clock,
        lambda: (link.rx_datagrams, sim_client.frames_received if sim_client is not None else 0),
        lambda: link.tx_datagrams,
        pipeline,
    )
    link.on_rx = agent.notify_input
    if sim_client is not None:
        sim_client.on_rx = agent.notify_input
    return agent


def make_rgbd_source(profile: Profile, bus: Bus, clock: LinkClock) -> Any:
    """The RGBD source of vision odometry: the simulator's stream or a 7-Scenes sequence."""
    v = profile.vision_odometry
    if v.source == "replay":
        intr = (v.width, v.height, v.fx, v.fy, v.cx, v.cy)
        return SevenScenesReplay(bus, v.replay_dir, clock.now_s, v.replay_rate_hz, intr)
    return SimRgbdClient(bus, v.sim_host, v.sim_port, clock.now_s)


def make_operator(
    profile: Profile,
    bus: Bus,
    clock: LinkClock,
    control: ControlTask,
    recorder: RecorderTask,
    *,
    link: MavlinkConnection | None = None,
    perception: PerceptionTask | None = None,
    tracking: TrackingTask | None = None,
) -> OperatorServer:
    """The operator link. PARAM_SETs of control values reach the running core at once, detector and
    depth values the perception task between two frames; record start/stop drive the recorder.
    Introspection providers: `top` here; more are one line each (`server.providers[name] = fn`)."""
    op = profile.operator
    signing = None
    state_file = None
    if op.signing.key_file:
        signing = SigningConfig(
            key=load_key(op.signing.key_file),  # SigningError (start-up refused) if others can read it
            link_id=op.signing.link_id,
            sign_outgoing=op.signing.sign_outgoing,
        )
        state_file = op.signing_state_file or str(default_state_path(op.signing.key_file, "operator"))
    params = ParamTable(profile)
    for pattern in op.params_in_flight:
        if not params.match(pattern):  # a typo would silently lock the parameter meant
            raise ConfigError(f"operator.params_in_flight: {pattern!r} matches no parameter")

    def retune(key: str, value: Any) -> None:
        if key.startswith("control."):
            control.core.cfg = core_config(params.config)
        mission = control.core.mission
        if mission is not None and key.startswith(("control.policies.", "mission_control.")):
            mission.retune(params.config.control.policies, params.config.mission_control)
        elif key.startswith("perception.") and perception is not None:
            p = params.config.perception
            perception.retune(p.detector, p.depth)  # raises: ParamTable rolls the value back

    params.on_change(retune)

    def record(extra: dict[str, Any]) -> object:
        if extra["record"]:
            recorder.start()
            return None
        return recorder.stop()

    cfg = OperatorServerConfig(
        url=op.url,
        system_id=profile.autopilot.system_id,
        component_id=profile.autopilot.component_id,
        signing=signing,
        allowed_system_ids=tuple(op.allowed_system_ids),
        telemetry_rate_hz=op.telemetry_rate_hz,
        unsigned=UnsignedPolicy(op.signing.unsigned),
        signing_state_file=state_file,
        params_in_flight=tuple(op.params_in_flight),
        unknown_state_is_flying=True,  # the daemon hears the vehicle within a second of start-up
        autopilot_type=MAV_AUTOPILOT_INVALID
        if op.heartbeat_autopilot == "invalid"
        else MAV_AUTOPILOT_GENERIC,
    )
    server = OperatorServer(cfg, params, bus, clock.now_s, handlers={"record": record})
    server.providers["top"] = lambda: {
        "topics": bus.top(),
        "link": link.status() if link is not None else {},
        "operator_link": server.status(),
        "latency": control.latency.summary(),
    }
    server.providers["recorder"] = recorder.status
    if perception is not None:
        server.providers["perception"] = perception.status
    if tracking is not None:
        server.providers["targets"] = tracking.status
    mission = control.core.mission
    if mission is not None:
        server.providers["policies"] = mission.policies_view
        server.providers["mission"] = mission.status
    return server


def camera_model(profile: Profile) -> KannalaBrandtCamera:
    c = profile.camera
    return KannalaBrandtCamera(c.width_px, c.height_px, c.fx, c.fy, c.cx, c.cy, c.k)


def make_sensors(profile: Profile, bus: Bus, clock: LinkClock) -> list[Any]:
    """Camera and ToF backends from the profile (one object may serve both, as the sim stream does)."""
    s = profile.sensors
    out: list[Any] = []
    if s.camera == "sim" or s.tof == "sim":
        out.append(SimSensorClient(bus, s.sim_host, s.sim_port, clock.now_s, s.camera_rate_hz))
    if s.camera == "opencv":
        out.append(
            OpenCVCamera(
                bus,
                s.camera_source,
                clock.now_s,
                clock.sync.remote_from_local,
                profile.camera.width_px,
                profile.camera.height_px,
                s.camera_rate_hz,
            )
        )
    if s.camera == "replay" or s.tof == "replay":
        out.append(ReplaySource(bus, s.replay_dir, clock.now_s))
    for src in out:
        src.rgb.stall_timeout_s = src.tof.stall_timeout_s = s.stall_timeout_s
    return out


def make_perception(
    profile: Profile,
    bus: Bus,
    *,
    timer: Callable[[], float] = time.perf_counter,
    clock: LinkClock | None = None,
) -> PerceptionTask:
    p = profile.perception
    cam = camera_model(profile)
    rig = RigExtrinsics(p.rig)
    depth: DepthFusion | NormalEstimation
    if p.depth.method == "fusion":
        depth = DepthFusion(p.depth.fusion, cam, rig)
    else:
        depth = NormalEstimation(p.depth.plane, cam, rig)
    return PerceptionTask(
        bus,
        make_detector(p.detector, timer=timer),
        depth,
        p.depth,
        math.radians(profile.servo.initial_angle_deg),
        p.detector,
        wall=NormalEstimation(p.depth.plane, cam, rig) if p.depth.method == "fusion" else None,
        clock=clock,
    )
