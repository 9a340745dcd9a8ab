"""The autopilot link against a scripted fake autopilot on real loopback sockets.

The fake speaks just enough PX4 or ArduPilot to check the link's side of the protocol: flavour
detection, stream requests, composed odometry, TIMESYNC rate estimation, link loss and reconnect,
signing, and TCP reconnection; and what the link trusts: stamps checked against the link clock,
the autopilot identified once (system, component, type, address), nothing sent to anyone else, the
stream check waiting for the EKF, and the servo command acknowledged.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import socket
import time
from typing import Any

import pytest
from structlog.testing import capture_logs

from flightd.bus import Bus
from flightd.link import connection as connection_mod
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
        self,
        url: str,
        *,
        ardupilot: bool = False,
        rate: float = 1.0,
        signing: SigningConfig | None = None,
        system: int = 1,
        uptime_s: float = 0.0,
    ):
        self.codec = MavCodec(system, 1, signing)
        self.transport = make_transport(parse_url(url), self._on_bytes)
        self.ardupilot = ardupilot
        self.rate = rate
        self.t0 = time.monotonic() - uptime_s / rate
        self.intervals: dict[int, float] = {}
        self.commands: list[tuple[int, float, float]] = []
        self.results: dict[int, int] = {}  # command -> MAV_RESULT (default ACCEPTED)
        self.received: collections.Counter[str] = collections.Counter()
        self.position_after_s = 0.0  # LOCAL_POSITION_NED only from this autopilot time (EKF start-up)
        self.custom_mode = 0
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
                self.send(mavlink.MAVLink_heartbeat_message(13, ap, 1, self.custom_mode, 3, 3))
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
            if 32 in self.intervals and t >= self.position_after_s:
                self.send(mavlink.MAVLink_local_position_ned_message(tms, 4.0, 5.0, -6.0, 0.1, 0.0, 0.0))

    def _on_bytes(self, data: bytes, peer) -> None:
        for m in self.codec.decode(
            data, datagram=self.transport.datagram, stream=None if self.transport.datagram else peer
        ):
            t = m.get_type()
            self.received[t] += 1
            if t == "COMMAND_LONG":
                self.commands.append((int(m.command), float(m.param1), float(m.param2)))
                result = self.results.get(int(m.command), mavlink.MAV_RESULT_ACCEPTED)
                if (
                    m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                    and result == mavlink.MAV_RESULT_ACCEPTED
                ):
                    self.intervals[int(m.param1)] = float(m.param2)
                self.send(
                    mavlink.MAVLink_command_ack_message(
                        m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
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


# --- what the link trusts -------------------------------------------------------------------------------


def odometry_msg(t_us: int, p: tuple[float, float, float] = (1.0, 2.0, -3.0)) -> Any:
    return mavlink.MAVLink_odometry_message(
        t_us, 1, 12, *p, [1, 0, 0, 0], 0.5, 0, 0, 0, 0, 0, NAN21, NAN21, 0, 1, 100
    )


def px4_heartbeat(
    custom_mode: int = 0, base_mode: int = 1, autopilot: int = mavlink.MAV_AUTOPILOT_PX4
) -> Any:
    return mavlink.MAVLink_heartbeat_message(13, autopilot, base_mode, custom_mode, 3, 3)


PX4_HOLD = (4 << 16) | (3 << 24)
ARMED = 128 | 1


class Forger:
    """Someone else on the autopilot's link: its own socket (another source port), any ids it likes."""

    def __init__(self, port: int, system: int = 1, component: int = 1, scheme: str = "udpout") -> None:
        self.codec = MavCodec(system, component)
        self.rx_bytes = 0
        self.transport = make_transport(parse_url(f"{scheme}:127.0.0.1:{port}"), self._on_bytes)

    def _on_bytes(self, data: bytes, _peer: Any) -> None:
        self.rx_bytes += len(data)

    async def start(self) -> None:
        await self.transport.start()

    def send(self, msg: Any) -> None:
        self.transport.send(self.codec.encode(msg))

    async def close(self) -> None:
        await self.transport.close()


def record_published(topic: Any) -> list[Any]:
    """Every value published on `topic` (a Topic keeps only the latest)."""
    seen: list[Any] = []
    publish = topic.publish

    def spy(msg: Any, t_s: float | None = None) -> None:
        seen.append(msg)
        publish(msg, t_s)

    topic.publish = spy
    return seen


