"""SITL check: the real MAVSDK (native binding, asyncio API) connects to `flightd sim` running as a
separate process, reads telemetry, arms, takes off, flies north in OFFBOARD and stops offboard.

Loopback only, free ports, a fixed seed. The sim runs at SIM_SPEED x real time.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import pytest

pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

pytestmark = pytest.mark.sitl

REPO = Path(__file__).resolve().parents[2]
SIM_SPEED = 2.0
SIM_SEED = 11
SIM_START_TIMEOUT_S = 20.0  # python start-up and imports on a loaded 2-core machine, then "sim ready"
CONNECT_TIMEOUT_S = 15.0  # MAVSDK's first_autopilot: needs the first HEARTBEAT
TELEMETRY_TIMEOUT_S = 10.0  # first sample of a telemetry stream
ACTION_TIMEOUT_S = 15.0  # one MAVSDK command round trip, its retries included
CLIMB_TIMEOUT_S = 20.0  # AUTO.TAKEOFF to 2.5 m takes ~3 s of sim time
FLY_NORTH_WALL_S = 2.0  # 4 s of sim time at 1 m/s north
EXIT_TIMEOUT_S = 10.0  # the sim process ends after SIGTERM / SIGINT

T = TypeVar("T")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def sim_process(
    log_path: Path, offboard_port: int, gcs_port: int, *extra: str
) -> Iterator[subprocess.Popen[bytes]]:
    cmd = [
        sys.executable, "-m", "flightd.sim.main", "--speed", str(SIM_SPEED), "--seed", str(SIM_SEED),
        "--host", "127.0.0.1", "--offboard-port", str(offboard_port), "--offboard-bind-port", "0",
        "--gcs-port", str(gcs_port), "--gcs-bind-port", "0", *extra,
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO), "FLIGHTD_LOG_JSON": "1"}
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(EXIT_TIMEOUT_S)


def wait_for_log_line(log_path: Path, needle: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if needle in log_path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no {needle!r} from the sim within {timeout_s} s; log:\n{log_path.read_text()}")


async def first(gen: AsyncIterator[T], timeout_s: float = TELEMETRY_TIMEOUT_S) -> T:
    return await until(gen, lambda _: True, timeout_s)


async def until(gen: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float) -> T:
    """The first item of a MAVSDK subscription that satisfies `pred`; unsubscribes afterwards."""

    async def scan() -> T:
        async for x in gen:
            if pred(x):
                return x
        raise AssertionError("subscription ended")

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await gen.aclose()  # type: ignore[attr-defined]


async def test_mavsdk_flies_the_sim_north_in_offboard(tmp_path: Path) -> None:
    port, gcs_port = free_udp_port(), free_udp_port()
    log_path = tmp_path / "sim.log"
    # The default scene's wall stands 3 m north: flying 4 m north would put the 1 m end effector
    # against it (the contact model stops the vehicle there), so this flight goes without it.
    scenario = tmp_path / "open_field.yaml"
    scenario.write_text("name: open_field\ncontact:\n  enabled: false\n")
    with sim_process(log_path, port, gcs_port, "--scenario", str(scenario)) as proc:
        wait_for_log_line(log_path, "sim ready", proc, SIM_START_TIMEOUT_S)
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await asyncio.wait_for(mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}"), ACTION_TIMEOUT_S)
            system = await asyncio.wait_for(
                mavsdk.first_autopilot(timeout_s=CONNECT_TIMEOUT_S), CONNECT_TIMEOUT_S + 5.0
            )
            assert system is not None, f"no autopilot found; sim log:\n{log_path.read_text()}"
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

            # Telemetry: global position at home, a unit attitude quaternion, local position on the ground
            pos = await first(telemetry.subscribe_position())
            assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-5)
            assert pos.longitude_deg == pytest.approx(8.545594, abs=1e-5)
            q = await first(telemetry.subscribe_attitude_quaternion())
            assert math.sqrt(q.w**2 + q.x**2 + q.y**2 + q.z**2) == pytest.approx(1.0, abs=1e-3)
            pv0 = await first(telemetry.subscribe_position_velocity_ned())
            assert abs(pv0.position.down_m) < 0.05
            assert await first(telemetry.subscribe_flight_mode()) == FlightMode.HOLD

            # Arm and take off (AUTO.TAKEOFF to MIS_TAKEOFF_ALT = 2.5 m)
            await asyncio.wait_for(action.arm(), ACTION_TIMEOUT_S)
            assert await until(telemetry.subscribe_armed(), bool, TELEMETRY_TIMEOUT_S)
            await asyncio.wait_for(action.takeoff(), ACTION_TIMEOUT_S)
            up = await until(
                telemetry.subscribe_position_velocity_ned(),
                lambda p: p.position.down_m < -2.0,
                CLIMB_TIMEOUT_S,
            )
            assert await first(telemetry.subscribe_in_air())

            # Offboard: velocity north, yaw north
            await asyncio.wait_for(
                offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)), ACTION_TIMEOUT_S
            )
            await asyncio.wait_for(offboard.start(), ACTION_TIMEOUT_S)
            assert await until(
                telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, TELEMETRY_TIMEOUT_S
            )
            await asyncio.sleep(FLY_NORTH_WALL_S)
            pv = await first(telemetry.subscribe_position_velocity_ned())
            moved_n = pv.position.north_m - up.position.north_m
            moved_e = pv.position.east_m - up.position.east_m
            assert moved_n >= 1.0, f"moved only {moved_n:.2f} m north"
            assert abs(moved_e) < 0.3
            assert pv.velocity.north_m_s == pytest.approx(1.0, abs=0.15)

            # Stop offboard: PX4 (and the sim) go to Hold
            await asyncio.wait_for(offboard.stop(), ACTION_TIMEOUT_S)
            assert await until(
                telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, TELEMETRY_TIMEOUT_S
            )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(EXIT_TIMEOUT_S) == 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sim_exits_cleanly_on_signal(tmp_path: Path, sig: signal.Signals) -> None:
    log_path = tmp_path / "sim.log"
    with sim_process(log_path, free_udp_port(), free_udp_port()) as proc:
        wait_for_log_line(log_path, "sim ready", proc, SIM_START_TIMEOUT_S)
        proc.send_signal(sig)
        assert proc.wait(EXIT_TIMEOUT_S) == 0
    text = log_path.read_text()
    assert "sim stopped" in text and "Traceback" not in text
