"""OperatorServer on loopback against a plain pymavlink ground station (not flightd's own codec)."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from flightd.bus import Bus
from flightd.config import Profile
from flightd.link.signing import SigningConfig, signing_timestamp_now
from flightd.msgs import ControlMode, ControlState, OperatorCommandKind
from flightd.operator.commands import (
    FLIGHTD_CMD_ENGAGE,
    FLIGHTD_CMD_RECORD,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
)
from flightd.operator.params import ParamTable
from flightd.operator.server import (
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_TYPE_ONBOARD_CONTROLLER,
    OperatorServer,
    OperatorServerConfig,
    mode_index,
)

SYSID = 1
COMP = MAV_COMP_ID_ONBOARD_COMPUTER
KEY = bytes(range(32))
ANSWER_TIMEOUT_S = 5.0  # loopback answers take milliseconds; this only bounds a broken test


class GroundStation(asyncio.DatagramProtocol):
    """pymavlink encoder/decoder on a UDP socket, keeping every message it hears."""

    def __init__(self, system_id: int = 255, key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
        self.heard: list[Any] = []
        self._event = asyncio.Event()
        self._tr: asyncio.DatagramTransport | None = None
        self._peer: tuple[str, int] | None = None

    async def open(self, port: int) -> None:
        loop = asyncio.get_running_loop()
        self._tr, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._peer = ("127.0.0.1", port)

    def close(self) -> None:
        if self._tr is not None:
            self._tr.close()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.heard.append(m)
        self._event.set()

    def send(self, msg: Any) -> None:
        assert self._tr is not None and self._peer is not None
        self._tr.sendto(bytes(msg.pack(self.mav)), self._peer)

    def mark(self) -> int:
        return len(self.heard)

    async def expect(self, kind: str, pred: Callable[[Any], bool] = lambda m: True, *, after: int = 0) -> Any:
        async with asyncio.timeout(ANSWER_TIMEOUT_S):
            while True:
                for m in self.heard[after:]:
                    if m.get_type() == kind and pred(m):
                        return m
                self._event.clear()
                await self._event.wait()

    def since(self, mark: int, kind: str) -> list[Any]:
        return [m for m in self.heard[mark:] if m.get_type() == kind]


def _pid(m: Any) -> str:
    raw = m.param_id
    return (raw.decode() if isinstance(raw, bytes) else str(raw)).split("\x00")[0]


@contextlib.asynccontextmanager
async def running(server: OperatorServer) -> AsyncIterator[OperatorServer]:
    """Start `server` and run it until the block ends."""
    await server.start()
    task = asyncio.create_task(server.run())
    try:
        yield server
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@contextlib.asynccontextmanager
async def serving(
    port: int, *, handlers: dict[str, Any] | None = None, **cfg: Any
) -> AsyncIterator[tuple[OperatorServer, Bus, ParamTable]]:
    """An operator server on `port` (OperatorServerConfig fields in `cfg`), run until the block ends."""
    bus = Bus()
    table = ParamTable(Profile())
    config = OperatorServerConfig(f"udpin:127.0.0.1:{port}", SYSID, **{"telemetry_rate_hz": 20.0, **cfg})
    server = OperatorServer(config, table, bus, lambda: 42.0, handlers=handlers)
    async with running(server):
        yield server, bus, table


async def _hello(gs: GroundStation) -> None:
    """udpin answers whoever sent last: announce ourselves, then wait for flightd's heartbeat."""
    gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
    await gs.expect("HEARTBEAT", lambda m: m.get_srcComponent() == COMP)


async def test_param_list_sends_every_parameter_with_index_and_count(
    station: tuple[GroundStation, int],
) -> None:
    gs, port = station
    async with serving(port) as (_, _, table):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.param_request_list_encode(SYSID, COMP))
        last = len(table) - 1
        await gs.expect("PARAM_VALUE", lambda m: m.param_index == last, after=mark)
        values = gs.since(mark, "PARAM_VALUE")
        assert [v.param_index for v in values] == list(range(len(table)))
        assert {v.param_count for v in values} == {len(table)}
        assert [_pid(v) for v in values] == table.names()
        kp = next(v for v in values if _pid(v) == "CTL_KP_POS")
        assert kp.param_value == pytest.approx(2.0) and kp.param_type == mavlink.MAV_PARAM_TYPE_REAL32


async def test_param_set_then_read_back_by_name_and_index(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port) as (server, _, table):
        applied: list[tuple[str, Any]] = []
        table.on_change(lambda key, value: applied.append((key, value)))
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 3.25, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = await gs.expect("PARAM_VALUE", lambda m: _pid(m) == "CTL_KP_POS", after=mark)
        assert echo.param_value == pytest.approx(3.25)
        assert applied == [("control.gains.kp_pos", 3.25)]
        assert table.config.control.gains.kp_pos == 3.25

        mark = gs.mark()
        gs.send(gs.mav.param_request_read_encode(SYSID, COMP, b"CTL_KP_POS", -1))
        by_name = await gs.expect("PARAM_VALUE", after=mark)
        index = table.index("CTL_KP_POS")
        mark = gs.mark()
        gs.send(gs.mav.param_request_read_encode(SYSID, COMP, b"", index))
        by_index = await gs.expect("PARAM_VALUE", after=mark)
        assert (_pid(by_name), by_name.param_value) == ("CTL_KP_POS", pytest.approx(3.25))
        assert (_pid(by_index), by_index.param_index) == ("CTL_KP_POS", index)
        assert server.status()["param_refused"] == 0


