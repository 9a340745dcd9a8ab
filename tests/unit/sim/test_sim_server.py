"""The asyncio shell on loopback: streaming to the default peer, following the last sender, pacing,
--duration, the truth log and the command line's exit codes. Binds 127.0.0.1 ephemeral ports only."""

from __future__ import annotations

import asyncio
import errno
import json
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.sim.arducopter import make_autopilot, rc_datagram
from flightd.sim.autopilot import Autopilot
from flightd.sim.main import main
from flightd.sim.scenario import Scenario, scenario_from_dict
from flightd.sim.server import LinkSpec, SimServer

RECV_TIMEOUT_S = 3.0  # generous: the sim streams HEARTBEAT at 1 Hz of sim time and runs at >= 1x


class Peer(asyncio.DatagramProtocol):
    """A UDP endpoint on 127.0.0.1 that decodes what it hears."""

    def __init__(self) -> None:
        self.codec = MavCodec(245, 190)
        self.msgs: asyncio.Queue[tuple[MAVLinkMessage, Any]] = asyncio.Queue()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.codec.decode(data, datagram=True):
            self.msgs.put_nowait((m, addr))

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def send(self, msg: MAVLinkMessage, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        self.transport.sendto(self.codec.encode(msg), addr)

    async def wait_for(self, mtype: str, timeout_s: float = RECV_TIMEOUT_S) -> tuple[MAVLinkMessage, Any]:
        async with asyncio.timeout(timeout_s):
            while True:
                m, addr = await self.msgs.get()
                if m.get_type() == mtype:
                    return m, addr


async def open_peer() -> Peer:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
    return proto


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_streams_to_default_peer_then_follows_last_sender() -> None:
    # Given a sim streaming to a default peer on each link
    off_default, gcs_default, other = await open_peer(), await open_peer(), await open_peer()
    ap = Autopilot(Scenario(), seed=1)
    server = SimServer(
        ap,
        [
            LinkSpec("offboard", "127.0.0.1", 0, off_default.port),
            LinkSpec("gcs", "127.0.0.1", 0, gcs_default.port),
        ],
        speed=4.0,
    )
    await server.start()
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    try:
        sim_off = ("127.0.0.1", server.bound_ports()["offboard"])
        # Then both default peers hear HEARTBEATs from the bound sockets
        hb, addr = await off_default.wait_for("HEARTBEAT")
        assert addr == sim_off and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        await gcs_default.wait_for("HEARTBEAT")
        # When another endpoint sends a TIMESYNC request to the offboard socket
        other.send(mavlink.MAVLink_timesync_message(0, 42), sim_off)
        reply, _ = await other.wait_for("TIMESYNC")
        assert reply.ts1 == 42 and reply.tc1 > 0
        # Then the offboard link answers and streams to it from now on
        await other.wait_for("HEARTBEAT")
        await other.wait_for("ATTITUDE_QUATERNION")
    finally:
        stop.set()
        report = await asyncio.wait_for(task, RECV_TIMEOUT_S)
        await server.close()
    assert report.steps > 0


async def test_duration_unpaced_and_truth_log(tmp_path: Path) -> None:
    ap = Autopilot(Scenario(), seed=1)
    path = tmp_path / "truth.jsonl"
    with path.open("w") as f:
        server = SimServer(
            ap,
            [
                LinkSpec("offboard", "127.0.0.1", 0, free_udp_port()),
                LinkSpec("gcs", "127.0.0.1", 0, free_udp_port()),
            ],
            speed=0.0,
            truth_log=f,
            duration_s=3.0,
        )
        await server.start()
        report = await asyncio.wait_for(server.run(asyncio.Event()), 30.0)
        await server.close()
    assert report.sim_s == pytest.approx(3.0)
    assert report.steps == 600
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert len(lines) == 61  # 20 Hz of sim time, t = 0 .. 3 s
    assert [x["t_s"] for x in lines[:3]] == [0.0, 0.05, 0.1]
    assert set(lines[-1]) >= {"t_s", "p_ned_m", "v_ned_mps", "q_wxyz", "mode", "armed", "servo_angle_rad"}
    assert lines[-1]["mode"] == "AUTO.LOITER" and lines[-1]["armed"] is False


async def test_pacing_follows_the_wall_clock_times_speed() -> None:
    ap = Autopilot(Scenario(), seed=1)
    server = SimServer(
        ap,
        [
            LinkSpec("offboard", "127.0.0.1", 0, free_udp_port()),
            LinkSpec("gcs", "127.0.0.1", 0, free_udp_port()),
        ],
        speed=4.0,
        duration_s=2.0,
    )
    await server.start()
    t0 = time.monotonic()
    report = await asyncio.wait_for(server.run(asyncio.Event()), 10.0)
    wall_s = time.monotonic() - t0
    await server.close()
    assert report.sim_s == pytest.approx(2.0)
    assert 0.45 <= wall_s <= 1.5  # 2 s of sim at 4x = 0.5 s; slack for a loaded CI machine
    assert report.capacity_steps_per_s > 1000  # at least 5x real time at 200 Hz physics


def test_main_rejects_a_bad_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("vehicle:\n  mass_kg: -1\n")
    assert main(["--scenario", str(bad)]) == 2
    assert "vehicle.mass_kg = -1" in capsys.readouterr().err


def test_main_runs_for_duration_and_writes_truth(tmp_path: Path) -> None:
    truth = tmp_path / "t.jsonl"
    args = [
        "--speed", "0", "--duration", "1", "--seed", "3", "--truth-log", str(truth),
        "--offboard-port", str(free_udp_port()), "--offboard-bind-port", "0",
        "--gcs-port", str(free_udp_port()), "--gcs-bind-port", "0", "--log-level", "warning",
    ]  # fmt: skip
    assert main(args) == 0
    assert len(truth.read_text().splitlines()) == 21


def _links(bind_port: int) -> list[LinkSpec]:
    return [
        LinkSpec("offboard", "127.0.0.1", bind_port, free_udp_port()),
        LinkSpec("gcs", "127.0.0.1", 0, free_udp_port()),
    ]


async def test_a_second_sim_on_the_same_fixed_port_fails_to_bind() -> None:
    # Given a sim bound to a fixed offboard port
    port = free_udp_port()
    first = SimServer(Autopilot(Scenario(), seed=1), _links(port))
    await first.start()
    try:
        # When a second sim binds the same port, it fails: the sockets do not share addresses
        second = SimServer(Autopilot(Scenario(), seed=1), _links(port))
        with pytest.raises(OSError) as err:
            await second.start()
        await second.close()
        assert err.value.errno == errno.EADDRINUSE
    finally:
        await first.close()


def test_main_says_address_in_use_on_one_line_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        args = [
            "--speed",
            "0",
            "--duration",
            "0.1",
            "--offboard-bind-port",
            str(port),
            "--gcs-bind-port",
            "0",
        ]
        assert main([*args, "--log-level", "error"]) == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("flightd sim:")]
    assert len(lines) == 1 and "address already in use" in lines[0].lower() and str(port) in lines[0]