async def streaming_px4(port: int, **kw: Any) -> tuple[MavlinkConnection, Bus, FakeAutopilot]:
    conn, bus = await connect(f"udpin:127.0.0.1:{port}", timeout_s=kw.pop("timeout_s", 1.0))
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", **kw)
    await fake.start()
    await conn.wait_heartbeat(5)
    await wait_for(
        lambda: conn.odometry.emitted > 50 and conn.clock.sync.rate_fitted, 10, "odometry streaming"
    )
    return conn, bus, fake


async def test_stamp_jumps_are_counted_and_neither_lose_the_link_nor_publish(free_udp_port):
    # Given a PX4 up for 40 s, streaming odometry, the link clock fitted to it
    conn, _bus, fake = await streaming_px4(free_udp_port(), uptime_s=40.0)
    odo = record_published(conn.t_odometry)
    try:
        # When the autopilot's own stream carries odometry stamped 0 and 1e6 s ahead, twice each
        for _ in range(2):
            fake.send(odometry_msg(0))
            fake.send(odometry_msg(int((fake.now_s() + 1.0e6) * 1e6)))
            await asyncio.sleep(0.3)
        await asyncio.sleep(1.5)
        # Then the link stays up, no published odometry carries those times, and each is counted.
        assert conn.connected and conn.reconnects == 0
        assert odo, "genuine odometry kept flowing"
        assert all(abs(o.t_s - fake.now_s()) < 5.0 for o in odo), [o.t_s for o in odo if o.t_s < 30]
        assert conn.status()["timestamp_jumps"] == 4
        assert conn.clock.now_s() == pytest.approx(fake.now_s(), abs=0.5)
        assert conn.clock.sync.epoch == 0
    finally:
        await fake.close()
        await conn.close()


async def test_autopilot_reboot_reanchors_the_clock(free_udp_port):
    # Given a PX4 up for 500 s, streaming
    conn, _bus, fake = await streaming_px4(free_udp_port(), uptime_s=500.0, timeout_s=5.0)
    fake.intervals[31] = 5000.0  # ATTITUDE_QUATERNION too: ms stamps a little behind ODOMETRY's us
    odo = record_published(conn.t_odometry)
    try:
        with capture_logs() as logs:
            # When it reboots: its clock restarts near zero and runs on consistently
            fake.t0 = time.monotonic()
            await wait_for(
                lambda: conn.clock.now_s() < 50.0 and any(o.t_s < 50.0 for o in odo), 10, "re-anchor"
            )
        # Then the link clock follows the new boot, said so once at warning, and odometry flows again.
        assert conn.clock.sync.epoch == 1
        reanchors = [e for e in logs if e["event"] == "autopilot clock re-anchored"]
        assert len(reanchors) == 1 and reanchors[0]["log_level"] == "warning"
        assert conn.clock.now_s() == pytest.approx(fake.now_s(), abs=0.5)
    finally:
        await fake.close()
        await conn.close()


async def test_another_component_on_the_autopilot_address_changes_nothing(free_udp_port):
    # Given a PX4 (system 1, component 1) streaming
    conn, _bus, fake = await streaming_px4(free_udp_port())
    odo = record_published(conn.t_odometry)
    vs = record_published(conn.t_vehicle)
    forged = MavCodec(1, 2)
    try:
        # When frames from component 2 of the same system arrive from the autopilot's own address:
        # a heartbeat claiming HOLD and armed, odometry somewhere else
        with capture_logs() as logs:
            for _ in range(5):
                fake.transport.send(forged.encode(px4_heartbeat(PX4_HOLD, ARMED)))
                fake.transport.send(forged.encode(odometry_msg(int(fake.now_s() * 1e6), (9.0, 9.0, 9.0))))
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.5)
        # (the source is named once at warning, not once per frame)
        named = [e for e in logs if e["log_level"] == "warning" and "ignored" in e["event"]]
        assert len(named) == 1 and named[0]["component"] == 2
        assert named[0]["event"].startswith("another autopilot ignored")
        # Then the target, mode and armed state are the autopilot's, the forged odometry is not
        # published, the genuine one still is, and every forged frame is counted.
        assert conn.target_component == 1 and conn.flavour.target_component == 1
        assert vs and all(v.mode == "PX4_0_0" and not v.armed for v in vs)
        assert odo and all(o.p_ned_m == (1.0, 2.0, -3.0) for o in odo)
        assert conn.status()["foreign_frames"] == 10
    finally:
        await fake.close()
        await conn.close()