async def test_refused_set_sends_the_reason_and_the_old_value(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port) as (server, _, table):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.param_set_encode(SYSID, COMP, b"LIM_MAX_ACC", 99.0, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = await gs.expect("PARAM_VALUE", lambda m: _pid(m) == "LIM_MAX_ACC", after=mark)
        assert echo.param_value == pytest.approx(3.0)
        text = gs.since(mark, "STATUSTEXT")
        assert any("LIM_MAX_ACC" in t.text and "outside" in t.text for t in text)
        assert table.get("LIM_MAX_ACC") == 3.0
        assert server.status()["param_refused"] == 1


async def test_messages_for_other_components_are_ignored(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.param_request_list_encode(SYSID, 1))  # the autopilot's, not ours
        gs.send(gs.mav.param_request_read_encode(SYSID, COMP, b"CTL_KP_POS", -1))
        await gs.expect("PARAM_VALUE", after=mark)
        # Loopback keeps order: had the first request been answered, its values would come first.
        assert [_pid(m) for m in gs.since(mark, "PARAM_VALUE")] == ["CTL_KP_POS"]


async def test_engage_is_accepted_and_queued(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port) as (_, bus, _):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.command_long_encode(SYSID, COMP, FLIGHTD_CMD_ENGAGE, 0, 0, 0, 0, 0, 0, 0, 0))
        ack = await gs.expect("COMMAND_ACK", after=mark)
        assert (ack.command, ack.result) == (FLIGHTD_CMD_ENGAGE, MAV_RESULT_ACCEPTED)
        assert (ack.target_system, ack.target_component) == (255, 190)
        cmd = bus.queue("operator_commands").get_nowait()
        assert cmd is not None and cmd.kind is OperatorCommandKind.ENGAGE and cmd.t_s == 42.0


async def test_unknown_command_is_unsupported_and_nothing_queued(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port) as (_, bus, _):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.command_long_encode(SYSID, COMP, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm: not ours
        ack = await gs.expect("COMMAND_ACK", after=mark)
        assert (ack.command, ack.result) == (400, MAV_RESULT_UNSUPPORTED)
        assert gs.since(mark, "STATUSTEXT") == []  # a probe is answered by the ACK alone
        assert bus.queue("operator_commands").get_nowait() is None


async def test_heartbeat_and_statustext_follow_the_control_state(station: tuple[GroundStation, int]) -> None:
    gs, port = station
    async with serving(port) as (_, bus, _):
        await _hello(gs)
        hb = await gs.expect("HEARTBEAT", lambda m: m.get_srcComponent() == COMP)
        assert (hb.type, hb.custom_mode) == (MAV_TYPE_ONBOARD_CONTROLLER, mode_index(ControlMode.IDLE))
        mark = gs.mark()
        bus.topic("control_state", ControlState).publish(
            ControlState(1.0, ControlMode.HOLD, "operator hold", loop_rate_hz=199.0)
        )
        text = await gs.expect("STATUSTEXT", after=mark)
        assert "hold" in text.text and "operator hold" in text.text
        # Heartbeats sent before the change may still be in flight: wait for one that shows HOLD.
        hb = await gs.expect(
            "HEARTBEAT",
            lambda m: m.get_srcComponent() == COMP and m.custom_mode == mode_index(ControlMode.HOLD),
            after=mark,
        )
        assert hb.system_status == 4  # MAV_STATE_ACTIVE while holding
        assert mode_index(ControlMode.HOLD) == 3
        rate = await gs.expect("NAMED_VALUE_FLOAT", lambda m: m.name == "loop_hz", after=mark)
        assert rate.value == pytest.approx(199.0)


async def test_signed_server_refuses_unsigned_writes_but_answers_reads(
    station: tuple[GroundStation, int],
) -> None:
    gs, port = station  # gs signs nothing
    async with serving(port, signing=SigningConfig(key=KEY)) as (server, bus, table):
        await _hello(gs)
        mark = gs.mark()
        gs.send(gs.mav.param_request_read_encode(SYSID, COMP, b"CTL_KP_POS", -1))
        read = await gs.expect("PARAM_VALUE", after=mark)
        assert read.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED  # flightd signs its frames
        mark = gs.mark()
        gs.send(gs.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 4.0, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = await gs.expect("PARAM_VALUE", after=mark)
        assert echo.param_value == pytest.approx(2.0)
        assert any("unsigned" in t.text for t in gs.since(mark, "STATUSTEXT"))
        gs.send(gs.mav.command_long_encode(SYSID, COMP, FLIGHTD_CMD_ENGAGE, 0, 0, 0, 0, 0, 0, 0, 0))
        ack = await gs.expect("COMMAND_ACK", after=mark)
        assert ack.result == MAV_RESULT_DENIED
        assert bus.queue("operator_commands").get_nowait() is None
        assert table.get("CTL_KP_POS") == 2.0
        assert server.status()["refused_unsigned"] == 2

        # A signed station with the right key and an allowed system id may write; another id may not.
        signed = GroundStation(255, KEY)
        stranger = GroundStation(42, KEY)
        await signed.open(port)
        await stranger.open(port)
        try:
            await _hello(signed)
            mark = signed.mark()
            signed.send(signed.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 4.0, 9))
            ok = await signed.expect("PARAM_VALUE", after=mark)
            assert ok.param_value == pytest.approx(4.0) and ok.get_signed()
            await _hello(stranger)
            mark = stranger.mark()
            stranger.send(stranger.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 5.0, 9))
            refused = await stranger.expect("PARAM_VALUE", after=mark)
            assert refused.param_value == pytest.approx(4.0)
            assert server.status()["refused_sysid"] == 1
        finally:
            signed.close()
            stranger.close()


