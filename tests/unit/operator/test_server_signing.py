"""The operator link's signing: replays on a new connection and after a restart, the unsigned policy,
and our own timestamp across restarts."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from flightd.bus import Bus
from flightd.config import Profile
from flightd.link import codec as codec_module
from flightd.link import signing as signing_module
from flightd.link.codec import MavCodec
from flightd.link.signing import SigningConfig, UnsignedPolicy, load_state
from flightd.msgs import Autopilot, VehicleStatus
from flightd.operator.params import ParamTable
from flightd.operator.server import OperatorServer, OperatorServerConfig

from .test_server import COMP, KEY, SYSID, GroundStation, _hello, _pid, running

DEADLINE_S = 10.0


async def _until(pred: Callable[[], bool], what: str) -> None:
    async with asyncio.timeout(DEADLINE_S):
        while not pred():
            await asyncio.sleep(0.01)


def _timestamp(m: Any) -> int:
    sig = bytes(m.get_msgbuf())[-13:]
    return int.from_bytes(sig[1:7], "little")


@contextlib.asynccontextmanager
async def serving(
    url: str,
    signing: SigningConfig,
    state_file: Path | None = None,
    unsigned: UnsignedPolicy = UnsignedPolicy.REJECT,
) -> AsyncIterator[tuple[OperatorServer, ParamTable]]:
    bus = Bus()
    bus.topic("vehicle_status", VehicleStatus).publish(
        VehicleStatus(0.0, Autopilot.PX4, False, "POSCTL", 0, 0, 3)
    )
    table = ParamTable(Profile())
    cfg = OperatorServerConfig(
        url,
        SYSID,
        signing=signing,
        unsigned=unsigned,
        signing_state_file=str(state_file) if state_file else None,
    )
    server = OperatorServer(cfg, table, bus, lambda: 0.0)
    async with running(server):
        yield server, table


class TcpStation:
    """A pymavlink station on a tcpin connection of its own."""

    def __init__(self, key: bytes | None) -> None:
        self.codec = MavCodec(255, 190, SigningConfig(key=key) if key else None)
        self.heard: list[Any] = []

    async def open(self, port: int) -> None:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        self._task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        while data := await self.reader.read(4096):
            self.heard.extend(self.codec.decode(data))

    def write(self, data: bytes) -> None:
        self.writer.write(data)

    def values(self, name: str) -> list[float]:
        return [m.param_value for m in self.heard if m.get_type() == "PARAM_VALUE" and _pid(m) == name]

    async def close(self) -> None:
        self._task.cancel()
        self.writer.close()
        with contextlib.suppress(Exception):
            await self.writer.wait_closed()


def _set(codec: MavCodec, value: float) -> bytes:
    return codec.encode(codec.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", value, 9))


async def test_a_signed_set_replayed_on_a_new_tcp_connection_is_refused_and_counted(
    free_tcp_port: Callable[[], int],
) -> None:
    port = free_tcp_port()
    async with serving(f"tcpin:127.0.0.1:{port}", SigningConfig(key=KEY)) as (server, table):
        gcs = TcpStation(KEY)
        await gcs.open(port)
        captured = _set(gcs.codec, 3.0)  # an eavesdropper records this frame
        gcs.write(captured)
        await _until(lambda: 3.0 in gcs.values("CTL_KP_POS"), "the set's echo")
        gcs.write(_set(gcs.codec, 2.5))
        await _until(lambda: 2.5 in gcs.values("CTL_KP_POS"), "the second set's echo")
        attacker = TcpStation(None)
        await attacker.open(port)
        attacker.write(captured)
        await _until(lambda: server.codec.stats.rx_replayed == 1, "the replay to be counted")
        assert table.get("CTL_KP_POS") == 2.5
        assert gcs.values("CTL_KP_POS").count(3.0) == 1  # no second echo of 3.0 to anyone
        await gcs.close()
        await attacker.close()


async def test_a_signed_set_replayed_after_a_restart_is_refused_and_counted(
    free_udp_port: Callable[[], int], tmp_path: Path
) -> None:
    state = tmp_path / "signing.json"
    port = free_udp_port()
    gcs = GroundStation(255, KEY)
    await gcs.open(port)
    try:
        async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), state) as (_, table):
            await _hello(gcs)
            captured = gcs.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 3.0, 9).pack(gcs.mav)
            mark = gcs.mark()
            gcs._tr.sendto(bytes(captured), gcs._peer)  # type: ignore[union-attr]
            await gcs.expect("PARAM_VALUE", lambda m: m.param_value == 3.0, after=mark)
        assert state.exists()
        # The daemon restarts (a fresh table: CTL_KP_POS is back at its default 2.0)
        async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), state) as (server, table):
            gcs._tr.sendto(bytes(captured), gcs._peer)  # type: ignore[union-attr]
            await _until(lambda: server.codec.stats.rx_replayed == 1, "the replay to be counted")
            assert table.get("CTL_KP_POS") == 2.0
            # The genuine station's next frame is newer: it still passes
            mark = gcs.mark()
            gcs.send(gcs.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 2.2, 9))
            await gcs.expect("PARAM_VALUE", lambda m: _pid(m) == "CTL_KP_POS", after=mark)
            assert table.get("CTL_KP_POS") == 2.2
    finally:
        gcs.close()


async def test_our_signing_timestamp_never_goes_back_across_a_restart(
    free_udp_port: Callable[[], int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = tmp_path / "signing.json"
    port = free_udp_port()
    gcs = GroundStation(255, KEY)
    await gcs.open(port)
    try:
        async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), state):
            await _hello(gcs)
        sent = max(_timestamp(m) for m in gcs.heard if m.get_signed())
        # The clock goes back an hour before the restart
        real = codec_module.signing_timestamp_now
        monkeypatch.setattr(codec_module, "signing_timestamp_now", lambda: real() - 360_000_000)
        async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), state):
            mark = gcs.mark()
            gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
            first = await gcs.expect("HEARTBEAT", lambda m: m.get_signed(), after=mark)
        assert _timestamp(first) > sent
    finally:
        gcs.close()


async def test_unsigned_set_is_dropped_without_reply_when_the_policy_rejects(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), unsigned=UnsignedPolicy.REJECT) as (
        server,
        table,
    ):
        plain = GroundStation()
        await plain.open(port)
        try:
            plain.send(plain.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 4.0, 9))
            plain.send(plain.mav.param_request_read_encode(SYSID, COMP, b"CTL_KP_POS", -1))
            await _until(lambda: server.codec.stats.rx_unsigned_rejected == 2, "both to be counted")
            # A signed station's read is answered after them: had anything been sent, it came first
            signed = GroundStation(255, KEY)
            await signed.open(port)
            await _hello(signed)
            mark = signed.mark()
            signed.send(signed.mav.param_request_read_encode(SYSID, COMP, b"CTL_KP_POS", -1))
            read = await signed.expect("PARAM_VALUE", after=mark)
            assert read.param_value == pytest.approx(2.0)
            signed.close()
            replies = [m for m in plain.heard if m.get_type() in ("PARAM_VALUE", "STATUSTEXT", "COMMAND_ACK")]
            assert replies == []
            assert table.get("CTL_KP_POS") == 2.0
            assert server.status()["link"]["rx_unsigned_rejected"] == 2
        finally:
            plain.close()


async def test_unsigned_reads_are_answered_when_the_policy_accepts_but_writes_stay_signed(
    free_udp_port: Callable[[], int],
) -> None:
    port = free_udp_port()
    async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), unsigned=UnsignedPolicy.ACCEPT) as (
        server,
        table,
    ):
        plain = GroundStation()
        await plain.open(port)
        try:
            await _hello(plain)
            mark = plain.mark()
            plain.send(plain.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 4.0, 9))
            echo = await plain.expect("PARAM_VALUE", after=mark)
            assert echo.param_value == pytest.approx(2.0)
            assert any("unsigned" in t.text for t in plain.since(mark, "STATUSTEXT"))
            assert table.get("CTL_KP_POS") == 2.0
            assert server.status()["refused_unsigned"] == 1
        finally:
            plain.close()


async def test_an_accepted_write_is_saved_at_once_so_a_crash_does_not_reopen_it(
    free_udp_port: Callable[[], int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # No periodic save during the test: only the save an accepted write asks for can happen.
    monkeypatch.setattr(signing_module, "SAVE_PERIOD_S", 3600.0)
    # Given a running server that accepted a signed write and then died without closing
    state = tmp_path / "signing.json"
    port = free_udp_port()
    gcs = GroundStation(255, KEY)
    await gcs.open(port)
    try:
        async with serving(f"udpin:127.0.0.1:{port}", SigningConfig(key=KEY), state) as (server, _):
            await _hello(gcs)
            captured = bytes(gcs.mav.param_set_encode(SYSID, COMP, b"CTL_KP_POS", 3.0, 9).pack(gcs.mav))
            mark = gcs.mark()
            gcs._tr.sendto(captured, gcs._peer)  # type: ignore[union-attr]
            await gcs.expect("PARAM_VALUE", lambda m: m.param_value == 3.0, after=mark)
            stream = (0, 255, 190)
            await _until(
                lambda: (
                    stream in load_state(state).streams
                    and load_state(state).streams[stream] >= int.from_bytes(captured[-12:-6], "little")
                ),
                "the write to be saved",
            )
            crashed = state.read_bytes()  # what the disk holds at the crash: read now, before close
        # When the next process starts from what was on disk
        state.write_bytes(crashed)
        port2 = free_udp_port()
        async with serving(f"udpin:127.0.0.1:{port2}", SigningConfig(key=KEY), state) as (server, table):
            gcs._tr.sendto(captured, ("127.0.0.1", port2))  # type: ignore[union-attr]
            await _until(lambda: server.codec.stats.rx_replayed == 1, "the replay to be counted")
            assert table.get("CTL_KP_POS") == 2.0
    finally:
        gcs.close()
