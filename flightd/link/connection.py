"""The autopilot link: one MAVLink connection kept healthy, as an onboard companion component.

What it does, in order of arrival:
- opens the transport from its URL (reconnecting stream transports on their own);
- sends HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER (component 191 by default);
- waits for the autopilot's HEARTBEAT, tells PX4 from ArduPilot by its `autopilot` field, then
  requests its streams with SET_MESSAGE_INTERVAL (ODOMETRY on PX4; LOCAL_POSITION_NED +
  ATTITUDE_QUATERNION + HIGHRES_IMU on ArduPilot, which streams only what it is asked for);
- runs TIMESYNC so the autopilot's clock is known here (LinkClock); answers the autopilot's own
  TIMESYNC requests;
- declares the link lost when no autopilot HEARTBEAT arrived for `heartbeat_timeout_s` of the
  autopilot's time, forces a reconnect of stream transports, and starts over on the next one.

Publishes on the bus: `odometry` (Odometry), `vehicle_status` (VehicleStatus), `link_status`
(LinkStatus), `servo_state` (ServoState). Sends: setpoints, commands (with COMMAND_ACK wait).
Timestamps in published messages are the autopilot's (seconds since its boot).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from flightd.bus import Bus
from flightd.clock import LinkClock
from flightd.link.codec import MavCodec, mavlink
from flightd.link.flavours import Flavour, Px4Flavour, ServoMapping, flavour_for, mode_name
from flightd.link.modes import MAV_MODE_FLAG_SAFETY_ARMED
from flightd.link.odometry import OdometryComposer, message_time_s
from flightd.link.signing import SigningConfig
from flightd.link.transport import Transport, _ReconnectingStream, make_transport
from flightd.link.url import LinkUrl, parse_url
from flightd.log import get_logger
from flightd.msgs import Autopilot, ContactSensor, LinkStatus, Odometry, ServoState, Setpoint, VehicleStatus

log = get_logger("flightd.link")

HEARTBEAT_PERIOD_S = 1.0  # MAVLink microservice convention for component heartbeats
TIMESYNC_PERIOD_S = 1.0  # one round trip a second keeps offset and rate fitted
STREAM_REQUEST_RETRY_S = 2.0  # re-ask for streams that did not arrive at the requested rate
COMMAND_ACK_TIMEOUT_S = 1.5  # per attempt; PX4 and ArduPilot answer within a few ms
COMMAND_RETRIES = 3
LINK_STATUS_PERIOD_S = 1.0

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8

ODOMETRY_ID = 331
LOCAL_POSITION_NED_ID = 32
ATTITUDE_QUATERNION_ID = 31
HIGHRES_IMU_ID = 105
EXTENDED_SYS_STATE_ID = 245
SERVO_OUTPUT_RAW_ID = 36


class LinkError(RuntimeError):
    """A request to the autopilot failed; the message names the call and the result."""

    def __init__(self, call: str, result: str) -> None:
        super().__init__(f"{call}: {result}")
        self.call = call
        self.result = result


@dataclass(frozen=True, slots=True)
class LinkConfig:
    url: str
    system_id: int = 1  # our system id: a companion shares the vehicle's
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 0  # 0 = the first autopilot heard
    heartbeat_timeout_s: float = 3.0
    odometry_rate_hz: float = 200.0
    attitude_rate_hz: float = 200.0  # ArduPilot: ATTITUDE_QUATERNION when composing odometry
    imu_rate_hz: float = 50.0
    signing: SigningConfig | None = None
    servo: ServoMapping = field(default_factory=ServoMapping)


class MavlinkConnection:
    """AutopilotLink over a real MAVLink transport."""

    def __init__(self, config: LinkConfig, bus: Bus, clock: LinkClock | None = None) -> None:
        self.config = config
        self.url: LinkUrl = parse_url(config.url)
        self.bus = bus
        self.clock = clock or LinkClock()
        self.codec = MavCodec(config.system_id, config.component_id, config.signing)
        self.transport: Transport = make_transport(self.url, self._on_bytes)
        self.flavour: Flavour = Px4Flavour(config.target_system or 1, 1)
        self.autopilot: Autopilot | None = None
        self.connected = False
        self.reconnects = 0
        self.odometry = OdometryComposer()
        self.target_system = config.target_system
        self.target_component = 1
        self.last_heartbeat_local_s = float("-inf")  # local monotonic; silence is measured via the rate
        self.last_setpoint_sent_local_s = float("-inf")
        self.vehicle: VehicleStatus | None = None
        self._landed_state = 0
        self._heard = asyncio.Event()
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._timesync_pending: dict[int, float] = {}
        self._listeners: list[Callable[[Any], None]] = []
        self.raw_listeners: list[Callable[[bytes], None]] = []  # every frame, both ways (the .tlog)
        self._tasks: list[asyncio.Task[None]] = []
        self.t_odometry = bus.topic("odometry", Odometry)
        self.t_vehicle = bus.topic("vehicle_status", VehicleStatus)
        self.t_link = bus.topic("link_status", LinkStatus)
        self.t_servo = bus.topic("servo_state", ServoState)
        self.t_contact = bus.topic("contact", ContactSensor)
        self._streams_ok = False
        self._last_odom_count = 0

    # --- lifecycle --------------------------------------------------------------------------------

    async def start(self) -> None:
        await self.transport.start()
        for coro, name in (
            (self._heartbeat_loop(), "heartbeat"),
            (self._timesync_loop(), "timesync"),
            (self._watchdog_loop(), "link watchdog"),
        ):
            self._tasks.append(asyncio.create_task(coro, name=f"link {name}"))
        log.info(
            "link started",
            url=str(self.url),
            system_id=self.config.system_id,
            component_id=self.config.component_id,
            signed=self.config.signing is not None,
        )

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        await self.transport.close()

    def add_listener(self, fn: Callable[[Any], None]) -> None:
        """Called with every decoded message from the autopilot (recorder, tests)."""
        self._listeners.append(fn)

    async def wait_heartbeat(self, timeout_s: float) -> None:
        async with asyncio.timeout(timeout_s):
            await self._heard.wait()

    # --- receive ----------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes, peer: Any) -> None:
        stream = None if self.transport.datagram else peer
        for msg in self.codec.decode(data, datagram=self.transport.datagram, stream=stream):
            for raw in self.raw_listeners:
                raw(bytes(msg.get_msgbuf()))
            try:
                self._handle(msg)
            except Exception:  # one bad message must not stop the link
                log.exception("link message handler failed", msg_type=msg.get_type())

    def _is_from_autopilot(self, msg: Any) -> bool:
        hdr = msg.get_header()
        if self.target_system == 0:
            return False
        return hdr.srcSystem == self.target_system and hdr.srcComponent == self.target_component

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        local_s = time.monotonic()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, local_s)
            return
        if kind == "TIMESYNC":
            self._on_timesync(msg, local_s)
            return
        if not self._is_from_autopilot(msg):
            return
        t_remote = message_time_s(msg)
        if t_remote is not None and kind in (
            "ODOMETRY",
            "ATTITUDE_QUATERNION",
            "LOCAL_POSITION_NED",
            "HIGHRES_IMU",
            "ATTITUDE",
        ):
            self.clock.sync.add_timestamp(local_s, t_remote)
        for fn in self._listeners:
            fn(msg)
        if kind == "COMMAND_ACK":
            fut = self._acks.get(int(msg.command))
            if fut is not None and not fut.done() and msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                fut.set_result(int(msg.result))
            return
        if kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
            return
        if kind == "STATUSTEXT":
            text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
            log.info("autopilot says", text=text, severity=int(msg.severity))
            return
        if kind == "NAMED_VALUE_FLOAT":
            name = msg.name.decode(errors="replace") if isinstance(msg.name, bytes) else str(msg.name)
            if name.rstrip("\x00") == "EE_FORCE" and math.isfinite(float(msg.value)):
                self.t_contact.publish(ContactSensor(self.clock.now_s(), float(msg.value)))
            return
        if kind == "SERVO_OUTPUT_RAW":
            inst = self.config.servo.servo_instance
            pwm = getattr(msg, f"servo{inst}_raw", 0) if 1 <= inst <= 16 else 0
            if pwm:
                self.t_servo.publish(ServoState(msg.time_usec * 1e-6, self.config.servo.from_pwm(pwm)))
            return
        if kind == "ACTUATOR_OUTPUT_STATUS":
            # PX4 reports its output values here (PWM in us on PWM outputs), indexed by output channel.
            idx = self.config.servo.servo_instance - 1
            if 0 <= idx < len(msg.actuator):
                pwm = float(msg.actuator[idx])
                if pwm == pwm and pwm > 0:
                    self.t_servo.publish(ServoState(msg.time_usec * 1e-6, self.config.servo.from_pwm(pwm)))
            return
        odo = self.odometry.feed(msg)
        if odo is not None:
            self.t_odometry.publish(odo)

    def _on_heartbeat(self, msg: Any, local_s: float) -> None:
        hdr = msg.get_header()
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
            return
        if self.target_system == 0:
            self.target_system = hdr.srcSystem
        if hdr.srcSystem != self.target_system:
            return
        self.target_component = hdr.srcComponent
        first = not self.connected
        self.last_heartbeat_local_s = local_s
        if first or self.flavour.target_system != self.target_system:
            self.flavour = flavour_for(int(msg.autopilot), self.target_system, self.target_component)
            self.autopilot = self.flavour.autopilot
        armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        status = VehicleStatus(
            t_s=self.clock.now_s(),
            autopilot=self.flavour.autopilot,
            armed=armed,
            mode=mode_name(self.flavour.autopilot, int(msg.custom_mode)),
            custom_mode=int(msg.custom_mode),
            base_mode=int(msg.base_mode),
            system_status=int(msg.system_status),
            landed_state=self._landed_state,
        )
        self.vehicle = status
        self.t_vehicle.publish(status)
        if first:
            self.connected = True
            self._streams_ok = False
            self._heard.set()
            log.info(
                "autopilot connected",
                autopilot=str(self.autopilot),
                system=self.target_system,
                component=self.target_component,
                mode=status.mode,
                armed=armed,
            )
            self._publish_link_status()
            self._tasks.append(asyncio.create_task(self._request_streams(), name="link stream request"))

    def _on_timesync(self, msg: Any, local_s: float) -> None:
        hdr = msg.get_header()
        if msg.tc1 == 0:
            # A peer asks for our time: answer with our monotonic clock, its ts1 echoed.
            self.send(mavlink.MAVLink_timesync_message(int(local_s * 1e9), int(msg.ts1)))
            return
        if self.target_system and hdr.srcSystem != self.target_system:
            return
        sent_s = self._timesync_pending.pop(int(msg.ts1), None)
        if sent_s is not None:
            self.clock.sync.add_roundtrip(sent_s, msg.tc1 * 1e-9, local_s)

    # --- periodic tasks ---------------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        while True:
            self.send(
                mavlink.MAVLink_heartbeat_message(
                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
                )
            )
            await self.clock.sleep(HEARTBEAT_PERIOD_S)

    async def _timesync_loop(self) -> None:
        while True:
            local_s = time.monotonic()
            ts1 = int(local_s * 1e9)
            self._timesync_pending[ts1] = local_s
            # Unanswered requests older than the RTT limit will never count.
            for k in [k for k, v in self._timesync_pending.items() if local_s - v > 2.0]:
                del self._timesync_pending[k]
            self.send(mavlink.MAVLink_timesync_message(0, ts1))
            await asyncio.sleep(TIMESYNC_PERIOD_S / max(1.0, min(self.clock.rate, 20.0)))

    async def _watchdog_loop(self) -> None:
        last_status = 0.0
        while True:
            await self.clock.sleep(0.1)
            now = self.clock.now_s()
            silent_s = self.clock.elapsed_since_local(self.last_heartbeat_local_s)
            if self.connected and silent_s > self.config.heartbeat_timeout_s:
                self.connected = False
                self._heard.clear()
                self.reconnects += 1
                log.warning(
                    "autopilot link lost",
                    silent_s=round(silent_s, 2),
                    timeout_s=self.config.heartbeat_timeout_s,
                )
                if isinstance(self.transport, _ReconnectingStream):
                    self.transport.drop()
                self._publish_link_status()
            if not 0.0 <= now - last_status < LINK_STATUS_PERIOD_S:  # also after a clock jump
                last_status = now
                self._publish_link_status()

    async def _request_streams(self) -> None:
        """Ask for the odometry streams until they arrive; ArduPilot needs every one requested."""
        cfg = self.config
        if self.autopilot is Autopilot.ARDUPILOT:
            wanted = [
                (LOCAL_POSITION_NED_ID, cfg.odometry_rate_hz),
                (ATTITUDE_QUATERNION_ID, cfg.attitude_rate_hz),
                (HIGHRES_IMU_ID, cfg.imu_rate_hz),
                (EXTENDED_SYS_STATE_ID, 2.0),
                (SERVO_OUTPUT_RAW_ID, 10.0),
            ]
        else:
            wanted = [(ODOMETRY_ID, cfg.odometry_rate_hz), (EXTENDED_SYS_STATE_ID, 2.0)]
        for _attempt in range(5):
            if not self.connected:
                return
            for msg_id, rate in wanted:
                try:
                    await self.command(self.flavour.set_message_interval(msg_id, rate), retries=1)
                except LinkError as e:
                    log.warning("stream request refused", msg_id=msg_id, rate_hz=rate, error=str(e))
            before = self.odometry.emitted
            await self.clock.sleep(STREAM_REQUEST_RETRY_S)
            got_hz = (self.odometry.emitted - before) / STREAM_REQUEST_RETRY_S
            if got_hz >= 0.5 * cfg.odometry_rate_hz:
                self._streams_ok = True
                log.info(
                    "odometry streaming",
                    rate_hz=round(got_hz, 1),
                    source=("odometry" if self.odometry.saw_odometry else "composed"),
                )
                return
            log.warning(
                "odometry slower than requested, asking again",
                rate_hz=round(got_hz, 1),
                requested_hz=cfg.odometry_rate_hz,
            )

    def _publish_link_status(self) -> None:
        s = self.codec.stats
        self.t_link.publish(
            LinkStatus(
                t_s=self.clock.now_s(),
                connected=self.connected,
                autopilot=self.autopilot,
                target_system=self.target_system,
                target_component=self.target_component,
                rx_messages=s.rx_messages,
                rx_errors=s.rx_errors,
                rx_dropped_seq=s.rx_seq_lost,
                tx_messages=s.tx_messages,
                clock_rate=self.clock.rate,
                reconnects=self.reconnects,
            )
        )

    # --- send -------------------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        frame = self.codec.encode(msg)
        for raw in self.raw_listeners:
            raw(frame)
        self.transport.send(frame)

    def time_boot_ms(self) -> int:
        return max(0, int(self.clock.now_s() * 1000))

    def send_setpoint(self, sp: Setpoint) -> None:
        for m in self.flavour.setpoint_messages(sp, self.time_boot_ms()):
            self.send(m)
        self.last_setpoint_sent_local_s = time.monotonic()

    def send_servo(self, angle_rad: float) -> None:
        self.send(self.flavour.servo_message(angle_rad, self.config.servo))

    async def command(
        self, msg: Any, *, retries: int = COMMAND_RETRIES, timeout_s: float = COMMAND_ACK_TIMEOUT_S
    ) -> int:
        """Send a COMMAND_LONG and wait for its ACK; raise LinkError unless ACCEPTED."""
        cmd = int(msg.command)
        name = mavlink.enums["MAV_CMD"][cmd].name if cmd in mavlink.enums["MAV_CMD"] else str(cmd)
        result = -1
        for attempt in range(retries):
            fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
            self._acks[cmd] = fut
            msg.confirmation = attempt
            self.send(msg)
            try:
                async with asyncio.timeout(timeout_s):
                    result = await fut
            except TimeoutError:
                continue
            finally:
                self._acks.pop(cmd, None)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return result
            break
        rname = (
            mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else "NO_ACK"
        )
        raise LinkError(name, rname)

    def status(self) -> dict[str, Any]:
        return {
            "url": str(self.url),
            "connected": self.connected,
            "autopilot": str(self.autopilot) if self.autopilot else None,
            "target_system": self.target_system,
            "clock_rate": round(self.clock.rate, 3),
            "clock_synced": self.clock.sync.synced,
            "timesync_rtt_ms": round(self.clock.sync.rtt_s * 1e3, 3)
            if self.clock.sync.rtt_s == self.clock.sync.rtt_s
            else None,
            "odometry_source": "odometry" if self.odometry.saw_odometry else "composed",
            "odometry_rejected": self.odometry.rejected,
            "reconnects": self.reconnects,
            "tx_dropped": self.transport.tx_dropped,
            **self.codec.stats.as_dict(),
        }