async def test_a_forger_on_another_address_gets_nothing_back_and_is_ignored(free_udp_port):
    # Given a PX4 streaming to a udpin link
    port = free_udp_port()
    conn, _bus, fake = await streaming_px4(port)
    odo = record_published(conn.t_odometry)
    vs = record_published(conn.t_vehicle)
    forger = Forger(port, system=1, component=1)  # the autopilot's own ids, from another port
    await forger.start()
    try:
        hb_before = fake.received["HEARTBEAT"]
        # When the forger sends heartbeats (HOLD, armed), TIMESYNC requests, a LAND command and
        # odometry jumps for 1.5 s
        for k in range(15):
            forger.send(px4_heartbeat(PX4_HOLD, ARMED))
            forger.send(mavlink.MAVLink_timesync_message(0, 1000 + k))
            forger.send(mavlink.MAVLink_command_long_message(1, 191, 176, 0, 1, 4, 6, 0, 0, 0, 0))
            forger.send(odometry_msg(int((fake.now_s() + 1.0e6) * 1e6), (9.0, 9.0, 9.0)))
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.3)
        # Then nothing at all went to the forger, the autopilot still hears us, and nothing the
        # forger sent was believed; its datagrams are counted.
        assert forger.rx_bytes == 0
        assert fake.received["HEARTBEAT"] > hb_before
        assert all(v.mode == "PX4_0_0" and not v.armed for v in vs)
        assert odo and all(o.p_ned_m == (1.0, 2.0, -3.0) for o in odo)
        assert conn.status()["foreign_datagrams"] == 60
        assert conn.connected
    finally:
        await forger.close()
        await fake.close()
        await conn.close()


async def test_before_the_autopilot_is_identified_nothing_is_sent_or_answered(free_udp_port):
    # Given a udpin link with no autopilot yet, and a ground station sending heartbeats and
    # TIMESYNC requests to it
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}")
    gcs = Forger(port, system=255, component=190)
    await gcs.start()
    try:
        for k in range(12):
            gcs.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            gcs.send(mavlink.MAVLink_timesync_message(0, 1000 + k))
            await asyncio.sleep(0.1)
        # Then it got nothing back (the link learns whom to talk to from the autopilot's heartbeat)
        assert gcs.rx_bytes == 0
        assert not conn.connected and conn.identity is None
    finally:
        await gcs.close()
        await conn.close()


async def test_identity_is_kept_across_link_loss(free_udp_port):
    # Given a PX4 (system 1, component 1) identified, then silent until the link is declared lost
    port = free_udp_port()
    conn, _bus, fake = await streaming_px4(port)
    try:
        fake.heartbeats_on = fake.streaming = False
        await wait_for(lambda: not conn.connected, 5, "link lost")
        # When other autopilots appear: another component, another system, another autopilot type
        others = [Forger(port, system=1, component=2), Forger(port, system=2, component=1), Forger(port)]
        for o in others:
            await o.start()
        try:
            for _ in range(10):
                others[0].send(px4_heartbeat())
                others[1].send(px4_heartbeat())
                others[2].send(px4_heartbeat(autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA))
                await asyncio.sleep(0.1)
            # Then none of them is taken, nor answered.
            assert not conn.connected
            assert [o.rx_bytes for o in others] == [0, 0, 0]
        finally:
            for o in others:
                await o.close()
        # When the original comes back, it is.
        fake.heartbeats_on = fake.streaming = True
        await conn.wait_heartbeat(5)
        assert conn.identity is not None and conn.identity.component == 1
    finally:
        await fake.close()
        await conn.close()


async def test_the_same_autopilot_restarted_on_a_new_port_is_found_after_link_loss(free_udp_port):
    # Given a PX4 identified, then gone (its process ended) until the link is declared lost
    port = free_udp_port()
    conn, _bus, fake = await streaming_px4(port)
    await fake.close()
    try:
        await wait_for(lambda: not conn.connected, 5, "link lost")
        # When it starts again, speaking from another port with the same ids and types
        fake = FakeAutopilot(f"udpout:127.0.0.1:{port}")
        await fake.start()
        # Then the link is re-bound to it, and it is answered there.
        await conn.wait_heartbeat(5)
        await wait_for(lambda: 331 in fake.intervals, 5, "streams requested again")
        assert conn.identity is not None and conn.identity.peer == fake.transport.local_address
    finally:
        await fake.close()
        await conn.close()