async def test_record_runs_its_handler_and_a_failing_handler_reports_failed(
    station: tuple[GroundStation, int],
) -> None:
    gs, port = station
    calls: list[dict[str, Any]] = []
    stopped = asyncio.Event()

    async def stop() -> None:
        stopped.set()

    def record(extra: dict[str, Any]) -> object:
        calls.append(extra)
        if extra["record"] == 1.0 and len(calls) > 1:
            raise OSError("disk full")
        return None if extra["record"] == 1.0 else stop()

    async with serving(port, handlers={"record": record}) as (_, bus, _):
        await _hello(gs)
        results = []
        for on in (1.0, 0.0, 1.0):
            mark = gs.mark()
            gs.send(gs.mav.command_long_encode(SYSID, COMP, FLIGHTD_CMD_RECORD, 0, on, 0, 0, 0, 0, 0, 0))
            results.append((await gs.expect("COMMAND_ACK", after=mark)).result)
        assert results == [MAV_RESULT_ACCEPTED, MAV_RESULT_ACCEPTED, MAV_RESULT_FAILED]
        assert calls == [{"record": 1.0}, {"record": 0.0}, {"record": 1.0}]
        await asyncio.wait_for(stopped.wait(), ANSWER_TIMEOUT_S)  # the awaitable one ran
        assert any("disk full" in t.text for t in gs.since(0, "STATUSTEXT"))
        assert bus.queue("operator_commands").get_nowait() is None


async def test_mavftp_requests_are_refused_at_once(station: tuple[GroundStation, int]) -> None:
    # MAVProxy asks for the parameter file by MAVFTP first; a NAK lets it fall back at once.
    import struct

    gs, port = station
    async with serving(port):
        await _hello(gs)
        mark = gs.mark()
        request = struct.pack("<HBBBBBBI", 7, 3, 4, 0, 0, 0, 0, 0) + b"@PARAM/param.pck"  # OpenFileRO
        payload = list(request) + [0] * (251 - len(request))
        gs.send(gs.mav.file_transfer_protocol_encode(0, SYSID, COMP, payload))
        reply = await gs.expect("FILE_TRANSFER_PROTOCOL", after=mark)
        seq, session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(reply.payload))
        assert (seq, session, opcode, size, req_opcode) == (8, 3, 129, 1, 4)
        assert reply.payload[12] == 10  # FileNotFound
        assert (reply.target_system, reply.target_component) == (255, 190)


def test_telemetry_carries_the_mission_and_the_selected_target() -> None:
    import math

    from flightd.msgs import MissionStatus
    from flightd.tracking.core import TargetState, TrackEstimate

    bus = Bus()
    server = OperatorServer(
        OperatorServerConfig("udpin:127.0.0.1:0", SYSID), ParamTable(Profile()), bus, lambda: 1.0
    )
    assert "msn_state" not in server.telemetry()
    bus.topic("mission_status", MissionStatus).publish(
        MissionStatus(1.0, "approach", "aligned", "contact", 0.42, 0.003, 0.4, False, False, 1.0, 7)
    )
    bus.topic("target_estimate", TrackEstimate).publish(
        TrackEstimate(
            1.0,
            7,
            True,
            TargetState.FOUND,
            True,
            True,
            (3.0, 0.0, -1.5),
            (1.0, 0.02, 0.01),
            (0.02, 0.01, 1.0),
            (0.0, 0.0, 0.0),
            (1e-4,) * 3,
            1.0,
            True,
            30,
            0.9,
        )
    )
    tm = server.telemetry()
    assert tm["msn_state"] == 3.0  # idle, acquire, align, approach
    assert math.isclose(tm["wall_d_m"], 0.42) and math.isclose(tm["align_m"], 0.003)
    assert tm["tgt_id"] == 7.0 and tm["tgt_x_m"] == 1.0
    assert all(len(k) <= 10 for k in tm)  # NAMED_VALUE_FLOAT name length
