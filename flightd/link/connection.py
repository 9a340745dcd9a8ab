"""The autopilot link: one MAVLink connection kept healthy, as an onboard companion component.

What it does, in order of arrival:
- opens the transport from its URL (reconnecting stream transports on their own);
- sends HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER (component 191 by default);
- identifies the autopilot ONCE, from the first HEARTBEAT of a vehicle (autopilot type not
  INVALID, vehicle type not a GCS, companion, gimbal, camera, ...; only `target_system` /
  `target_component` when configured): its system, component, autopilot and vehicle type and the
  address it spoke from. A listening transport is then locked to that address. Every other frame
  on the link (other ids, other addresses, a heartbeat of another autopilot or vehicle type from
  the same ids) is ignored and counted, never answered; nothing is sent before identification on a
  listening link (autopilots send first). The identity outlives a link loss: another autopilot
  appearing later is logged and ignored until flightd restarts;
- tells PX4 from ArduPilot by the identified `autopilot` field, then requests its streams with
  SET_MESSAGE_INTERVAL (ODOMETRY on PX4; LOCAL_POSITION_NED + ATTITUDE_QUATERNION + HIGHRES_IMU on
  ArduPilot, which streams only what it is asked for) and keeps asking, with back-off, until
  odometry streams (ArduPilot's EKF starts LOCAL_POSITION_NED only tens of seconds after boot),
  saying what it waits for;
- runs TIMESYNC so the autopilot's clock is known here (LinkClock); answers the autopilot's own
  TIMESYNC requests. Every stamp is checked against the clock's prediction first: a jump is
  counted and the message dropped (its time is never believed); a consistent new time base (a
  reboot) re-anchors the clock, logged at warning;
- declares the link lost when no autopilot HEARTBEAT arrived for `heartbeat_timeout_s` of the
  autopilot's time, forces a reconnect of stream transports, and starts over on the next one.

Publishes on the bus: `odometry` (Odometry), `vehicle_status` (VehicleStatus), `link_status`
(LinkStatus), `servo_state` (ServoState). Sends: setpoints, commands (with COMMAND_ACK wait).
Timestamps in published messages are the autopilot's (seconds since its boot).
"""

from __future__ import annotations

import asyncio
import collections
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
from flightd.link.signing import SigningConfig, SigningStateKeeper
from flightd.link.timesync import Verdict
from flightd.link.transport import Transport, _ReconnectingStream, make_transport
from flightd.link.url import LinkUrl, Scheme, parse_url
from flightd.log import get_logger
from flightd.msgs import Autopilot, ContactSensor, LinkStatus, Odometry, ServoState, Setpoint, VehicleStatus
from flightd.operator.statustext import Reassembler

log = get_logger("flightd.link")

HEARTBEAT_PERIOD_S = 1.0  # MAVLink microservice convention for component heartbeats
TIMESYNC_PERIOD_S = 1.0  # one round trip a second keeps offset and rate fitted
STREAM_REQUEST_RETRY_S = 2.0  # first re-check of streams that did not arrive at the requested rate
STREAM_REQUEST_MAX_S = 5.0  # back-off cap between re-requests (autopilot seconds)
STREAM_SLOW_WARN_S = 60.0  # odometry below the requested rate this long is worth a warning
WAIT_LOG_PERIOD_S = 5.0  # local seconds between "waiting for autopilot heartbeat" lines
FOREIGN_LOG_PERIOD_S = 5.0  # local seconds between lines about ignored frames (with counts)
MAX_FOREIGN_SOURCES = 256  # distinct other sources each named once in the log (bounds the memory)
MAX_SOURCES_NAMED = 8  # sources heard before the autopilot, named in "waiting" lines
COMMAND_ACK_TIMEOUT_S = 1.5  # per attempt; PX4 and ArduPilot answer within a few ms
COMMAND_RETRIES = 3
LINK_STATUS_PERIOD_S = 1.0

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8