async def test_a_configured_target_system_is_the_only_one_identified(free_udp_port):
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", target_system=2)
    wrong = FakeAutopilot(f"udpout:127.0.0.1:{port}", system=1)
    await wrong.start()
    try:
        await asyncio.sleep(0.8)
        assert not conn.connected
    finally:
        await wrong.close()
        await conn.close()
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", target_system=2)
    right = FakeAutopilot(f"udpout:127.0.0.1:{port}", system=2)
    await right.start()
    try:
        await conn.wait_heartbeat(5)
        assert conn.target_system == 2
    finally:
        await right.close()
        await conn.close()


async def test_a_heartbeat_of_another_autopilot_type_is_counted_not_followed(free_udp_port):
    # Given a PX4 identified
    conn, _bus, fake = await streaming_px4(free_udp_port())
    try:
        # When a heartbeat from the same ids and address says ArduPilot
        for _ in range(3):
            fake.send(px4_heartbeat(4, 1, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA))
        await asyncio.sleep(0.3)
        # Then the flavour stays PX4 and the frames are counted.
        assert conn.autopilot is Autopilot.PX4 and conn.flavour.autopilot is Autopilot.PX4
        assert conn.status()["foreign_frames"] == 3
    finally:
        await fake.close()
        await conn.close()


async def test_stream_check_waits_for_the_ekf(free_udp_port):
    # Given an ArduPilot at 10x real time whose EKF streams LOCAL_POSITION_NED only from 40 s (the
    # fake streams 20 Hz of its time; 10 Hz is asked for)
    port = free_udp_port()
    with capture_logs() as logs:
        conn, _bus = await connect(f"udpin:127.0.0.1:{port}", timeout_s=5.0, odometry_rate_hz=10.0)
        fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", ardupilot=True, rate=10.0)
        fake.position_after_s = 40.0
        await fake.start()
        try:
            await conn.wait_heartbeat(5)
            # Then the link keeps asking and says what it waits for, until odometry streams
            await wait_for(lambda: any(e["event"] == "odometry streaming" for e in logs), 20, "streaming")
            await asyncio.sleep(0.5)
        finally:
            await fake.close()
            await conn.close()
    assert sum(e["event"] == "odometry streaming" for e in logs) == 1
    waiting = [e for e in logs if e["event"] == "waiting for odometry"]
    assert len(waiting) >= 2 and all(e["log_level"] == "info" for e in waiting)
    assert any("LOCAL_POSITION_NED" in e["waiting_for"] for e in waiting)
    assert not any(e["log_level"] == "warning" for e in logs if "odometry" in e["event"])
    assert sum(c[0] == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and c[1] == 32 for c in fake.commands) > 5


async def test_waiting_for_the_heartbeat_is_said(free_udp_port, monkeypatch):
    monkeypatch.setattr(connection_mod, "WAIT_LOG_PERIOD_S", 0.2)
    port = free_udp_port()
    with capture_logs() as logs:
        conn, _bus = await connect(f"udpin:127.0.0.1:{port}")
        try:
            await asyncio.sleep(1.0)
        finally:
            await conn.close()
    waiting = [e for e in logs if e["event"] == "waiting for autopilot heartbeat"]
    assert len(waiting) >= 2
    assert all(e["url"] == f"udpin:127.0.0.1:{port}" and e["log_level"] == "info" for e in waiting)


async def test_servo_command_is_acknowledged_and_a_refusal_logged(free_udp_port):
    # Given an ArduPilot that refuses DO_SET_SERVO
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}")
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", ardupilot=True)
    fake.results[mavlink.MAV_CMD_DO_SET_SERVO] = mavlink.MAV_RESULT_DENIED
    await fake.start()
    try:
        await conn.wait_heartbeat(5)
        with capture_logs() as logs:
            # When the servo is commanded, the refusal is returned and logged with its result
            assert await conn.set_servo(0.3) is False
            # and once it is accepted, that is logged at info.
            del fake.results[mavlink.MAV_CMD_DO_SET_SERVO]
            assert await conn.set_servo(0.3) is True
        refused = [e for e in logs if e["event"] == "servo command refused"]
        assert len(refused) == 1 and refused[0]["log_level"] == "warning"
        assert refused[0]["result"] == "MAV_RESULT_DENIED"
        accepted = [e for e in logs if e["event"] == "servo command accepted"]
        assert len(accepted) == 1 and accepted[0]["log_level"] == "info"
        assert sum(c[0] == mavlink.MAV_CMD_DO_SET_SERVO for c in fake.commands) == 2
    finally:
        await fake.close()
        await conn.close()


