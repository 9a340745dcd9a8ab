"""`flightctl`: the operator's console for flightd, over MAVLink.

    flightctl                                               interactive console (default --connect:
                                                            udpout:127.0.0.1:14560, the daemon's operator link)
    flightctl --connect udpout:127.0.0.1:14560 param list --json
    flightctl --connect udpout:127.0.0.1:14560 param set CTL_KP_POS 2.5
    flightctl --connect udpin:127.0.0.1:14550 status        vehicle status on a ground-station port

Commands (the same one-shot and at the interactive prompt):
    status [--json]               vehicle and flightd state (either one answering is success)
    param list [GLOB] [--json]    flightd's parameters, e.g. `param list CTL_*`
    param get NAME [--json]       one parameter
    param set NAME VALUE [--json] change one; refused values print flightd's reason
    engage | abort                start the plan / stop and hold here
    select N                      select target N
    distance M                    standoff distance, metres
    manual on [RATE] | manual off manual distance mode with a distance rate, m/s
    record start | record stop    recording on the daemon
    watch [SECONDS]               print flightd's telemetry (default 5 s; Ctrl-C stops)
    top [SECONDS] [--json]        rate, age, published and dropped of every bus topic; link statistics;
                                  capture-to-setpoint latency per stage (p50, p99, max)
                                  (with SECONDS: a fresh table every second for that long)
    policies | targets            each policy's acceleration and weight / the tracked targets
    introspect NAME [--json]      any introspection provider of the daemon by name
    help                          this list

Exit codes: 0 success; 1 refused, failed, or nothing heard within --timeout; 2 usage error
(unknown command, bad value, bad URL). The interactive console (no command, on a terminal) keeps a
history, completes commands and parameter names and shows flightd's state in a status line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fnmatch
import json
import math
import shlex
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from flightd.latency import latency_text
from flightd.link.codec import MavCodec, MAVLinkMessage
from flightd.link.flavours import mode_name
from flightd.link.modes import MAV_MODE_FLAG_SAFETY_ARMED
from flightd.link.signing import SigningConfig, SigningError, load_key
from flightd.link.transport import Transport, make_transport
from flightd.link.url import Scheme, UrlError, parse_url
from flightd.msgs import Autopilot, ControlMode
from flightd.operator.commands import (
    FLIGHTD_CMD_ABORT,
    FLIGHTD_CMD_ENGAGE,
    FLIGHTD_CMD_MANUAL,
    FLIGHTD_CMD_RECORD,
    FLIGHTD_CMD_SELECT_TARGET,
    FLIGHTD_CMD_SET_STANDOFF,
    MAV_RESULT_ACCEPTED,
    RESULT_NAMES,
)
from flightd.operator.params import (
    MAV_PARAM_TYPE_REAL32,
    MAV_PARAM_TYPE_UINT8,
    TYPE_NAMES,
    shortest_float32_decimal,
    to_float32,
)
from flightd.operator.statustext import Reassembler as TextReassembler
from flightd.operator.tunnel import (
    MAX_RESEND,
    PAYLOAD_REPLY,
    PAYLOAD_REQUEST,
    TUNNEL_PAYLOAD_BYTES,
    Reassembler,
    TunnelError,
    decode_body,
    decode_chunk,
    encode_get,
    encode_resend,
)

MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
GCS_SYSTEM_ID = 255  # QGroundControl's and MAVProxy's default
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER: a ground station

GCS_HEARTBEAT_PERIOD_S = 0.5  # "answer whoever sent last" links need to hear us before they talk
RETRY_PERIOD_S = 0.5  # a request without an answer is sent again this often until --timeout
PARAM_LIST_QUIET_S = 0.3  # a PARAM_REQUEST_LIST stream paused this long is re-asked for its gaps
STATUSTEXT_KEEP = 32  # recent STATUSTEXTs kept for refusal reasons
INTROSPECT_QUIET_S = 0.3  # a reply whose chunks paused this long is asked for its missing ones
TOP_REFRESH_S = 1.0  # `top SECONDS` redraws this often

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
Print = Callable[[str], None]


class UsageError(ValueError):
    """A command line or console line that cannot be run; the message says what is allowed."""


@dataclass(slots=True)
class ParamRow:
    name: str
    value: float | int | bool
    type: str  # REAL32 / INT32 / UINT8 / ...
    index: int
    count: int


def _decode_param_value(value: float, mav_type: int) -> float | int | bool:
    """PARAM_VALUE.param_value as the parameter's type (flightd sends integers C-cast)."""
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return shortest_float32_decimal(value)
    if mav_type == MAV_PARAM_TYPE_UINT8 and value in (0.0, 1.0):
        return bool(value)
    return int(value) if math.isfinite(value) and float(value).is_integer() else value


