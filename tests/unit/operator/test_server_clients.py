"""Several ground stations on one operator link: what every station gets, what only the asker gets,
and signed and unsigned stations kept apart."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

from flightd.bus import Bus
from flightd.config import Profile
from flightd.link.codec import MavCodec
from flightd.link.signing import MSG_ID_RADIO_STATUS, SigningConfig, UnsignedPolicy
from flightd.msgs import Autopilot, VehicleStatus
from flightd.operator.commands import FLIGHTD_CMD_ENGAGE, MAV_RESULT_DENIED
from flightd.operator.params import ParamTable
from flightd.operator.server import OperatorServer, OperatorServerConfig

from .test_server import COMP, KEY, SYSID, GroundStation, _hello, _pid, running

QUIET_S = 0.5  # after the asker has its answer, how long the others are watched for a stray copy
DEADLINE_S = 10.0
assert MSG_ID_RADIO_STATUS == 109


@contextlib.asynccontextmanager
async def serving(url: str, **cfg: Any) -> AsyncIterator[OperatorServer]:
    bus = Bus()
    bus.topic("vehicle_status", VehicleStatus).publish(
        VehicleStatus(0.0, Autopilot.PX4, False, "POSCTL", 0, 0, 3)
    )
    config = OperatorServerConfig(url, SYSID, **{"telemetry_rate_hz": 20.0, **cfg})
    server = OperatorServer(config, ParamTable(Profile()), bus, lambda: 0.0)
    async with running(server):
        yield server


@contextlib.asynccontextmanager
async def stations(port: int, *keys: bytes | None) -> AsyncIterator[list[GroundStation]]:
    out = [GroundStation(key=k) for k in keys]
    for gs in out:
        await gs.open(port)
    try:
        yield out
    finally:
        for gs in out:
            gs.close()


def _from_flightd(gs: GroundStation, mark: int, kind: str) -> list[Any]:
    return [m for m in gs.since(mark, kind) if m.get_srcComponent() == COMP]


async def test_every_station_gets_heartbeat_and_telemetry_and_only_the_asker_its_answers(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    async with serving(f"udpin:127.0.0.1:{port}"), stations(port, None, None, None) as (a, b, c):
        for gs in (a, b, c):
            await _hello(gs)
        # Every station hears the heartbeat and telemetry
        marks = [gs.mark() for gs in (a, b, c)]
        for gs, mark in zip((a, b, c), marks, strict=True):
            await gs.expect("HEARTBEAT", lambda m: m.get_srcComponent() == COMP, after=mark)
            await gs.expect("NAMED_VALUE_FLOAT", after=mark)
        # A's parameter list goes to A only
        marks = [gs.mark() for gs in (a, b, c)]
        a.send(a.mav.param_request_list_encode(SYSID, COMP))
        await a.expect("PARAM_VALUE", lambda m: m.param_index == m.param_count - 1, after=marks[0])
        # B is refused a value: the reason and the old value go to B only
        b.send(b.mav.param_set_encode(SYSID, COMP, b"LIM_MAX_ACC", 99.0, 9))
        await b.expect("STATUSTEXT", lambda m: "LIM_MAX_ACC" in m.text, after=marks[1])
        await b.expect("PARAM_VALUE", lambda m: _pid(m) == "LIM_MAX_ACC", after=marks[1])
        # C's command is acked to C only
        c.send(c.mav.command_long_encode(SYSID, COMP, 999, 0, 0, 0, 0, 0, 0, 0, 0))
        await c.expect("COMMAND_ACK", after=marks[2])
        await asyncio.sleep(QUIET_S)
        assert _from_flightd(b, marks[1], "PARAM_VALUE") == [
            m for m in b.since(marks[1], "PARAM_VALUE") if _pid(m) == "LIM_MAX_ACC"
        ]
        assert _from_flightd(c, marks[2], "PARAM_VALUE") == []
        assert _from_flightd(a, marks[0], "STATUSTEXT") == _from_flightd(c, marks[2], "STATUSTEXT") == []
        assert _from_flightd(a, marks[0], "COMMAND_ACK") == _from_flightd(b, marks[1], "COMMAND_ACK") == []
        # An accepted change is announced to every station's parameter screen
        marks = [gs.mark() for gs in (a, b, c)]
        a.send(a.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 2.25, 9))
        for gs, mark in zip((a, b, c), marks, strict=True):
            await gs.expect(
                "PARAM_VALUE", lambda m: _pid(m) == "CTL_KP_POS" and m.param_value == 2.25, after=mark
            )


async def test_under_reject_an_unsigned_station_gets_nothing_even_with_unsigned_radio_status(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    signing = SigningConfig(key=KEY)
    async with (
        serving(f"udpin:127.0.0.1:{port}", signing=signing, unsigned=UnsignedPolicy.REJECT) as server,
        stations(port, KEY, None) as (signed, unsigned),
    ):
        await _hello(signed)
        # The unsigned station sends what the codec lets through unsigned (RADIO_STATUS) and more
        for _ in range(3):
            unsigned.send(unsigned.mav.radio_status_encode(200, 190, 50, 40, 30, 0, 0))
            unsigned.send(unsigned.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
            unsigned.send(unsigned.mav.param_request_list_encode(SYSID, COMP))
            await asyncio.sleep(0.1)
        mark = signed.mark()
        await signed.expect("NAMED_VALUE_FLOAT", after=mark)
        await signed.expect("HEARTBEAT", lambda m: m.get_srcComponent() == COMP, after=mark)
        assert unsigned.heard == []
        assert [c["signed"] for c in server.status()["clients"]] == [True]


async def test_under_accept_an_unsigned_station_never_sees_a_signed_station_s_write_answers(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    signing = SigningConfig(key=KEY)
    async with (
        serving(f"udpin:127.0.0.1:{port}", signing=signing, unsigned=UnsignedPolicy.ACCEPT) as server,
        stations(port, KEY, None) as (signed, unsigned),
    ):
        await _hello(signed)
        await _hello(unsigned)  # unsigned reads are answered: it is served
        marks = signed.mark(), unsigned.mark()
        # The signed station is refused a value and has its command acked
        signed.send(signed.mav.param_set_encode(SYSID, COMP, b"LIM_MAX_ACC", 99.0, 9))
        await signed.expect("STATUSTEXT", lambda m: "LIM_MAX_ACC" in m.text, after=marks[0])
        signed.send(signed.mav.command_long_encode(SYSID, COMP, 999, 0, 0, 0, 0, 0, 0, 0, 0))
        await signed.expect("COMMAND_ACK", after=marks[0])
        # The unsigned station's write is refused, and the refusal is its own
        unsigned.send(
            unsigned.mav.command_long_encode(SYSID, COMP, FLIGHTD_CMD_ENGAGE, 0, 0, 0, 0, 0, 0, 0, 0)
        )
        await unsigned.expect("COMMAND_ACK", lambda m: m.result == MAV_RESULT_DENIED, after=marks[1])
        await asyncio.sleep(QUIET_S)
        heard_by_unsigned = unsigned.since(marks[1], "COMMAND_ACK") + unsigned.since(marks[1], "STATUSTEXT")
        assert all(
            m.get_type() != "COMMAND_ACK" or m.command == FLIGHTD_CMD_ENGAGE for m in heard_by_unsigned
        )
        assert not any("LIM_MAX_ACC" in str(getattr(m, "text", "")) for m in heard_by_unsigned)
        assert not any(
            m.get_type() == "COMMAND_ACK" and m.command == FLIGHTD_CMD_ENGAGE for m in signed.heard
        )
        assert sorted(c["signed"] for c in server.status()["clients"]) == [False, True]


class TcpStation:
    def __init__(self, key: bytes | None) -> None:
        self.codec = MavCodec(255, 190, SigningConfig(key=key) if key else None)
        self.heard: list[Any] = []
        self.raw = 0

    async def open(self, port: int) -> None:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        self._task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        while data := await self.reader.read(4096):
            self.raw += len(data)
            self.heard.extend(self.codec.decode(data))

    def send(self, msg: Any) -> None:
        self.writer.write(self.codec.encode(msg))

    async def close(self) -> None:
        self._task.cancel()
        self.writer.close()
        with contextlib.suppress(Exception):
            await self.writer.wait_closed()


async def test_tcpin_serves_heard_stations_only_and_a_silent_unsigned_connection_gets_nothing(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    async with serving(
        f"tcpin:127.0.0.1:{port}", signing=SigningConfig(key=KEY), unsigned=UnsignedPolicy.REJECT
    ):
        signed, silent = TcpStation(KEY), TcpStation(None)
        await signed.open(port)
        await silent.open(port)
        try:
            silent.send(silent.codec.mav.radio_status_encode(200, 190, 50, 40, 30, 0, 0))
            async with asyncio.timeout(DEADLINE_S):
                while not any(m.get_type() == "NAMED_VALUE_FLOAT" for m in signed.heard):
                    signed.send(signed.codec.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
                    await asyncio.sleep(0.1)
            signed.send(signed.codec.mav.param_request_list_encode(SYSID, COMP))
            async with asyncio.timeout(DEADLINE_S):
                while not any(m.get_type() == "PARAM_VALUE" for m in signed.heard):
                    await asyncio.sleep(0.05)
            await asyncio.sleep(QUIET_S)
            assert silent.raw == 0
        finally:
            await signed.close()
            await silent.close()