async def test_tcpin_answers_only_the_identified_client(free_tcp_port):
    # Given a tcpin link, an autopilot connected as one TCP client and a forger as another
    port = free_tcp_port()
    conn, _bus = await connect(f"tcpin:127.0.0.1:{port}")
    forger = Forger(port, system=1, component=1, scheme="tcp")
    await forger.start()
    fake = FakeAutopilot(f"tcp:127.0.0.1:{port}")
    try:
        async with asyncio.timeout(5):
            await forger.transport.connected.wait()
        await asyncio.sleep(0.3)
        assert forger.rx_bytes == 0  # nothing is sent before the autopilot is identified
        await fake.start()
        await conn.wait_heartbeat(5)
        # When the forger sends heartbeats claiming HOLD and TIMESYNC requests, with the autopilot's ids
        for k in range(10):
            forger.send(px4_heartbeat(PX4_HOLD, ARMED))
            forger.send(mavlink.MAVLink_timesync_message(0, 1000 + k))
            await asyncio.sleep(0.1)
        # Then it gets nothing, the autopilot is still the one heard, and the forger is counted.
        assert forger.rx_bytes == 0
        assert fake.received["HEARTBEAT"] > 0
        assert conn.vehicle is not None and not conn.vehicle.armed
        assert conn.status()["foreign_datagrams"] > 0  # stream chunks, not frames: TCP merges them
    finally:
        await forger.close()
        await fake.close()
        await conn.close()


async def test_a_chunked_autopilot_statustext_is_logged_whole_once(free_udp_port):
    # Given a PX4 streaming
    conn, _bus, fake = await streaming_px4(free_udp_port())
    text = "Preflight Fail: Accel Sensor 0 missing, check the IMU wiring and reboot"
    assert len(text) > 50
    try:
        with capture_logs() as logs:
            # When it says something longer than one STATUSTEXT, in MAVLink 2 chunks (id 7)
            fake.send(mavlink.MAVLink_statustext_message(2, text[:50].encode(), 7, 0))
            fake.send(mavlink.MAVLink_statustext_message(2, text[50:].encode(), 7, 1))
            await wait_for(lambda: any(e["event"] == "autopilot says" for e in logs), 5, "statustext")
            await asyncio.sleep(0.2)
        # Then the daemon logs the whole text, once
        said = [e["text"] for e in logs if e["event"] == "autopilot says"]
        assert said == [text]
    finally:
        await fake.close()
        await conn.close()


async def test_a_signed_frame_captured_before_a_restart_is_refused_after_it(free_udp_port, tmp_path):
    key = bytes(range(32))
    good = SigningConfig(key, unsigned=UnsignedPolicy.REJECT)
    state = tmp_path / "autopilot_signing_state.json"
    # Given a signed link that heard a signed autopilot, and a frame of it captured on the way
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", signing=good, signing_state_file=str(state))
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", signing=SigningConfig(key))
    await fake.start()
    try:
        captured = fake.codec.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        await conn.wait_heartbeat(5)
        await asyncio.sleep(0.5)  # heartbeats after the captured one
        sent_before = conn.codec.signing_state().timestamp
    finally:
        await fake.close()
        await conn.close()
    # When the daemon restarts and the captured frame is played to it
    port = free_udp_port()
    conn, _bus = await connect(f"udpin:127.0.0.1:{port}", signing=good, signing_state_file=str(state))
    replayer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        replayer.sendto(captured, ("127.0.0.1", port))
        await wait_for(lambda: conn.codec.stats.rx_replayed >= 1, 5, "the replay refused")
        # Then it is refused as a replay, and its own timestamps go on past the ones it signed before
        assert conn.codec.stats.rx_messages == 0
        assert conn.codec.signing_state().timestamp > sent_before
    finally:
        replayer.close()
        await conn.close()