async def test_ardupilot_sim_takes_rc_input_over_udp() -> None:
    # Given the ArduCopter personality with RC input on an ephemeral UDP port
    ap = make_autopilot(scenario_from_dict({"autopilot": {"flavour": "ardupilot"}}), seed=1)
    peer = await open_peer()
    links = [
        LinkSpec("offboard", "127.0.0.1", 0, peer.port),
        LinkSpec("gcs", "127.0.0.1", 0, free_udp_port()),
    ]
    server = SimServer(ap, links, speed=4.0, rc_port=0)
    await server.start()
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    try:
        hb, _ = await peer.wait_for("HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        # When a SITL-style RC datagram centres the throttle
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rc:
            rc.sendto(rc_datagram([1500] * 16), ("127.0.0.1", server.bound_ports()["rc"]))
            async with asyncio.timeout(RECV_TIMEOUT_S):
                while ap.rc_us[2] != 1500:
                    await asyncio.sleep(0.01)
        # Then the autopilot reads it
        assert ap.rc_packets == 1
    finally:
        stop.set()
        await asyncio.wait_for(task, RECV_TIMEOUT_S)
        await server.close()


def test_main_rc_port_needs_the_ardupilot_flavour(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--rc-port", "0", "--duration", "0.1", "--log-level", "error"]) == 2
    assert "--flavour ardupilot" in capsys.readouterr().err


def test_main_runs_the_ardupilot_flavour(tmp_path: Path) -> None:
    truth = tmp_path / "t.jsonl"
    args = [
        "--flavour", "ardupilot", "--rc-port", "0", "--speed", "0", "--duration", "1", "--truth-log", str(truth),
        "--offboard-port", str(free_udp_port()), "--offboard-bind-port", "0",
        "--gcs-port", str(free_udp_port()), "--gcs-bind-port", "0", "--log-level", "warning",
    ]  # fmt: skip
    assert main(args) == 0
    assert json.loads(truth.read_text().splitlines()[-1])["mode"] == "STABILIZE"


async def test_a_statustext_longer_than_50_characters_goes_out_in_mavlink2_chunks() -> None:
    # Given a sim and a ground station on its offboard link
    from flightd.operator.statustext import Reassembler

    gcs = await open_peer()
    ap = Autopilot(Scenario(), seed=1)
    server = SimServer(
        ap, [LinkSpec("offboard", "127.0.0.1", 0, gcs.port), LinkSpec("gcs", "127.0.0.1", 0, free_udp_port())]
    )
    await server.start()
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    try:
        # When it is sent a setpoint the sim refuses with a 53-character STATUSTEXT
        sim_off = ("127.0.0.1", server.bound_ports()["offboard"])
        mask = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET | 0b111111  # a force, position and velocity ignored
        gcs.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 1.0, 0, 0
            ),
            sim_off,
        )
        # Then the text arrives whole, in chunks sharing one id, numbered from 0
        asm, chunks, text = Reassembler(), [], None
        async with asyncio.timeout(RECV_TIMEOUT_S):
            while text is None:
                m, _ = await gcs.wait_for("STATUSTEXT")
                chunks.append((m.id, m.chunk_seq))
                text = asm.feed(1, 1, m.id, m.chunk_seq, m.text)
        assert text == "SET_POSITION_TARGET_LOCAL_NED: FORCE is not supported"
        assert [seq for _, seq in chunks] == [0, 1] and chunks[0][0] == chunks[1][0] != 0
    finally:
        stop.set()
        await asyncio.wait_for(task, RECV_TIMEOUT_S)
        await server.close()