# Heartbeat types of components that are not the vehicle's flight controller.
NOT_A_VEHICLE = frozenset(
    getattr(mavlink, f"MAV_TYPE_{name}")
    for name in (
        "GCS", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION", "FLARM",
        "SERVO", "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD", "IMU", "GPS", "WINCH",
        "ANTENNA_TRACKER", "ILLUMINATOR", "GRIPPER",
    )
    if hasattr(mavlink, f"MAV_TYPE_{name}")
)  # fmt: skip

# Messages whose stamp feeds the link clock, and must pass its check before anything is believed.
STAMPED = frozenset({"ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU", "ATTITUDE"})

ODOMETRY_ID = 331
LOCAL_POSITION_NED_ID = 32
ATTITUDE_QUATERNION_ID = 31
HIGHRES_IMU_ID = 105
EXTENDED_SYS_STATE_ID = 245
SERVO_OUTPUT_RAW_ID = 36


@dataclass(frozen=True, slots=True)
class AutopilotIdentity:
    """Who the autopilot is, fixed by its first heartbeat for the life of the connection object
    (only `peer` may change: after a link loss, to where the same ids and types speak from)."""

    system: int
    component: int
    autopilot_type: int  # MAV_AUTOPILOT
    vehicle_type: int  # MAV_TYPE
    peer: Any  # the transport's key of the address it spoke from (None on a point-to-point link)


def identify(
    msg: Any, peer: Any, target_system: int = 0, target_component: int = 0
) -> AutopilotIdentity | None:
    """The identity `msg` establishes if it is a vehicle's HEARTBEAT allowed by the targets, else None."""
    if msg.get_type() != "HEARTBEAT":
        return None
    if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in NOT_A_VEHICLE:
        return None
    hdr = msg.get_header()
    if (target_system and hdr.srcSystem != target_system) or (
        target_component and hdr.srcComponent != target_component
    ):
        return None
    return AutopilotIdentity(hdr.srcSystem, hdr.srcComponent, int(msg.autopilot), int(msg.type), peer)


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
    target_component: int = 0  # 0 = the component of the first autopilot heartbeat
    heartbeat_timeout_s: float = 3.0
    odometry_rate_hz: float = 200.0
    attitude_rate_hz: float = 200.0  # ArduPilot: ATTITUDE_QUATERNION when composing odometry
    imu_rate_hz: float = 50.0
    signing: SigningConfig | None = None
    signing_state_file: str | None = None  # signing timestamps kept across restarts; None: not kept
    servo: ServoMapping = field(default_factory=ServoMapping)