def _raw_text(raw: Any) -> str:
    """STATUSTEXT.text as sent (a chunk's spaces at its ends belong to the whole text)."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _text(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


class OperatorClient:
    """A ground station on one MAVLink link: finds flightd's component and talks to it."""

    def __init__(
        self, url: str, *, system_id: int = GCS_SYSTEM_ID, signing: SigningConfig | None = None
    ) -> None:
        self.url = url
        self.codec = MavCodec(system_id, GCS_COMPONENT_ID, signing)
        self.transport: Transport = make_transport(parse_url(url), self._on_bytes)
        self.vehicle: dict[str, Any] | None = None
        self.p_ned_m: list[float] | None = None
        self.daemon: tuple[int, int] | None = None  # (system, component) of flightd's operator link
        self.daemon_mode: int | None = None
        self.telemetry: dict[str, float] = {}
        self.params: dict[str, ParamRow] = {}
        self.param_count: int | None = None
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=STATUSTEXT_KEEP)  # (rx number, text)
        self.acks: list[tuple[int, int, int]] = []  # (rx number, command, result)
        self.param_rx: list[tuple[int, str]] = []  # (rx number, name) of every PARAM_VALUE
        self.rx = 0  # messages handled; "received after I sent" is rx > the number at sending
        self._rx_event = asyncio.Event()
        self._beat: asyncio.Task[None] | None = None
        self._request_id = 0
        self._assembly: Reassembler | None = None  # the introspection reply being collected
        self._assembly_error = ""
        self._texts = TextReassembler()

    # --- link -----------------------------------------------------------------------------------

    async def open(self) -> None:
        await self.transport.start()
        self._beat = asyncio.create_task(self._heartbeat_loop(), name="flightctl heartbeat")

    async def close(self) -> None:
        if self._beat is not None:
            self._beat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._beat
        await self.transport.close()

    async def _heartbeat_loop(self) -> None:
        while True:
            self._send(self.codec.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
            await asyncio.sleep(GCS_HEARTBEAT_PERIOD_S)

    def _send(self, msg: MAVLinkMessage) -> None:
        self.transport.send(self.codec.encode(msg))

    def _on_bytes(self, data: bytes, peer: Any) -> None:
        dg = self.transport.datagram
        for m in self.codec.decode(data, datagram=dg, stream=None if dg else peer):
            self._handle(m)

    def _from_daemon(self, m: MAVLinkMessage) -> bool:
        return self.daemon is not None and (m.get_srcSystem(), m.get_srcComponent()) == self.daemon

    def _handle(self, m: MAVLinkMessage) -> None:
        self.rx += 1
        t = m.get_type()
        comp = m.get_srcComponent()
        if t == "HEARTBEAT":
            if comp == 1 and m.autopilot != MAV_AUTOPILOT_INVALID:
                ap = Autopilot.ARDUPILOT if m.autopilot == 3 else Autopilot.PX4
                self.vehicle = {
                    "system": m.get_srcSystem(),
                    "autopilot": str(ap),
                    "mode": mode_name(ap, int(m.custom_mode)),
                    "armed": bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                    "system_status": int(m.system_status),
                }
            elif comp == MAV_COMP_ID_ONBOARD_COMPUTER and m.type == MAV_TYPE_ONBOARD_CONTROLLER:
                self.daemon = (m.get_srcSystem(), comp)
                self.daemon_mode = int(m.custom_mode)
        elif t == "LOCAL_POSITION_NED":
            self.p_ned_m = [round(float(m.x), 3), round(float(m.y), 3), round(float(m.z), 3)]
        elif not self._from_daemon(m):
            pass  # parameters, acks and texts of other components are not flightd's
        elif t == "PARAM_VALUE":
            name = _text(m.param_id)
            mav_type = int(m.param_type)
            row = ParamRow(
                name,
                _decode_param_value(float(m.param_value), mav_type),
                TYPE_NAMES.get(mav_type, str(mav_type)),
                int(m.param_index),
                int(m.param_count),
            )
            self.params[name] = row
            self.param_count = row.count
            self.param_rx.append((self.rx, name))
        elif t == "COMMAND_ACK":
            self.acks.append((self.rx, int(m.command), int(m.result)))
        elif t == "STATUSTEXT":
            # A text longer than 50 characters arrives in MAVLink 2 chunks: keep it once it is whole.
            whole = self._texts.feed(m.get_srcSystem(), comp, int(m.id), int(m.chunk_seq), _raw_text(m.text))
            if whole is not None:
                self.statustexts.append((self.rx, whole.strip()))
        elif t == "NAMED_VALUE_FLOAT":
            self.telemetry[_text(m.name)] = float(m.value)
        elif t == "TUNNEL" and int(m.payload_type) == PAYLOAD_REPLY and self._assembly is not None:
            try:
                self._assembly.add(decode_chunk(bytes(m.payload[: int(m.payload_length)])))
            except TunnelError as e:
                self._assembly_error = str(e)
        self._rx_event.set()

    async def wait(
        self, pred: Callable[[], Any], timeout_s: float, resend: Callable[[], None] | None = None
    ) -> Any:
        """pred()'s first truthy value within timeout_s, else None; `resend` runs every RETRY_PERIOD_S."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        next_send = loop.time()
        while True:
            result = pred()
            if result:
                return result
            now = loop.time()
            if now >= deadline:
                return None
            if resend is not None and now >= next_send:
                resend()
                next_send = now + RETRY_PERIOD_S
            wake = min(deadline, next_send) if resend is not None else deadline
            self._rx_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(wake - now, 0.0)):
                    await self._rx_event.wait()

    # --- flightd --------------------------------------------------------------------------------

    async def find_daemon(self, timeout_s: float) -> bool:
        return bool(await self.wait(lambda: self.daemon is not None, timeout_s))

    def _target(self) -> tuple[int, int]:
        if self.daemon is None:
            raise RuntimeError("find_daemon() first")
        return self.daemon

    async def param_list(self, timeout_s: float) -> list[ParamRow] | None:
        """Every parameter, by index; None when the list did not complete within timeout_s."""
        sysid, comp = self._target()
        self.params.clear()
        self.param_count = None
        self._send(self.codec.mav.param_request_list_encode(sysid, comp))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s

        def complete() -> bool:
            return self.param_count is not None and self._missing() == []

        while not complete() and loop.time() < deadline:
            if await self.wait(complete, min(PARAM_LIST_QUIET_S, max(deadline - loop.time(), 0.0))):
                break
            if self.param_count is None:
                self._send(self.codec.mav.param_request_list_encode(sysid, comp))
            else:
                for i in self._missing():
                    self._send(self.codec.mav.param_request_read_encode(sysid, comp, b"", i))
        if not complete():
            return None
        return sorted(self.params.values(), key=lambda r: r.index)

    def _missing(self) -> list[int]:
        have = {r.index for r in self.params.values()}
        return [i for i in range(self.param_count or 0) if i not in have]

    def _param_after(self, name: str, seen: int) -> ParamRow | None:
        for rx, n in reversed(self.param_rx):
            if rx <= seen:
                return None
            if n == name:
                return self.params[name]
        return None

    async def param_get(self, name: str, timeout_s: float) -> ParamRow | None:
        sysid, comp = self._target()
        seen = self.rx
        return await self.wait(  # type: ignore[no-any-return]
            lambda: self._param_after(name, seen),
            timeout_s,
            lambda: self._send(self.codec.mav.param_request_read_encode(sysid, comp, name.encode(), -1)),
        )

    def _refusal_after(self, prefix: str, seen: int) -> str:
        for rx, text in reversed(self.statustexts):
            if rx <= seen:
                break
            if text.startswith(prefix):
                return text
        return ""

    async def param_set(
        self, row: ParamRow, value: float, timeout_s: float
    ) -> tuple[bool, ParamRow | None, str]:
        """(accepted, the value flightd reports, reason when refused)."""
        sysid, comp = self._target()
        mav_type = next((k for k, v in TYPE_NAMES.items() if v == row.type), MAV_PARAM_TYPE_REAL32)
        seen = self.rx
        msg = self.codec.mav.param_set_encode(sysid, comp, row.name.encode(), float(value), mav_type)
        answer = await self.wait(
            lambda: self._param_after(row.name, seen), timeout_s, lambda: self._send(msg)
        )
        if answer is None:
            return False, None, f"no answer from flightd for {row.name} within {timeout_s:g} s"
        reason = self._refusal_after(f"{row.name} ", seen) or self._refusal_after(f"{row.name}=", seen)
        expected = to_float32(value) if mav_type == MAV_PARAM_TYPE_REAL32 else float(value)
        got = float(answer.value)
        same = (to_float32(got) if mav_type == MAV_PARAM_TYPE_REAL32 else got) == expected
        if same and not reason:
            return True, answer, ""
        return False, answer, reason or f"{row.name} refused: flightd kept {answer.value}"

    async def command(self, cmd_id: int, params: tuple[float, ...], timeout_s: float) -> tuple[int, str]:
        """(MAV_RESULT, flightd's reason when not accepted); result -1 when nothing answered."""
        sysid, comp = self._target()
        p = [*params, *([0.0] * (7 - len(params)))]
        seen = self.rx
        confirmation = 0

        def send() -> None:
            nonlocal confirmation
            self._send(self.codec.mav.command_long_encode(sysid, comp, cmd_id, confirmation % 256, *p))
            confirmation += 1

        def acked() -> tuple[int, int, int] | None:
            return next((a for a in reversed(self.acks) if a[0] > seen and a[1] == cmd_id), None)

        ack = await self.wait(acked, timeout_s, send)
        if ack is None:
            return -1, f"no COMMAND_ACK from flightd within {timeout_s:g} s"
        result = ack[2]
        text = "" if result == MAV_RESULT_ACCEPTED else self._latest_text_after(seen)
        return result, text

    def _latest_text_after(self, seen: int) -> str:
        for rx, text in reversed(self.statustexts):
            if rx > seen:
                return text
        return ""

    async def introspect(self, name: str, timeout_s: float) -> tuple[dict[str, Any] | None, str]:
        """(the provider's dict, "") or (None, why not): unknown provider, corrupt or no reply.

        The whole request is repeated every RETRY_PERIOD_S until a first chunk arrives; after that,
        whenever the chunks pause for INTROSPECT_QUIET_S, the missing ones are asked for again."""
        sysid, comp = self._target()
        self._request_id = (self._request_id + 1) & 0xFFFF
        asm = self._assembly = Reassembler(self._request_id)
        self._assembly_error = ""
        get = encode_get(self._request_id, name)

        def send(payload: bytes) -> None:
            padded = list(payload) + [0] * (TUNNEL_PAYLOAD_BYTES - len(payload))
            self._send(self.codec.mav.tunnel_encode(sysid, comp, PAYLOAD_REQUEST, len(payload), padded))

        def done() -> bool:
            return asm.complete or bool(self._assembly_error)

        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            while not done() and loop.time() < deadline:
                missing = asm.missing()
                if asm.count is None:
                    send(get)
                else:
                    for i in range(0, len(missing), MAX_RESEND):
                        send(encode_resend(asm.request_id, missing[i : i + MAX_RESEND]))
                wait_s = RETRY_PERIOD_S if asm.count is None else INTROSPECT_QUIET_S
                while not done() and loop.time() < deadline:
                    before = len(asm.missing()), asm.count
                    await self.wait(done, min(wait_s, max(deadline - loop.time(), 0.0)))
                    if (len(asm.missing()), asm.count) == before:
                        break  # quiet: ask again for what is missing
        finally:
            self._assembly = None
        if self._assembly_error:
            return None, f"corrupt reply from flightd: {self._assembly_error}"
        if not asm.complete:
            got = f"{asm.count - len(asm.missing())} of {asm.count} chunks" if asm.count else "nothing"
            return None, f"no complete reply from flightd for {name!r} within {timeout_s:g} s ({got})"
        try:
            reply = decode_body(asm.body())
        except TunnelError as e:
            return None, f"corrupt reply from flightd: {e}"
        if not reply.get("ok"):
            return None, str(reply.get("error", "refused"))
        data = reply.get("data")
        return (data if isinstance(data, dict) else {"value": data}), ""

    def mode(self) -> str:
        modes = list(ControlMode)
        m = self.daemon_mode
        return str(modes[m]) if m is not None and 0 <= m < len(modes) else "unknown"

    def status_line(self) -> str:
        if self.daemon is None:
            return f"flightd: not heard on {self.url}"
        tel = self.telemetry
        parts = [f"flightd {self.daemon[0]}: {self.mode()}"]
        if "loop_hz" in tel:
            parts.append(f"loop {tel['loop_hz']:.0f} Hz")
        if "step_idx" in tel:
            parts.append(f"step {tel['step_idx']:.0f}")
        if all(k in tel for k in ("pos_n_m", "pos_e_m", "pos_d_m")):
            parts.append(f"NED [{tel['pos_n_m']:.2f} {tel['pos_e_m']:.2f} {tel['pos_d_m']:.2f}] m")
        if "det_n" in tel:
            parts.append(f"detections {tel['det_n']:.0f}")
        return " | ".join(parts)

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.vehicle is not None:
            out["vehicle"] = self.vehicle
        if self.p_ned_m is not None:
            out["p_ned_m"] = self.p_ned_m
        if self.daemon is not None:
            out["flightd"] = {
                "system": self.daemon[0],
                "state": self.daemon_mode,
                "mode": self.mode(),
                "telemetry": {k: round(v, 4) for k, v in sorted(self.telemetry.items())},
            }
        out["link"] = {
            "url": self.url,
            "rx_messages": self.codec.stats.rx_messages,
            "rx_errors": self.codec.stats.rx_errors,
        }
        return out


# --- commands --------------------------------------------------------------------------------------

PARAM_SUBCOMMANDS = ("list", "get", "set")
COMMANDS = (
    "status",
    "param",
    "engage",
    "abort",
    "select",
    "distance",
    "manual",
    "record",
    "watch",
    "top",
    "policies",
    "targets",
    "introspect",
    "help",
)
USAGE = {
    "status": "status [--json]",
    "param": "param list [GLOB] | param get NAME | param set NAME VALUE",
    "engage": "engage",
    "abort": "abort",
    "select": "select N",
    "distance": "distance METRES",
    "manual": "manual on [RATE_MPS] | manual off",
    "record": "record start | record stop",
    "watch": "watch [SECONDS]",
    "top": "top [SECONDS] [--json]",
    "policies": "policies [--json]",
    "targets": "targets [--json]",
    "introspect": "introspect NAME [--json]",
    "help": "help",
}


@dataclass(slots=True)
class Context:
    client: OperatorClient
    timeout_s: float
    out: Print
    err: Print
    json: bool = False


def _number(word: str, what: str) -> float:
    try:
        x = float(word)
    except ValueError:
        raise UsageError(f"{what} {word!r} is not a number") from None
    if not math.isfinite(x):
        raise UsageError(f"{what} {word!r} must be finite")
    return x


def _arity(words: list[str], lo: int, hi: int) -> None:
    n = len(words) - 1
    if not lo <= n <= hi:
        raise UsageError(f"usage: {USAGE[words[0]]}")


def parse_param_value(row: ParamRow, word: str) -> float:
    """VALUE as the parameter's type wants it; UsageError naming the type when it does not fit."""
    if row.type == "UINT8" and word.lower() in ("on", "true", "yes", "off", "false", "no"):
        return 1.0 if word.lower() in ("on", "true", "yes") else 0.0
    x = _number(word, f"value for {row.name} ({row.type})")
    if row.type != "REAL32" and not x.is_integer():
        raise UsageError(f"value for {row.name} ({row.type}) must be an integer, is {word!r}")
    return x


async def _daemon(ctx: Context) -> bool:
    if await ctx.client.find_daemon(ctx.timeout_s):
        return True
    ctx.err(f"flightctl: flightd not heard on {ctx.client.url} within {ctx.timeout_s:g} s")
    return False


def _emit(ctx: Context, obj: Any, text: str, ok: bool = True) -> None:
    """JSON on stdout; text on stdout, or on stderr when it reports a refusal."""
    if ctx.json:
        ctx.out(json.dumps(obj))
    else:
        (ctx.out if ok else ctx.err)(text)


async def run_command(ctx: Context, words: list[str]) -> int:
    """Run one command line (already split); the exit code. Usage problems raise UsageError."""
    if not words:
        raise UsageError("no command; try help")
    name = words[0]
    if name not in COMMANDS:
        raise UsageError(f"unknown command {name!r}; commands: {', '.join(COMMANDS)}")
    if name == "help":
        ctx.out("\n".join(f"  {USAGE[c]}" for c in COMMANDS))
        return EXIT_OK
    if name == "status":
        _arity(words, 0, 0)
        return await _status(ctx)
    if name == "param":
        return await _param(ctx, words)
    if name == "watch":
        _arity(words, 0, 1)
        seconds = _number(words[1], "watch duration") if len(words) > 1 else 5.0
        return await _watch(ctx, seconds)
    if name == "top":
        _arity(words, 0, 1)
        seconds = _number(words[1], "top duration") if len(words) > 1 else 0.0
        return await _top(ctx, seconds)
    if name in ("policies", "targets", "introspect"):
        if name == "introspect":
            _arity(words, 1, 1)
            if not words[1] or len(words[1].encode()) > 60:
                raise UsageError("introspect NAME: a provider name of 1 to 60 bytes")
        else:
            _arity(words, 0, 0)
        return await _introspect(ctx, words[1] if name == "introspect" else name)
    cmd_id, params = _operator_command(words)
    if not await _daemon(ctx):
        return EXIT_FAILED
    result, text = await ctx.client.command(cmd_id, params, ctx.timeout_s)
    ok = result == MAV_RESULT_ACCEPTED
    label = RESULT_NAMES.get(result, "NO ANSWER" if result < 0 else str(result))
    line = " ".join(words)
    _emit(
        ctx,
        {"command": line, "result": label, "accepted": ok, "reason": text},
        f"{line}: {label}" + (f" ({text})" if text else ""),
        ok,
    )
    return EXIT_OK if ok else EXIT_FAILED


def _operator_command(words: list[str]) -> tuple[int, tuple[float, ...]]:
    name = words[0]
    if name in ("engage", "abort"):
        _arity(words, 0, 0)
        return (FLIGHTD_CMD_ENGAGE if name == "engage" else FLIGHTD_CMD_ABORT), ()
    if name == "select":
        _arity(words, 1, 1)
        n = _number(words[1], "target index")
        if not n.is_integer() or n < 0:
            raise UsageError(f"target index must be a whole number >= 0, is {words[1]!r}")
        return FLIGHTD_CMD_SELECT_TARGET, (n,)
    if name == "distance":
        _arity(words, 1, 1)
        d = _number(words[1], "distance")
        if d <= 0:
            raise UsageError(f"distance must be positive (metres), is {words[1]!r}")
        return FLIGHTD_CMD_SET_STANDOFF, (d,)
    if name == "manual":
        _arity(words, 1, 2)
        if words[1] == "on":
            rate = _number(words[2], "distance rate") if len(words) > 2 else 0.0
            return FLIGHTD_CMD_MANUAL, (1.0, rate)
        if words[1] == "off" and len(words) == 2:
            return FLIGHTD_CMD_MANUAL, (0.0, 0.0)
        raise UsageError(f"usage: {USAGE['manual']}")
    # record
    _arity(words, 1, 1)
    if words[1] not in ("start", "stop"):
        raise UsageError(f"usage: {USAGE['record']}")
    return FLIGHTD_CMD_RECORD, (1.0 if words[1] == "start" else 0.0,)


async def _status(ctx: Context) -> int:
    c = ctx.client
    await c.wait(
        lambda: (
            (c.vehicle is not None and c.p_ned_m is not None)
            or (c.daemon is not None and "ctl_mode" in c.telemetry)
        ),
        ctx.timeout_s,
    )
    result = c.status()
    ok = "vehicle" in result or "flightd" in result
    if ctx.json:
        ctx.out(json.dumps(result))
    if not ok:
        ctx.err(f"flightctl: nothing heard on {c.url} within {ctx.timeout_s:g}s")
        return EXIT_FAILED
    if not ctx.json:
        if "vehicle" in result:
            v = result["vehicle"]
            ctx.out(
                f"vehicle {v['system']} ({v['autopilot']}): mode {v['mode']}, "
                f"{'armed' if v['armed'] else 'disarmed'}, position NED {result.get('p_ned_m')}"
            )
        if "flightd" in result:
            ctx.out(c.status_line())
    return EXIT_OK


def _row_text(r: ParamRow) -> str:
    return f"{r.name:<16} {r.value!s:>12}  {r.type}"


async def _param(ctx: Context, words: list[str]) -> int:
    if len(words) < 2 or words[1] not in PARAM_SUBCOMMANDS:
        raise UsageError(f"usage: {USAGE['param']}")
    sub = words[1]
    if sub == "list" and len(words) > 3:
        raise UsageError("usage: param list [GLOB]")
    if sub == "get" and len(words) != 3:
        raise UsageError("usage: param get NAME")
    if sub == "set" and len(words) != 4:
        raise UsageError("usage: param set NAME VALUE")
    if not await _daemon(ctx):
        return EXIT_FAILED
    c = ctx.client
    if sub == "list":
        rows = await c.param_list(ctx.timeout_s)
        if rows is None:
            ctx.err(f"flightctl: parameter list from flightd incomplete within {ctx.timeout_s:g} s")
            return EXIT_FAILED
        pattern = words[2].upper() if len(words) > 2 else "*"
        rows = [r for r in rows if fnmatch.fnmatchcase(r.name, pattern)]
        _emit(ctx, [asdict(r) for r in rows], "\n".join(_row_text(r) for r in rows) or "(no match)")
        return EXIT_OK
    name = words[2].upper()
    row = await c.param_get(name, ctx.timeout_s)
    if row is None:
        ctx.err(f"flightctl: flightd has no parameter {name!r} (no answer within {ctx.timeout_s:g} s)")
        return EXIT_FAILED
    if sub == "get":
        _emit(ctx, asdict(row), _row_text(row))
        return EXIT_OK
    value = parse_param_value(row, words[3])
    ok, answer, reason = await c.param_set(row, value, ctx.timeout_s)
    shown = answer.value if answer is not None else None
    _emit(
        ctx,
        {"name": name, "requested": value, "value": shown, "accepted": ok, "reason": reason},
        f"{name} = {shown}" if ok else f"flightctl: {reason}",
        ok,
    )
    return EXIT_OK if ok else EXIT_FAILED


async def _introspect(ctx: Context, name: str) -> int:
    if not await _daemon(ctx):
        return EXIT_FAILED
    data, error = await ctx.client.introspect(name, ctx.timeout_s)
    if data is None:
        if error.startswith("no provider"):
            error = f"{name}: not available from this flightd ({error})"
        _emit(ctx, {"provider": name, "ok": False, "error": error}, f"flightctl: {error}", ok=False)
        return EXIT_FAILED
    if ctx.json:
        ctx.out(json.dumps(data))
    elif name == "top":
        ctx.out(top_text(data))
    else:
        ctx.out(json.dumps(data, indent=2, sort_keys=True))
    return EXIT_OK


async def _top(ctx: Context, seconds: float) -> int:
    """One table, or with SECONDS a fresh one every TOP_REFRESH_S for that long."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while True:
        rc = await _introspect(ctx, "top")
        if rc != EXIT_OK or loop.time() + TOP_REFRESH_S > end:
            return rc
        await asyncio.sleep(TOP_REFRESH_S)
        if not ctx.json:
            ctx.out("")


def _cell(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def top_text(data: dict[str, Any]) -> str:
    """`top` as a table of topics (PX4 `uorb top` style) and the link counters below it."""
    lines = [f"{'TOPIC':<22} {'RATE Hz':>9} {'AGE s':>8} {'#MSG':>9} {'#LOST':>7}"]
    for row in data.get("topics", []):
        lines.append(
            f"{row.get('name', '?')!s:<22} {_cell(row.get('rate_hz'), '9.1f')} "
            f"{_cell(row.get('age_s'), '8.3f')} {_cell(row.get('published'), '9d')} "
            f"{_cell(row.get('dropped'), '7d')}"
        )
    for section in ("link", "operator_link"):
        stats = data.get(section)
        if isinstance(stats, dict) and stats:
            lines.append("")
            lines.append(f"{section}:")
            lines.extend(f"  {k:<20} {v}" for k, v in stats.items() if not isinstance(v, dict | list))
            for c in stats.get("clients", []):  # the operator link's ground stations
                if isinstance(c, dict):
                    signed = "signed" if c.get("signed") else "unsigned"
                    lines.append(
                        f"  station {c.get('station')!s:<21} {signed:<8} rx {c.get('rx')} age {c.get('age_s')} s"
                    )
    latency = data.get("latency")
    if isinstance(latency, dict) and latency.get("stages"):
        lines.append("")
        lines.append(latency_text(latency))
    return "\n".join(lines)


async def _watch(ctx: Context, seconds: float) -> int:
    if not await _daemon(ctx):
        return EXIT_FAILED
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        ctx.out(json.dumps(ctx.client.status()) if ctx.json else ctx.client.status_line())
        await asyncio.sleep(min(1.0, max(end - loop.time(), 0.0)))
    return EXIT_OK


# --- interactive -----------------------------------------------------------------------------------


def completions(param_names: list[str]) -> dict[str, Any]:
    """The nested completion table of the interactive console."""
    names = {n: None for n in param_names}
    return {
        "status": None,
        "param": {"list": names, "get": names, "set": names},
        "engage": None,
        "abort": None,
        "select": None,
        "distance": None,
        "manual": {"on": None, "off": None},
        "record": {"start": None, "stop": None},
        "watch": None,
        "top": None,
        "policies": None,
        "targets": None,
        "introspect": {"top": None, "policies": None, "targets": None},
        "help": None,
        "quit": None,
    }


def _history(path: Path) -> Any:
    """A FileHistory at `path`; in memory when it cannot be written (a read-only home)."""
    from prompt_toolkit.history import FileHistory, InMemoryHistory

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch(exist_ok=True)
    except OSError:
        return InMemoryHistory()
    return FileHistory(str(path))


async def interactive(ctx: Context, history_path: Path) -> int:
    from prompt_toolkit import PromptSession
    from prompt_toolkit.completion import NestedCompleter
    from prompt_toolkit.patch_stdout import patch_stdout

    c = ctx.client
    names: list[str] = []
    if await c.find_daemon(ctx.timeout_s):
        rows = await c.param_list(ctx.timeout_s)
        names = [r.name for r in rows or []]
    else:
        ctx.err(f"flightd not heard on {c.url} yet; commands will wait for it (help lists them)")
    session: PromptSession[str] = PromptSession(
        history=_history(history_path),
        completer=NestedCompleter.from_nested_dict(completions(names)),
        bottom_toolbar=c.status_line,
        refresh_interval=0.5,
    )
    with patch_stdout():
        while True:
            try:
                line = await session.prompt_async("flightctl> ")
            except KeyboardInterrupt:
                continue
            except EOFError:
                return EXIT_OK
            try:
                words = shlex.split(line)
            except ValueError as e:
                ctx.err(f"cannot parse the line: {e}")
                continue
            if not words:
                continue
            if words[0] in ("quit", "exit"):
                return EXIT_OK
            ctx.json = "--json" in words
            words = [w for w in words if w != "--json"]
            try:
                await run_command(ctx, words)
            except UsageError as e:
                ctx.err(str(e))
            except KeyboardInterrupt:
                ctx.err("interrupted")


# --- entry point -----------------------------------------------------------------------------------


def console_url(operator_url: str) -> str:
    """The URL a console on this machine uses to reach a daemon serving `operator_url`: a listening
    link is connected to (on loopback when it listens on every address), a connecting one listened for."""
    u = parse_url(operator_url)
    host = "127.0.0.1" if u.host in ("", "0.0.0.0") else u.host
    if u.scheme is Scheme.UDPIN:
        return f"udpout:{host}:{u.port}"
    if u.scheme is Scheme.TCPIN:
        return f"tcp:{host}:{u.port}"
    if u.scheme is Scheme.UDPOUT:
        return f"udpin:0.0.0.0:{u.port}"
    if u.scheme is Scheme.TCP:
        return f"tcpin:0.0.0.0:{u.port}"
    return operator_url


def default_connect() -> str:
    """flightctl's default --connect: the operator link of the default profile (not 14550, the
    autopilot's ground-station port)."""
    from flightd.config import OperatorSection

    return console_url(OperatorSection().url)


def parser() -> argparse.ArgumentParser:
    from flightd.cli import OneLineParser

    ap = OneLineParser(
        prog="flightctl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--connect",
        default=default_connect(),
        help="MAVLink URL (default: %(default)s, the daemon's operator link in the default profile)",
    )
    ap.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for an answer")
    ap.add_argument("--key", help="MAVLink 2 signing key file (raw, hex or passphrase; mode 600)")
    ap.add_argument("--sysid", type=int, default=GCS_SYSTEM_ID, help="our system id (default %(default)s)")
    ap.add_argument("--json", action="store_true", help="machine-readable output")
    ap.add_argument(
        "--history", default=str(Path.home() / ".flightctl_history"), help="interactive history file"
    )
    ap.add_argument("words", nargs=argparse.REMAINDER, help="command and its arguments (see above)")
    return ap


async def _main(args: argparse.Namespace, words: list[str], signing: SigningConfig | None) -> int:
    client = OperatorClient(args.connect, system_id=args.sysid, signing=signing)
    try:
        await client.open()
    except OSError as e:
        print(f"flightctl: cannot open {args.connect}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    ctx = Context(client, args.timeout, print, lambda s: print(s, file=sys.stderr), args.json)
    try:
        if not words:
            return await interactive(ctx, Path(args.history))
        return await run_command(ctx, words)
    finally:
        await client.close()


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    words = [w for w in args.words if w != "--json"]
    args.json = args.json or len(words) != len(args.words)
    from flightd.schema import one_line, quote

    if words and words[0] not in COMMANDS:
        print(
            f"flightctl: unknown command {quote(words[0])}; commands: {', '.join(COMMANDS)}", file=sys.stderr
        )
        return EXIT_USAGE
    if not words and not sys.stdin.isatty():
        words = ["status"]  # scripts that ran plain `flightctl` got the status, and still do
    if not math.isfinite(args.timeout) or args.timeout <= 0:
        print(
            f"flightctl: --timeout must be a positive number of seconds, is {args.timeout}", file=sys.stderr
        )
        return EXIT_USAGE
    if not 1 <= args.sysid <= 255:
        print(f"flightctl: --sysid must be in [1, 255], is {args.sysid}", file=sys.stderr)
        return EXIT_USAGE
    try:
        parse_url(args.connect)
    except UrlError as e:
        print(one_line(f"flightctl: --connect {e}"), file=sys.stderr)
        return EXIT_USAGE
    signing = None
    if args.key:
        from flightd.schema import ConfigError, check_readable_file

        try:
            check_readable_file(args.key)  # a directory or FIFO is refused before it is read
            signing = SigningConfig(key=load_key(args.key))
        except (ConfigError, SigningError, OSError) as e:
            print(one_line(f"flightctl: --key {e}"), file=sys.stderr)
            return EXIT_USAGE
    try:
        return asyncio.run(_main(args, words, signing))
    except UsageError as e:
        print(one_line(f"flightctl: {e}"), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
