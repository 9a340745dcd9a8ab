"""The operator link: flightd as a MAVLink component (MAV_TYPE_ONBOARD_CONTROLLER, component 191)
on its own URL, for MAVProxy, QGroundControl and flightctl.

Subscribes: control_state (ControlState), odometry (Odometry), detections (Detections).
Publishes: operator_commands (queue of OperatorCommand).

On the wire:
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE (param_index, param_count) from
  a ParamTable. A refused PARAM_SET is answered with a STATUSTEXT saying why, then the PARAM_VALUE
  of the unchanged value (what the parameter protocol prescribes for a failed set).
- COMMAND_LONG -> COMMAND_ACK (see flightd.operator.commands for the ids); accepted commands go on
  the operator_commands queue, or to a handler given for them (`handlers={"record": ...}`);
  denied and failed ones also get a STATUSTEXT (UNSUPPORTED ones only the ACK: ground stations
  probe with commands a companion does not implement).
- HEARTBEAT at 1 Hz, custom_mode = index of the control mode in msgs.ControlMode (IDLE 0,
  ENTERING 1, ACTIVE 2, HOLD 3, DONE 4); STATUSTEXT on every control-mode change. The heartbeat's
  autopilot field is MAV_AUTOPILOT_GENERIC by default, not INVALID: ground stations (MAVProxy,
  QGroundControl) take a link's parameters from the first heartbeat that names an autopilot, and
  on this link flightd is the only component. `autopilot_type=MAV_AUTOPILOT_INVALID` where the
  operator link is routed together with the autopilot's, so a GCS does not pick flightd.
- STATUSTEXTs longer than 50 characters go out in MAVLink 2 chunks (flightd.operator.statustext).
- Several ground stations at once, as a MAVLink router serves them (udpin and tcpin): every
  station heard within CLIENT_TIMEOUT_S (at most MAX_CLIENTS; udpin: by address and port, tcpin:
  by connection) gets the heartbeat, the telemetry, mode-change STATUSTEXTs and the PARAM_VALUE of
  an accepted change; a reply goes to the station that asked only (PARAM_VALUEs for its request,
  COMMAND_ACK, refusal STATUSTEXTs, TUNNEL and MAVFTP replies). A station is served only once a
  frame of it passed the codec's checks, so a frame that fails them does not add or redirect one.
- NAMED_VALUE_FLOAT telemetry at `telemetry_rate_hz`: see TELEMETRY_NAMES.
- TUNNEL introspection (flightd.operator.tunnel): a request names a provider, the reply is that
  provider's JSON dict in chunks; an unknown provider or one that raises gets an error reply. The
  last few replies are kept so a console can ask again for chunks it missed. Providers are plain
  callables in `providers` (name -> () -> dict), registered by the wiring:
  `server.providers["targets"] = tracking.status`.

Signing: when a key is configured, every outgoing frame is signed and frames whose signature fails,
or whose timestamp is not newer than the last of their stream (a replay), are dropped by the codec
and counted (`status()["link"]["rx_bad_signature"]`, `["rx_replayed"]`). The signing state is one
per server, shared by all its connections, and saved to `signing_state_file` every
SAVE_PERIOD_S, at once after a signed write is acted on, and at exit, so neither a new connection nor a restart makes an old frame new again,
and our own signing timestamp never goes back. The unsigned policy decides about unsigned frames:
REJECT drops them all (counted, `["link"]["rx_unsigned_rejected"]`, nothing answered); ACCEPT
answers unsigned reads (heartbeats, parameter reads, introspection) so a parameter screen can show
values. Either way PARAM_SET and COMMAND_LONG must be signed and come from a system id in
`allowed_system_ids`; anything else is refused and counted (`status()["refused_unsigned"]`,
`["refused_sysid"]`). Each station's signing is its own (`status()["clients"]`): under REJECT a
station that sends nothing signed (an unsigned RADIO_STATUS passes the codec) is never served,
nothing at all reaches it; under ACCEPT an unsigned station gets what every station gets and the
answers to its own reads, never the acks and refusals of a signed station's writes.

Flight lock: while the vehicle is armed (vehicle_status) or flightd is flying (control_state
ENTERING / ACTIVE / HOLD) only parameters matching `params_in_flight` (shell globs) may be set;
others are refused with a STATUSTEXT saying why and the unchanged PARAM_VALUE, counted
(`["refused_in_flight"]`) and logged. With `unknown_state_is_flying` (the daemon), a vehicle not
yet heard from counts as flying.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import fnmatch
import functools
import inspect
import math
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from flightd.bus import Bus
from flightd.link.codec import MavCodec, MAVLinkMessage
from flightd.link.signing import SigningConfig, SigningStateKeeper, UnsignedPolicy
from flightd.link.transport import Transport, make_transport
from flightd.link.url import Scheme, parse_url
from flightd.log import get_logger
from flightd.mission.core import MissionState
from flightd.msgs import (
    ControlMode,
    ControlState,
    Detections,
    MissionStatus,
    Odometry,
    OperatorCommand,
    VehicleStatus,
)
from flightd.operator.commands import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    RESULT_NAMES,
    interpret,
)
from flightd.operator.params import ParamInfo, ParamTable, wire_value
from flightd.operator.statustext import chunk
from flightd.operator.tunnel import (
    OP_GET,
    PAYLOAD_REPLY,
    PAYLOAD_REQUEST,
    TUNNEL_PAYLOAD_BYTES,
    TunnelError,
    chunk_body,
    decode_request,
    encode_body,
)
from flightd.record.mcap_log import to_jsonable
from flightd.tracking.core import TrackEstimate

log = get_logger("flightd.operator")

MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6
MAX_CLIENTS = 8  # udpin / tcpin: stations served at once (flightctl, MAVProxy, QGC, scripts ...)
CLIENT_TIMEOUT_S = 10.0  # ... each until this long silent (stations send 1 Hz heartbeats)

# Parameters that may be set in flight by default: detector and depth-fusion tuning and the plan's
# reference acceleration (bounded by LIM_MAX_ACC). Not the gains, limits, policy weights or the
# wall-plane fit, which act on the vehicle directly and can make it unflyable within their ranges.
DEFAULT_PARAMS_IN_FLIGHT = ("DET_*", "YOLO_*", "FUS_*", "CTL_REF_ACC")
FLYING_MODES = (ControlMode.ENTERING, ControlMode.ACTIVE, ControlMode.HOLD)

# MAVFTP (FILE_TRANSFER_PROTOCOL payload): a 12-byte header, then data.
FTP_HEADER_LEN = 12
FTP_PAYLOAD_LEN = 251
FTP_OP_OPEN_FILE_RO = 4
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10

HEARTBEAT_PERIOD_S = 1.0  # MAVLink heartbeat convention: 1 Hz; GCSs drop a component after ~3 s

CONTROL_MODES = list(ControlMode)

CommandHandler = Callable[[dict[str, Any]], object]  # gets the command's parameters by name
Provider = Callable[[], Mapping[str, Any]]  # introspection: a JSON-able dict, computed on request
REPLIES_KEPT = 8  # introspection replies kept for resends of missed chunks (one per console request)

# NAMED_VALUE_FLOAT names (at most 10 characters) and what they carry.
TELEMETRY_NAMES = {
    "ctl_mode": "control mode index (as HEARTBEAT custom_mode)",
    "loop_hz": "control loop rate, Hz",
    "step_idx": "plan step index, -1 when none",
    "pos_n_m": "vehicle position north, m (world NED)",
    "pos_e_m": "vehicle position east, m (world NED)",
    "pos_d_m": "vehicle position down, m (world NED)",
    "det_n": "detections in the latest frame",
    "det_ms": "detector latency of the latest frame, ms",
}


@dataclass(frozen=True, slots=True)
class OperatorServerConfig:
    url: str  # e.g. udpin:127.0.0.1:14560
    system_id: int  # flightd shares the vehicle's system id
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    signing: SigningConfig | None = None
    allowed_system_ids: tuple[int, ...] = (255,)  # ground stations allowed to write when signing is on
    telemetry_rate_hz: float = 4.0
    # Unsigned frames when signing is on (this replaces signing.unsigned): the daemon passes the
    # profile's operator.signing.unsigned; ACCEPT here answers unsigned reads, writes stay signed.
    unsigned: UnsignedPolicy = UnsignedPolicy.ACCEPT
    signing_state_file: str | None = None  # where the signing state is kept; None: not kept
    params_in_flight: tuple[str, ...] = DEFAULT_PARAMS_IN_FLIGHT  # globs of parameter names
    unknown_state_is_flying: bool = False  # no vehicle_status yet: treat as armed
    autopilot_type: int = MAV_AUTOPILOT_GENERIC  # HEARTBEAT.autopilot (see the module doc)


MISSION_STATE_INDEX = {str(m): i for i, m in enumerate(MissionState)}  # telemetry "msn_state"


def mode_index(mode: ControlMode) -> int:
    """HEARTBEAT custom_mode for a control mode."""
    return CONTROL_MODES.index(mode)


class _Everyone:
    """`to=EVERY_CLIENT`: a frame for every station served, not a reply to one."""

    def __repr__(self) -> str:
        return "EVERY_CLIENT"


EVERY_CLIENT: Any = _Everyone()


@dataclass(slots=True)
class _Client:
    """A ground station on a udpin / tcpin link, by the peer key its bytes arrive with."""

    name: str  # host:port, for status and logs
    heard_s: float  # monotonic time of its last good frame
    signed: bool  # its last good frame carried a valid signature
    rx: int = 0  # good frames from it


class OperatorServer:
    """The async shell around ParamTable and commands.interpret on one MAVLink link."""

    INPUTS = (ControlState, Odometry, Detections)
    OUTPUTS = (OperatorCommand,)

    def __init__(
        self,
        config: OperatorServerConfig,
        params: ParamTable,
        bus: Bus,
        now_s: Callable[[], float],
        *,
        handlers: Mapping[str, CommandHandler] | None = None,
        providers: Mapping[str, Provider] | None = None,
    ) -> None:
        self.config = config
        # Introspection providers by name (top, policies, targets ...); registering one is one line.
        self.providers: dict[str, Provider] = dict(providers or {})
        self._replies: collections.OrderedDict[tuple[int, int, int], list[bytes]] = collections.OrderedDict()
        self.params = params
        self.now_s = now_s
        # Commands run here rather than queued, by operator word ("record"); a handler returning an
        # awaitable runs as a task (kept so it is not collected mid-way).
        self.handlers = dict(handlers or {})
        self._handler_tasks: set[asyncio.Task[Any]] = set()
        self.commands = bus.queue("operator_commands")
        self.t_state = bus.topic("control_state", ControlState)
        self.t_odometry = bus.topic("odometry", Odometry)
        self.t_mission = bus.topic("mission_status", MissionStatus)
        self.t_target = bus.topic("target_estimate", TrackEstimate)
        self.t_detections = bus.topic("detections", Detections)
        self.t_vehicle = bus.topic("vehicle_status", VehicleStatus)
        signing = config.signing
        if signing is not None:
            # The codec applies the policy: REJECT drops unsigned frames before they reach handle().
            signing = dataclasses.replace(signing, unsigned=config.unsigned)
        self.codec = MavCodec(config.system_id, config.component_id, signing)
        self.url = parse_url(config.url)
        self.transport: Transport = make_transport(self.url, self._on_bytes)
        self._t0_s = time.monotonic()
        self._mode: ControlMode | None = None
        # udpin / tcpin serve every station heard recently; other schemes have one peer.
        self._routed = self.url.scheme in (Scheme.UDPIN, Scheme.TCPIN)
        self._clients: collections.OrderedDict[Any, _Client] = collections.OrderedDict()
        self._sources: set[tuple[int, int]] = set()  # single-peer links: (system, component) heard
        self._statustext_id = 0
        # Here, not in start(): an unreadable state file refuses start-up with the others
        # (SigningError names the file and how to reset it).
        self.signing_state = SigningStateKeeper(
            config.signing_state_file if config.signing and config.signing_state_file else None, self.codec
        )
        self.counts = {
            "param_requests": 0,
            "param_sets": 0,
            "param_refused": 0,
            "commands": 0,
            "commands_refused": 0,
            "refused_unsigned": 0,
            "refused_sysid": 0,
            "refused_in_flight": 0,
            "introspect_requests": 0,
            "introspect_errors": 0,
            "introspect_bad": 0,
            "clients_dropped": 0,
        }

    # --- life cycle -----------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the link (binds udpin / tcpin at once, so a port clash fails start-up loudly).
        The restored signing state is saved at once: a crash soon after must not let the next start
        reuse the timestamps this one signs with."""
        self.save_signing_state()
        await self.transport.start()
        log.info("operator link open", url=str(self.url), params=len(self.params))

    async def run(self) -> None:
        """Heartbeat, telemetry and state-change announcements until cancelled; start() first."""
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._heartbeat_loop(), name="operator heartbeat")
                tg.create_task(self._telemetry_loop(), name="operator telemetry")
                tg.create_task(self._state_loop(), name="operator statustext")
                tg.create_task(self.signing_state.run(), name="operator signing state")
        finally:
            await self.close()

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            await self.transport.close()
        self.save_signing_state()

    def save_signing_state(self) -> None:
        """Write the signing state now if it changed since the last save (errors are logged)."""
        self.signing_state.save_now()

    async def _heartbeat_loop(self) -> None:
        while True:
            self.send_heartbeat()
            await asyncio.sleep(HEARTBEAT_PERIOD_S)  # wall clock: the convention is the GCS's

    async def _telemetry_loop(self) -> None:
        period_s = 1.0 / self.config.telemetry_rate_hz
        while True:
            await asyncio.sleep(period_s)
            self.send_telemetry()

    async def _state_loop(self) -> None:
        sub = self.t_state.subscribe()
        while True:
            st = await sub.next()
            if st.mode is not self._mode:
                self._mode = st.mode
                self.statustext(MAV_SEVERITY_NOTICE, f"flightd {st.mode}: {st.reason}")
                self.send_heartbeat()  # the new custom_mode at once, not up to a second later

    # --- outgoing -------------------------------------------------------------------------------

    def _send(self, msg: MAVLinkMessage, *, to: Any = EVERY_CLIENT) -> None:
        """Encode `msg` and send it to every station served, or (`to`: a peer key) to that one only."""
        data = self.codec.encode(msg)
        if not self._routed:
            self.transport.send(data)
            return
        if to is not EVERY_CLIENT:
            if to in self._clients:
                self.transport.send_to(data, to)
            return
        self._expire_clients()
        for key in self._clients:
            self.transport.send_to(data, key)

    def _expire_clients(self) -> None:
        now = time.monotonic()
        for key, client in list(self._clients.items()):
            closed = getattr(key, "is_closing", None)  # tcpin: the client's connection
            if now - client.heard_s > CLIENT_TIMEOUT_S or (closed is not None and closed()):
                del self._clients[key]
                if closed is not None:
                    self.codec.forget_stream(key)
                log.info("ground station gone", station=client.name, signed=client.signed)

    def _admit(self, key: Any, peer: Any, signed: bool) -> bool:
        """Note a good frame from `key`; True when that station is new (it gets a heartbeat now)."""
        client = self._clients.get(key)
        now = time.monotonic()
        if client is not None:
            client.heard_s, client.signed = now, signed
            client.rx += 1
            self._clients.move_to_end(key)
            return False
        self._clients[key] = _Client(_peer_name(peer), now, signed, 1)
        while len(self._clients) > MAX_CLIENTS:
            # Make room: the longest-silent unsigned station first, so unsigned input under ACCEPT
            # cannot push a signed station out.
            victim = next((k for k, c in self._clients.items() if not c.signed), next(iter(self._clients)))
            gone = self._clients.pop(victim)
            self.counts["clients_dropped"] += 1
            log.warning("ground station dropped: too many", station=gone.name, max_clients=MAX_CLIENTS)
        log.info("ground station heard", station=_peer_name(peer), signed=signed)
        return key in self._clients

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0_s) * 1000) & 0xFFFFFFFF

    def send_heartbeat(self, *, to: Any = EVERY_CLIENT) -> None:
        st = self.t_state.latest()
        mode = st.mode if st is not None else ControlMode.IDLE
        active = mode in (ControlMode.ENTERING, ControlMode.ACTIVE, ControlMode.HOLD)
        self._send(
            self.codec.mav.heartbeat_encode(
                MAV_TYPE_ONBOARD_CONTROLLER,
                self.config.autopilot_type,
                MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                mode_index(mode),
                MAV_STATE_ACTIVE if active else MAV_STATE_STANDBY,
            ),
            to=to,
        )

    def statustext(self, severity: int, text: str, *, to: Any = EVERY_CLIENT) -> None:
        """One STATUSTEXT, or MAVLink 2 chunks sharing an id when the text is longer than 50;
        to every station, or (`to`) to the one whose request it answers."""
        log.info("operator statustext", text=text)
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for text_id, seq, piece in chunk(text, self._statustext_id):
            self._send(self.codec.mav.statustext_encode(severity, piece, text_id, seq), to=to)

    def telemetry(self) -> dict[str, float]:
        """The values send_telemetry() puts on the wire, from the latest bus messages."""
        out: dict[str, float] = {}
        st = self.t_state.latest()
        out["ctl_mode"] = float(mode_index(st.mode if st is not None else ControlMode.IDLE))
        if st is not None:
            out["loop_hz"] = st.loop_rate_hz
            out["step_idx"] = float(st.step_index)
        odom = self.t_odometry.latest()
        if odom is not None:
            out["pos_n_m"], out["pos_e_m"], out["pos_d_m"] = odom.p_ned_m
        det = self.t_detections.latest()
        if det is not None:
            out["det_n"] = float(len(det.items))
            out["det_ms"] = det.latency_s * 1000.0
        # The mission and the selected target (NAMED_VALUE_FLOAT names are at most 10 characters).
        ms = self.t_mission.latest()
        if ms is not None:
            out["msn_state"] = float(MISSION_STATE_INDEX.get(ms.state, -1))
            if math.isfinite(ms.wall_distance_m):
                out["wall_d_m"] = ms.wall_distance_m
            if math.isfinite(ms.align_error_m):
                out["align_m"] = ms.align_error_m
            out["dist_ref_m"] = ms.distance_ref_m
            out["contact"] = 1.0 if ms.contact else 0.0
        tgt = self.t_target.latest()
        if tgt is not None and tgt.valid:
            out["tgt_id"] = float(tgt.track_id)
            out["tgt_x_m"], out["tgt_y_m"], out["tgt_z_m"] = tgt.p_body_frd_m
        return out

    def send_telemetry(self) -> None:
        t_ms = self._time_boot_ms()
        for name, value in self.telemetry().items():
            self._send(self.codec.mav.named_value_float_encode(t_ms, name.encode(), float(value)))

    def _send_param(self, info: ParamInfo, *, to: Any = EVERY_CLIENT) -> None:
        index = self.params.index(info.name)
        assert index is not None
        value = wire_value(info, self.params.get(info.name))
        self._send(
            self.codec.mav.param_value_encode(
                info.name.encode(), value, info.mav_type, len(self.params), index
            ),
            to=to,
        )

    # --- incoming -------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes, peer: Any) -> None:
        stream = None if self.transport.datagram else peer
        msgs = self.codec.decode(data, datagram=self.transport.datagram, stream=stream)
        if not self._routed:
            for m in msgs:
                source = (m.get_srcSystem(), m.get_srcComponent())
                if source not in self._sources:
                    self._sources.add(source)  # a station just heard learns who we are now
                    self.send_heartbeat()
                self.handle(m)
            return
        # udpin: the sender's address and port; tcpin: its connection.
        key = (peer[0], peer[1]) if self.transport.datagram else peer
        for m in msgs:
            signed = bool(m.get_signed())
            if (
                self.config.signing is not None
                and not signed
                and self.config.unsigned is UnsignedPolicy.REJECT
            ):
                continue  # only RADIO_STATUS gets here unsigned: it serves no station
            if self._admit(key, peer, signed):
                self.send_heartbeat(to=key)  # a station just heard learns who we are now
            self.handle(m, reply_to=key)

    def _for_us(self, m: MAVLinkMessage) -> bool:
        return int(m.target_system) in (0, self.config.system_id) and int(m.target_component) in (
            0,
            self.config.component_id,
        )

    def handle(self, m: MAVLinkMessage, *, reply_to: Any = EVERY_CLIENT) -> None:
        """Answer one decoded message (all replies are sent before this returns), to the station
        `reply_to` (a peer key; single-peer links have just the one)."""
        t = m.get_type()
        to = reply_to
        if t == "PARAM_REQUEST_LIST" and self._for_us(m):
            self.counts["param_requests"] += 1
            for each in self.params:
                self._send_param(each, to=to)
        elif t == "PARAM_REQUEST_READ" and self._for_us(m):
            self.counts["param_requests"] += 1
            index = int(m.param_index)
            found = self.params.at(index) if index >= 0 else self.params.info(_param_id(m.param_id))
            if found is not None:
                self._send_param(found, to=to)
            # An unknown name or index gets no answer: the protocol's clients time out and report it.
        elif t == "PARAM_SET" and self._for_us(m):
            self._param_set(m, to)
        elif t == "COMMAND_LONG" and self._for_us(m):
            self._command_long(m, to)
        elif t == "FILE_TRANSFER_PROTOCOL" and self._for_us(m):
            self._ftp_nak(m, to)
        elif t == "TUNNEL" and int(m.payload_type) == PAYLOAD_REQUEST and self._for_us(m):
            self._introspect(m, to)

    def _introspect(self, m: MAVLinkMessage, to: Any = EVERY_CLIENT) -> None:
        """Answer one TUNNEL request: the provider's reply in chunks, or the chunks asked for again."""
        payload = bytes(m.payload[: min(int(m.payload_length), TUNNEL_PAYLOAD_BYTES)])
        try:
            req = decode_request(payload)
        except TunnelError as e:
            self.counts["introspect_bad"] += 1  # without a request id there is nobody to answer
            log.warning("bad introspection request", error=str(e))
            return
        key = (m.get_srcSystem(), m.get_srcComponent(), req.request_id)
        if req.op == OP_GET:
            self.counts["introspect_requests"] += 1
            chunks = chunk_body(req.request_id, self._reply_body(req.name))
            self._replies[key] = chunks
            self._replies.move_to_end(key)
            while len(self._replies) > REPLIES_KEPT:
                self._replies.popitem(last=False)
            wanted: Any = range(len(chunks))
        else:
            kept = self._replies.get(key)
            if kept is None:
                return  # forgotten: the console repeats the whole request
            chunks, wanted = kept, [i for i in req.indices if i < len(kept)]
        for i in wanted:
            c = chunks[i]
            padded = list(c) + [0] * (TUNNEL_PAYLOAD_BYTES - len(c))
            self._send(
                self.codec.mav.tunnel_encode(
                    m.get_srcSystem(), m.get_srcComponent(), PAYLOAD_REPLY, len(c), padded
                ),
                to=to,
            )

    def _reply_body(self, name: str) -> bytes:
        provider = self.providers.get(name)
        if provider is None:
            self.counts["introspect_errors"] += 1
            have = ", ".join(sorted(self.providers)) or "none"
            return encode_body({"ok": False, "error": f"no provider {name!r} (available: {have})"})
        try:
            data = to_jsonable(dict(provider()))
            return encode_body({"ok": True, "data": data})
        except Exception as e:  # a broken provider is reported to the console; the link keeps serving
            self.counts["introspect_errors"] += 1
            log.warning("introspection provider failed", provider=name, error=str(e))
            return encode_body({"ok": False, "error": f"{name} failed: {type(e).__name__}: {e}"[:2000]})

    def _ftp_nak(self, m: MAVLinkMessage, to: Any = EVERY_CLIENT) -> None:
        """Refuse every MAVFTP request at once. MAVProxy fetches parameters by FTP first and falls
        back to PARAM_REQUEST_LIST only after a timeout, unless the open is refused."""
        header = bytes(m.payload[:FTP_HEADER_LEN])
        if len(header) < FTP_HEADER_LEN:
            return
        seq, session, opcode = struct.unpack_from("<HBB", header)
        error = FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OP_OPEN_FILE_RO else FTP_ERR_UNKNOWN_COMMAND
        reply = struct.pack("<HBBBBBBIB", (seq + 1) & 0xFFFF, session, FTP_OP_NAK, 1, opcode, 0, 0, 0, error)
        payload = list(reply) + [0] * (FTP_PAYLOAD_LEN - len(reply))
        self._send(
            self.codec.mav.file_transfer_protocol_encode(0, m.get_srcSystem(), m.get_srcComponent(), payload),
            to=to,
        )

    def _write_allowed(self, m: MAVLinkMessage) -> str:
        """ "" when this PARAM_SET / COMMAND_LONG may act, else why not (counted)."""
        if self.config.signing is None:
            return ""
        if not m.get_signed():
            self.counts["refused_unsigned"] += 1
            return "unsigned"
        if m.get_srcSystem() not in self.config.allowed_system_ids:
            self.counts["refused_sysid"] += 1
            return f"sysid {m.get_srcSystem()} not allowed"
        return ""

    def flight_lock(self) -> str:
        """ "" when every parameter may be set, else why only the in-flight ones may."""
        st = self.t_state.latest()
        if st is not None and st.mode in FLYING_MODES:
            return f"flightd {st.mode}"
        vs = self.t_vehicle.latest()
        if vs is None:
            return "vehicle state unknown" if self.config.unknown_state_is_flying else ""
        return "vehicle armed" if vs.armed else ""

    def settable_in_flight(self, name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, pat.upper()) for pat in self.config.params_in_flight)

    def _param_set(self, m: MAVLinkMessage, to: Any = EVERY_CLIENT) -> None:
        self.counts["param_sets"] += 1
        name = _param_id(m.param_id)
        info = self.params.info(name)
        if info is None:
            self.counts["param_refused"] += 1
            self.statustext(MAV_SEVERITY_WARNING, f"no param {name}", to=to)
            return  # nothing to echo: the client's wait for this name's PARAM_VALUE fails
        denied = self._write_allowed(m)
        if not denied and self.config.signing is not None:
            # A signed write acted on: its frame must be old on disk before a crash can forget it.
            self.signing_state.save_soon.set()
        lock = "" if denied else self.flight_lock()
        if denied:
            ok, reason = False, f"{name} refused: {denied}"
        elif lock and not self.settable_in_flight(name):
            self.counts["refused_in_flight"] += 1
            ok, reason = False, f"{name} refused in flight: {lock}"
        else:
            ok, reason = self.params.set(name, float(m.param_value))
        if ok:
            log.info("parameter set", name=name, key=info.key, value=self.params.get(name))
            self._send_param(info)  # every station's parameter screen shows the new value
        else:
            self.counts["param_refused"] += 1
            log.warning("parameter refused", name=name, reason=reason)
            self.statustext(MAV_SEVERITY_WARNING, reason, to=to)
            self._send_param(info, to=to)

    def _command_long(self, m: MAVLinkMessage, to: Any = EVERY_CLIENT) -> None:
        self.counts["commands"] += 1
        cmd_id = int(m.command)
        denied = self._write_allowed(m)
        if not denied and self.config.signing is not None:
            # A signed write acted on: its frame must be old on disk before a crash can forget it.
            self.signing_state.save_soon.set()
        if denied:
            result, text = MAV_RESULT_DENIED, f"command {cmd_id} refused: {denied}"
            decision = None
        else:
            params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            decision = interpret(
                cmd_id, params, self.now_s(), source=f"mavlink:{m.get_srcSystem()}", local=self.handlers
            )
            result, text = decision.result, decision.text
            if decision.accepted and decision.command is None:
                result, text = self._run_handler(decision.name, decision.extra, to)
        if decision is not None and result == MAV_RESULT_ACCEPTED:
            if decision.command is not None:
                self.commands.put(decision.command)
            log.info("operator command", command=decision.name, extra=decision.extra)
        else:
            self.counts["commands_refused"] += 1
            if result == MAV_RESULT_UNSUPPORTED:
                # The ACK alone answers a ground station probing what we support.
                log.debug("operator command unsupported", command=cmd_id)
            else:
                log.warning("operator command refused", command=cmd_id, result=RESULT_NAMES.get(result))
                self.statustext(MAV_SEVERITY_WARNING, text, to=to)
        self._send(
            self.codec.mav.command_ack_encode(cmd_id, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()),
            to=to,
        )

    def _run_handler(self, name: str, extra: dict[str, Any], to: Any = EVERY_CLIENT) -> tuple[int, str]:
        try:
            out = self.handlers[name](extra)
        except Exception as e:  # the operator hears why; the link keeps serving
            return MAV_RESULT_FAILED, f"{name} failed: {e}"
        if inspect.isawaitable(out):
            task = asyncio.ensure_future(out)
            self._handler_tasks.add(task)
            task.add_done_callback(functools.partial(self._handler_done, to))
        return MAV_RESULT_ACCEPTED, ""

    def _handler_done(self, to: Any, task: asyncio.Future[Any]) -> None:
        self._handler_tasks.discard(task)  # type: ignore[arg-type]
        if not task.cancelled() and task.exception() is not None:
            self.statustext(MAV_SEVERITY_ERROR, f"command failed: {task.exception()}", to=to)

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        if self._routed:
            self._expire_clients()
        return {
            "url": str(self.url),
            "params": len(self.params),
            **self.counts,
            "clients": [
                {"station": c.name, "signed": c.signed, "rx": c.rx, "age_s": round(now - c.heard_s, 1)}
                for c in self._clients.values()
            ],
            "link": self.codec.stats.as_dict(),
        }


def _peer_name(peer: Any) -> str:
    """host:port of a udpin address or a tcpin connection."""
    if isinstance(peer, tuple):
        return f"{peer[0]}:{peer[1]}"
    name = peer.get_extra_info("peername") if hasattr(peer, "get_extra_info") else None
    return f"{name[0]}:{name[1]}" if name else "?"


def _param_id(raw: Any) -> str:
    """PARAM_*.param_id as text: char[16], NUL-padded or not, bytes or str depending on pymavlink."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()