class MavlinkConnection:
    """AutopilotLink over a real MAVLink transport."""

    def __init__(self, config: LinkConfig, bus: Bus, clock: LinkClock | None = None) -> None:
        self.config = config
        self.url: LinkUrl = parse_url(config.url)
        self.bus = bus
        self.clock = clock or LinkClock()
        self.codec = MavCodec(config.system_id, config.component_id, config.signing)
        # Restored here, so an unreadable state file refuses start-up naming the file.
        self.signing_state = SigningStateKeeper(
            config.signing_state_file if config.signing is not None else None, self.codec
        )
        self._texts = Reassembler()  # chunked STATUSTEXTs from the autopilot
        self.transport: Transport = make_transport(self.url, self._on_bytes)
        self.flavour: Flavour = Px4Flavour(config.target_system or 1, 1)
        self.autopilot: Autopilot | None = None
        self.connected = False
        self.reconnects = 0
        self.odometry = OdometryComposer()
        self.identity: AutopilotIdentity | None = None
        self.target_system = config.target_system
        self.target_component = config.target_component or 1
        # Frames not believed, by reason: foreign_source, heartbeat_mismatch, before_identity,
        # timestamp_jump.
        self.dropped: collections.Counter[str] = collections.Counter()
        self._rx_counts: collections.Counter[str] = collections.Counter()  # believed, by type
        self._session = 0  # bumped on every (re)connection; a stale stream check stops
        self._last_log_local: dict[str, float] = {}
        self._logged_counts: dict[str, int] = {}
        self._foreign_sources: set[tuple[Any, ...]] = set()
        self.last_heartbeat_local_s = float("-inf")  # local monotonic; silence is measured via the rate
        self.last_setpoint_sent_local_s = float("-inf")
        self.vehicle: VehicleStatus | None = None
        self._landed_state = 0
        # Unix s - boot s from the autopilot's SYSTEM_TIME (None: not heard, or it has no Unix time)
        self.unix_offset_s: float | None = None
        self._heard = asyncio.Event()
        self._heard_before_identity: set[tuple[int, int]] = set()  # (system, component) of others
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._timesync_pending: dict[int, float] = {}
        self._listeners: list[Callable[[Any], None]] = []
        self.raw_listeners: list[Callable[[bytes], None]] = []  # every frame, both ways (the .tlog)
        self.rx_datagrams = 0  # datagrams / stream chunks received, and sent (lockstep counts them)
        self.tx_datagrams = 0
        self.on_rx: Callable[[], None] | None = None  # told after each datagram is handled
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
        if hasattr(self.transport, "learn_peer"):
            self.transport.learn_peer = False  # speak only to the identified autopilot
        # Saved before the first frame is signed: a crash soon after must not let the next start
        # reuse this run's timestamps.
        self.signing_state.save_now()
        await self.transport.start()
        for coro, name in (
            (self._heartbeat_loop(), "heartbeat"),
            (self._timesync_loop(), "timesync"),
            (self._watchdog_loop(), "link watchdog"),
            (self.signing_state.run(), "signing state"),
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
        self.signing_state.save_now()

    def add_listener(self, fn: Callable[[Any], None]) -> None:
        """Called with every decoded message from the autopilot (recorder, tests)."""
        self._listeners.append(fn)

    async def wait_heartbeat(self, timeout_s: float) -> None:
        async with asyncio.timeout(timeout_s):
            await self._heard.wait()

    # --- receive ----------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes, peer: Any) -> None:
        stream = None if self.transport.datagram else peer
        key = self.transport.peer_key(peer)
        for msg in self.codec.decode(data, datagram=self.transport.datagram, stream=stream):
            for raw in self.raw_listeners:
                raw(bytes(msg.get_msgbuf()))
            try:
                self._handle(msg, key, peer)
            except Exception:  # one bad message must not stop the link
                log.exception("link message handler failed", msg_type=msg.get_type())
        self.rx_datagrams += 1
        if self.on_rx is not None:
            self.on_rx()

    def _is_from_autopilot(self, msg: Any, key: Any) -> bool:
        ident = self.identity
        if ident is None:
            return False
        hdr = msg.get_header()
        return (hdr.srcSystem, hdr.srcComponent) == (ident.system, ident.component) and key == ident.peer

    def _handle(self, msg: Any, key: Any = None, peer: Any = None) -> None:
        kind = msg.get_type()
        local_s = time.monotonic()
        if self.identity is None:
            ident = identify(msg, key, self.config.target_system, self.config.target_component)
            if ident is None:
                self.dropped["before_identity"] += 1
                if len(self._heard_before_identity) < MAX_SOURCES_NAMED:
                    self._heard_before_identity.add((msg.get_srcSystem(), msg.get_srcComponent()))
                return
            self._identified(ident, peer)
        elif not self._is_from_autopilot(msg, key) and (
            self.connected or not self._reappeared(msg, key, peer)
        ):
            self._ignore(msg, key, "foreign_source")
            return
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, key, local_s)
            return
        if kind == "TIMESYNC":
            self._on_timesync(msg, local_s)
            return
        if kind in STAMPED:
            t_remote = message_time_s(msg)
            if t_remote is not None and not self._stamp_ok(kind, t_remote, local_s):
                return
        self._rx_counts[kind] += 1
        for fn in self._listeners:
            fn(msg)
        if kind == "COMMAND_ACK":
            # An ACK addressed to another sender (a ground station's command) is not ours.
            to_sys, to_comp = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
            if (to_sys and to_sys != self.codec.system_id) or (
                to_comp and to_comp != self.codec.component_id
            ):
                return
            fut = self._acks.get(int(msg.command))
            if fut is not None and not fut.done() and msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                fut.set_result(int(msg.result))
            return
        if kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
            return
        if kind == "SYSTEM_TIME":
            # 0: the autopilot has no Unix time yet (ArduPilot before GPS time)
            if int(msg.time_unix_usec) > 0:
                self.unix_offset_s = msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3
            return
        if kind == "STATUSTEXT":
            text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
            # PX4 sends a text longer than 50 characters in MAVLink 2 chunks: log it once, whole.
            whole = self._texts.feed(
                msg.get_srcSystem(), msg.get_srcComponent(), int(msg.id), int(msg.chunk_seq), text
            )
            if whole is not None:
                log.info("autopilot says", text=whole, severity=int(msg.severity))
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

    def _stamp_ok(self, kind: str, t_remote: float, local_s: float) -> bool:
        """Check a stamp against the link clock; False: the message's time must not be believed."""
        sync = self.clock.sync
        predicted = sync.remote_from_local(local_s)
        verdict = sync.add_timestamp(local_s, t_remote)
        if verdict is Verdict.REANCHORED:
            log.warning(
                "autopilot clock re-anchored",
                remote_s=round(t_remote, 3),
                was_predicted_s=round(predicted, 3),
                epoch=sync.epoch,
            )
            return True
        if verdict is Verdict.ACCEPTED:
            return True
        self.dropped["timestamp_jump"] += 1
        self._log_limited(
            "timestamp_jump",
            "autopilot timestamp far from the link clock, message dropped",
            msg_type=kind,
            remote_s=round(t_remote, 3),
            predicted_s=round(predicted, 3),
        )
        return False

    def _identified(self, ident: AutopilotIdentity, peer: Any) -> None:
        self.identity = ident
        self.target_system = ident.system
        self.target_component = ident.component
        self.flavour = flavour_for(ident.autopilot_type, ident.system, ident.component)
        self.autopilot = self.flavour.autopilot
        self.transport.lock_peer(peer)
        log.info(
            "autopilot identified",
            autopilot=str(self.autopilot),
            system=ident.system,
            component=ident.component,
            vehicle_type=_enum_name("MAV_TYPE", ident.vehicle_type),
            address=_address(ident.peer),
        )

    def _reappeared(self, msg: Any, key: Any, peer: Any) -> bool:
        """After a link loss: the identified autopilot (same system, component, autopilot and
        vehicle type) heard from a new address, as a restarted SITL speaks from a new port. The
        link is re-bound to that address; anyone else stays ignored."""
        old = self.identity
        new = identify(msg, key, old.system if old else 0, old.component if old else 0)
        if (
            old is None
            or new is None
            or (new.autopilot_type, new.vehicle_type)
            != (
                old.autopilot_type,
                old.vehicle_type,
            )
        ):
            return False
        self.identity = new
        self.transport.lock_peer(peer)
        log.warning(
            "autopilot heard again from another address after link loss",
            system=new.system,
            component=new.component,
            address=_address(new.peer),
            was=_address(old.peer),
        )
        return True

    def _ignore(self, msg: Any, key: Any, reason: str) -> None:
        self.dropped[reason] += 1
        hdr = msg.get_header()
        ident = self.identity
        assert ident is not None
        source = (reason, hdr.srcSystem, hdr.srcComponent, key)
        if source in self._foreign_sources or len(self._foreign_sources) >= MAX_FOREIGN_SOURCES:
            # Known source (a ground station's traffic forwarded by the autopilot, say): counted,
            # summed up now and then.
            self._log_limited(reason, "frames from other sources ignored", level="info")
            return
        self._foreign_sources.add(source)
        if reason == "heartbeat_mismatch":
            event = "autopilot heartbeat with another autopilot or vehicle type ignored"
        elif identify(msg, key) is not None:
            event = "another autopilot ignored; the link keeps the one it identified until flightd restarts"
        else:
            event = "frame from another source ignored"
        log.warning(
            event,
            msg_type=msg.get_type(),
            system=hdr.srcSystem,
            component=hdr.srcComponent,
            address=_address(key),
            autopilot=f"{ident.system}/{ident.component}@{_address(ident.peer)}",
        )

    def _log_limited(self, key: str, event: str, level: str = "warning", **fields: Any) -> None:
        """One line at most once per FOREIGN_LOG_PERIOD_S for `key`, with the count since the last."""
        now = time.monotonic()
        total = self.dropped[key]
        if now - self._last_log_local.get(key, -math.inf) < FOREIGN_LOG_PERIOD_S:
            return
        self._last_log_local[key] = now
        since = total - self._logged_counts.get(key, 0)
        self._logged_counts[key] = total
        getattr(log, level)(event, count=since, total=total, **fields)

    def _on_heartbeat(self, msg: Any, key: Any, local_s: float) -> None:
        ident = self.identity
        assert ident is not None
        if int(msg.autopilot) != ident.autopilot_type or int(msg.type) != ident.vehicle_type:
            self._ignore(msg, key, "heartbeat_mismatch")
            return
        first = not self.connected
        self.last_heartbeat_local_s = local_s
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
            self._session += 1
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
            self._tasks.append(
                asyncio.create_task(self._request_streams(self._session), name="link stream request")
            )

    def _on_timesync(self, msg: Any, local_s: float) -> None:
        if msg.tc1 == 0:
            # The autopilot asks for our time: answer with our monotonic clock, its ts1 echoed.
            self.send(mavlink.MAVLink_timesync_message(int(local_s * 1e9), int(msg.ts1)))
            return
        sent_s = self._timesync_pending.pop(int(msg.ts1), None)
        if sent_s is not None:
            sync = self.clock.sync
            jumps, epoch = sync.jumps, sync.epoch
            sync.add_roundtrip(sent_s, msg.tc1 * 1e-9, local_s)
            if sync.epoch != epoch:
                log.warning(
                    "autopilot clock re-anchored", remote_s=round(msg.tc1 * 1e-9, 3), epoch=sync.epoch
                )
            elif sync.jumps != jumps:
                self.dropped["timestamp_jump"] += 1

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
        waiting_since = last_wait_log = time.monotonic()
        while True:
            await self.clock.sleep(0.1)
            now = self.clock.now_s()
            silent_s = self.clock.elapsed_since_local(self.last_heartbeat_local_s)
            if self.connected and silent_s > self.config.heartbeat_timeout_s:
                self.connected = False
                self._heard.clear()
                self.reconnects += 1
                waiting_since = last_wait_log = time.monotonic()
                log.warning(
                    "autopilot link lost",
                    silent_s=round(silent_s, 2),
                    timeout_s=self.config.heartbeat_timeout_s,
                )
                if isinstance(self.transport, _ReconnectingStream):
                    self.transport.drop()
                # Hear other addresses again, so the same autopilot restarted elsewhere is found.
                self.transport.unlock()
                self._publish_link_status()
            local = time.monotonic()
            if not self.connected and local - last_wait_log >= WAIT_LOG_PERIOD_S:
                last_wait_log = local
                self._log_waiting(local - waiting_since)
            self._log_foreign_datagrams()
            if not 0.0 <= now - last_status < LINK_STATUS_PERIOD_S:  # also after a clock jump
                last_status = now
                self._publish_link_status()

    def _log_waiting(self, waited_s: float) -> None:
        ident = self.identity
        log.info(
            "waiting for autopilot heartbeat",
            url=str(self.url),
            waited_s=round(waited_s, 1),
            autopilot=None if ident is None else f"{ident.system}/{ident.component}@{_address(ident.peer)}",
            rx_messages=self.codec.stats.rx_messages,
            ignored=sum(self.dropped.values()) + self.transport.rx_foreign,
            why=self.waiting_for(),
        )

    def _log_foreign_datagrams(self) -> None:
        n = self.transport.rx_foreign
        if n == self._logged_counts.get("foreign_address", 0):
            return
        now = time.monotonic()
        if now - self._last_log_local.get("foreign_address", -math.inf) < FOREIGN_LOG_PERIOD_S:
            return
        self._last_log_local["foreign_address"] = now
        since = n - self._logged_counts.get("foreign_address", 0)
        self._logged_counts["foreign_address"] = n
        ident = self.identity
        log.warning(
            "datagrams from another address ignored",
            count=since,
            total=n,
            address=_address(getattr(self.transport, "last_foreign_peer", None)),
            autopilot=None if ident is None else _address(ident.peer),
        )

    async def _request_streams(self, session: int) -> None:
        """Ask for the odometry streams until they arrive, re-asking with back-off; ArduPilot needs
        every one requested, and starts LOCAL_POSITION_NED only once its EKF has a position."""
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
        period = STREAM_REQUEST_RETRY_S
        waited = 0.0
        refused: set[int] = set()
        warned_slow = False

        def current() -> bool:
            return self.connected and self._session == session

        while current():
            for msg_id, rate in wanted:
                try:
                    await self.command(self.flavour.set_message_interval(msg_id, rate), retries=1)
                except LinkError as e:
                    if msg_id not in refused:  # once per connection; it is asked again below
                        refused.add(msg_id)
                        log.warning("stream request refused", msg_id=msg_id, rate_hz=rate, error=str(e))
                if not current():
                    return
            before = self.odometry.emitted
            counts = dict(self._rx_counts)
            await self.clock.sleep(period)
            if not current():
                return
            got_hz = (self.odometry.emitted - before) / period
            if got_hz >= 0.5 * cfg.odometry_rate_hz:
                self._streams_ok = True
                log.info(
                    "odometry streaming",
                    rate_hz=round(got_hz, 1),
                    source=("odometry" if self.odometry.saw_odometry else "composed"),
                    waited_s=round(waited + period, 1),
                )
                return
            waited += period
            rates = {k: (self._rx_counts[k] - counts.get(k, 0)) / period for k in STAMPED}
            log.info(
                "waiting for odometry",
                waiting_for=self._stream_wait_reason(rates, got_hz),
                rate_hz=round(got_hz, 1),
                requested_hz=cfg.odometry_rate_hz,
                waited_s=round(waited, 1),
            )
            if got_hz > 0.0 and waited >= STREAM_SLOW_WARN_S and not warned_slow:
                warned_slow = True
                log.warning(
                    "odometry below the requested rate",
                    rate_hz=round(got_hz, 1),
                    requested_hz=cfg.odometry_rate_hz,
                    waited_s=round(waited, 1),
                )
            period = min(STREAM_REQUEST_MAX_S, period * 1.5)

    def _stream_wait_reason(self, rates: dict[str, float], got_hz: float) -> str:
        """What the odometry is waiting for, in words, from the per-type rates (autopilot Hz)."""
        want = self.config.odometry_rate_hz
        if self.autopilot is Autopilot.ARDUPILOT:
            missing = []
            if rates["LOCAL_POSITION_NED"] == 0.0:
                missing.append("LOCAL_POSITION_NED (no position estimate yet: the EKF is not ready)")
            if rates["ATTITUDE_QUATERNION"] == 0.0:
                missing.append("ATTITUDE_QUATERNION (no attitude stream yet)")
            if missing:
                return "; ".join(missing)
            return (
                f"composed odometry at {got_hz:.1f} Hz, below the requested {want:g} Hz "
                f"(LOCAL_POSITION_NED {rates['LOCAL_POSITION_NED']:.1f} Hz, "
                f"ATTITUDE_QUATERNION {rates['ATTITUDE_QUATERNION']:.1f} Hz)"
            )
        if rates["ODOMETRY"] == 0.0:
            return "ODOMETRY (none yet: the estimator may not be ready)"
        return f"ODOMETRY at {got_hz:.1f} Hz, below the requested {want:g} Hz"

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
                foreign_frames=self.foreign_frames,
                timestamp_jumps=self.dropped["timestamp_jump"],
            )
        )

    @property
    def foreign_frames(self) -> int:
        """Frames from anyone but the identified autopilot (other ids, other addresses, another
        autopilot or vehicle type), all ignored."""
        return self.dropped["foreign_source"] + self.dropped["heartbeat_mismatch"] + self.transport.rx_foreign

    # --- send -------------------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        frame = self.codec.encode(msg)
        for raw in self.raw_listeners:
            raw(frame)
        dropped = self.transport.tx_dropped
        self.transport.send(frame)
        self.tx_datagrams += int(self.transport.tx_dropped == dropped)

    def time_boot_ms(self) -> int:
        return max(0, int(self.clock.now_s() * 1000))

    def send_setpoint(self, sp: Setpoint) -> None:
        for m in self.flavour.setpoint_messages(sp, self.time_boot_ms()):
            self.send(m)
        self.last_setpoint_sent_local_s = time.monotonic()

    async def set_servo(self, angle_rad: float) -> bool:
        """Command the arm servo and wait for the autopilot's ACK; True when ACCEPTED."""
        msg = self.flavour.servo_message(angle_rad, self.config.servo)
        angle_deg = round(math.degrees(self.config.servo.clamp(angle_rad)), 2)
        try:
            await self.command(msg)
        except LinkError as e:
            log.warning("servo command refused", command=e.call, result=e.result, angle_deg=angle_deg)
            return False
        log.info(
            "servo command accepted", command=_enum_name("MAV_CMD", int(msg.command)), angle_deg=angle_deg
        )
        return True

    async def command(
        self, msg: Any, *, retries: int = COMMAND_RETRIES, timeout_s: float = COMMAND_ACK_TIMEOUT_S
    ) -> int:
        """Send a COMMAND_LONG and wait for its ACK; raise LinkError unless ACCEPTED."""
        cmd = int(msg.command)
        name = _enum_name("MAV_CMD", cmd)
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
        raise LinkError(name, _enum_name("MAV_RESULT", result) if result >= 0 else "NO_ACK")

    def waiting_for(self) -> str:
        """Why no autopilot heartbeat is heard, in an operator's words ("" while connected)."""
        if self.connected:
            return ""
        url = str(self.url)
        if self.transport.open_error:
            return f"{url}: {self.transport.open_error}"
        ident = self.identity
        if ident is not None:
            return f"autopilot {ident.system}/{ident.component} on {url} silent since the link was lost"
        stats = self.codec.stats
        if self.rx_datagrams == 0:
            if self.url.scheme is Scheme.SERIAL:
                return (
                    f"no heartbeat on {url}: device open, nothing received "
                    "(wiring, or MAVLink not enabled on that autopilot port?)"
                )
            return f"no heartbeat on {url}: nothing received (autopilot not started, or sending elsewhere?)"
        if stats.rx_messages == 0:
            return (
                f"no heartbeat on {url}: {stats.rx_bytes} bytes received, no valid MAVLink frame "
                f"({stats.rx_errors} bad: wrong baud rate, or signed with another key?)"
            )
        heard = ", ".join(f"{s}/{c}" for s, c in sorted(self._heard_before_identity)) or "none"
        return (
            f"no flight controller heartbeat on {url}: {self.dropped['before_identity']} frames heard "
            f"from {heard} (system/component), none a flight controller"
            + (f" of system {self.config.target_system}" if self.config.target_system else "")
        )

    def status(self) -> dict[str, Any]:
        return {
            "url": str(self.url),
            "connected": self.connected,
            "autopilot": str(self.autopilot) if self.autopilot else None,
            "target_system": self.target_system,
            "target_component": self.target_component,
            "identity": None
            if self.identity is None
            else {
                "system": self.identity.system,
                "component": self.identity.component,
                "autopilot_type": self.identity.autopilot_type,
                "vehicle_type": self.identity.vehicle_type,
                "address": _address(self.identity.peer),
            },
            "odometry_streaming": self._streams_ok,
            "foreign_frames": self.foreign_frames,
            "foreign_datagrams": self.transport.rx_foreign,
            "timestamp_jumps": self.dropped["timestamp_jump"],
            "clock_reanchors": self.clock.sync.epoch,
            "dropped": dict(self.dropped),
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


def _enum_name(enum: str, value: int) -> str:
    entries = mavlink.enums.get(enum, {})
    return str(entries[value].name) if value in entries else str(value)


def _address(key: Any) -> str | None:
    if key is None:
        return None
    if isinstance(key, tuple) and len(key) == 2:
        return f"{key[0]}:{key[1]}"
    return str(key)
