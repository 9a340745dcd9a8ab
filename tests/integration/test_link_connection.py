"""The autopilot link against a scripted fake autopilot on real loopback sockets.

The fake speaks just enough PX4 or ArduPilot to check the link's side of the protocol: flavour
detection, stream requests, composed odometry, TIMESYNC rate estimation, link loss and reconnect,
signing, and TCP reconnection.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest

from flightd.bus import Bus
from flightd.link.codec import MavCodec, mavlink
from flightd.link.connection import LinkConfig, MavlinkConnection
from flightd.link.signing import SigningConfig, UnsignedPolicy
from flightd.link.transport import make_transport
from flightd.link.url import parse_url
from flightd.msgs import Autopilot, Odometry

pytestmark = pytest.mark.timeout(60)
NAN21 = [math.nan] * 21


class FakeAutopilot:
    """Heartbeats, ACKs every command, answers TIMESYNC, streams what it is asked for at `rate` x real time."""

    def __init__(
        self, url: str, *, ardupilot: bool = False, rate: float = 1.0, signing: SigningConfig | None = None
    ):
        self.codec = MavCodec(1, 1, signing)
        self.transport = make_transport(parse_url(url), self._on_bytes)
        self.ardupilot = ardupilot
        self.rate = rate
        self.t0 = time.monotonic()
        self.intervals: dict[int, float] = {}
        self.commands: list[tuple[int, float, float]] = []
        self.heartbeats_on = True
        self.streaming = True
        self._tasks: list[asyncio.Task[None]] = []

    def now_s(self) -> float:
        return (time.monotonic() - self.t0) * self.rate

    async def start(self) -> None:
        await self.transport.start()
        self._tasks = [asyncio.create_task(self._heartbeat()), asyncio.create_task(self._stream())]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t
        await self.transport.close()

    def send(self, msg) -> None:
        self.transport.send(self.codec.encode(msg))

    async def _heartbeat(self) -> None:
        while True:
            if self.heartbeats_on:
                ap = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self.ardupilot else mavlink.MAV_AUTOPILOT_PX4
                self.send(mavlink.MAVLink_heartbeat_message(13, ap, 1, 0, 3, 3))
            await asyncio.sleep(0.1)

    async def _stream(self) -> None:
        while True:
            await asyncio.sleep(0.005)
            if not self.streaming:
                continue
            t = self.now_s()
            tms, tus = int(t * 1000), int(t * 1e6)
            if 331 in self.intervals:
                self.send(
                    mavlink.MAVLink_odometry_message(
                        tus, 1, 12, 1.0, 2.0, -3.0, [1, 0, 0, 0], 0.5, 0, 0, 0, 0, 0, NAN21, NAN21, 0, 1, 100
                    )
                )
            if 31 in self.intervals:
                self.send(mavlink.MAVLink_attitude_quaternion_message(tms, 1, 0, 0, 0, 0.0, 0.0, 0.2))
            if 32 in self.intervals:
                self.send(mavlink.MAVLink_local_position_ned_message(tms, 4.0, 5.0, -6.0, 0.1, 0.0, 0.0))

    def _on_bytes(self, data: bytes, peer) -> None:
        for m in self.codec.decode(
            data, datagram=self.transport.datagram, stream=None if self.transport.datagram else peer
        ):
            t = m.get_type()
            if t == "COMMAND_LONG":
                self.commands.append((int(m.command), float(m.param1), float(m.param2)))
                if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.intervals[int(m.param1)] = float(m.param2)
                self.send(
                    mavlink.MAVLink_command_ack_message(
                        m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(), m.get_srcComponent()
                    )
                )
            elif t == "TIMESYNC" and m.tc1 == 0:
                self.send(mavlink.MAVLink_timesync_message(int(self.now_s() * 1e9), m.ts1))


async def connect(url: str, **kw) -> tuple[MavlinkConnection, Bus]:
    bus = Bus()
    conn = MavlinkConnection(LinkConfig(url=url, heartbeat_timeout_s=kw.pop("timeout_s", 1.0), **kw), bus)
    await conn.start()
    return conn, bus


async def wait_for(pred, timeout_s: float, what: str) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.02)


async def test_px4_detected_odometry_requested_and_rotated(free_udp_port):
    port = free_udp_port()
    conn, bus = await connect(f"udpin:127.0.0.1:{port}")
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}")
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
        assert conn.autopilot is Autopilot.PX4
        await wait_for(lambda: 331 in fake.intervals, 5, "ODOMETRY requested")
        assert fake.intervals[331] == pytest.approx(1e6 / 200)
        sub = bus.topic("odometry", Odometry).subscribe()
        async with asyncio.timeout(5):
            o = await sub.next()
        assert o.source == "odometry" and o.p_ned_m == (1.0, 2.0, -3.0)
        # The component heartbeat is MAV_TYPE_ONBOARD_CONTROLLER from component 191
        assert conn.codec.component_id == 191
    finally:
        await fake.close()
        await conn.close()


async def test_ardupilot_streams_requested_and_odometry_composed(free_udp_port):
    port = free_udp_port()
    conn, bus = await connect(f"udpin:127.0.0.1:{port}")
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", ardupilot=True)
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
        assert conn.autopilot is Autopilot.ARDUPILOT
        await wait_for(lambda: {31, 32, 105} <= set(fake.intervals), 5, "ArduPilot streams requested")
        assert 331 not in fake.intervals
        sub = bus.topic("odometry", Odometry).subscribe()
        async with asyncio.timeout(5):
            o = await sub.next()
        assert o.source == "composed" and o.p_ned_m == (4.0, 5.0, -6.0)
        assert math.isclose(o.w_frd_radps[2], 0.2, rel_tol=1e-6)
    finally:
        await fake.close()
        await conn.close()


async def test_timesync_learns_a_20x_clock(free_udp_port):
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", timeout_s=5.0)
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", rate=20.0)
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
        await asyncio.sleep(2.0)
        assert conn.clock.rate == pytest.approx(20.0, rel=0.05)
        assert conn.clock.now_s() == pytest.approx(fake.now_s(), abs=0.2)
    finally:
        await fake.close()
        await conn.close()


async def test_link_loss_declared_then_recovered(free_udp_port):
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", timeout_s=1.0)
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}")
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
        await wait_for(lambda: 331 in fake.intervals, 5, "streams requested")
        # When the autopilot goes silent
        fake.heartbeats_on = fake.streaming = False
        await wait_for(lambda: not conn.connected, 4, "link lost")
        assert conn.reconnects == 1
        # When it comes back, the link starts over and asks for its streams again
        fake.intervals.clear()
        fake.heartbeats_on = fake.streaming = True
        await conn.wait_heartbeat(5)
        await wait_for(lambda: 331 in fake.intervals, 5, "streams requested again")
    finally:
        await fake.close()
        await conn.close()


async def test_signed_link_accepts_right_key_and_rejects_wrong_one(free_udp_port):
    key = bytes(range(32))
    good = SigningConfig(key, unsigned=UnsignedPolicy.REJECT)
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", signing=good)
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", signing=SigningConfig(key))
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
    finally:
        await fake.close()
        await conn.close()

    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", signing=good)
    intruder = FakeAutopilot(f"udpout:127.0.0.1:{port}", signing=SigningConfig(b"\x01" * 32))
    await intruder.start()
    try:
        await asyncio.sleep(1.0)
        assert not conn.connected
        assert conn.codec.stats.rx_bad_signature > 3 and conn.codec.stats.rx_messages == 0
    finally:
        await intruder.close()
        await conn.close()


async def test_tcp_client_reconnects_when_the_server_returns(free_tcp_port):
    port = free_tcp_port()
    fake = FakeAutopilot(f"tcpin:127.0.0.1:{port}")
    await fake.start()
    conn, _bus = await connect(f"tcp:127.0.0.1:{port}", timeout_s=1.0)
    try:
        await conn.wait_heartbeat(5)
        await fake.close()
        await wait_for(lambda: not conn.connected, 5, "link lost after server went away")
        fake = FakeAutopilot(f"tcpin:127.0.0.1:{port}")
        await fake.start()
        await conn.wait_heartbeat(10)
        assert conn.transport.connects >= 2
    finally:
        await fake.close()
        await conn.close()
