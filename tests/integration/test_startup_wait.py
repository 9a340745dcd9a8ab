"""A daemon with no autopilot says, at info and every few seconds, what it waits for and why: the
serial device is missing, nothing arrives on the link, or frames arrive but no flight controller's
heartbeat. (It said only that it waited, and serial open errors went to the debug level.)"""

from __future__ import annotations

import asyncio
import socket

import pytest

from flightd.harness import free_udp_port, spawn
from flightd.link.codec import MavCodec, mavlink

pytestmark = pytest.mark.timeout(120)

PATIENCE_S = 30.0  # the lines come every 5 s; a busy machine may start the daemon slowly


async def _daemon(url: str):
    return await spawn(
        "daemon",
        [
            "run",
            "--profile",
            "profiles/sitl.yaml",
            "--set",
            f"autopilot.url={url}",
            "--set",
            "autopilot.connect_timeout_s=120",
            "--set",
            f"operator.url=udpin:127.0.0.1:{free_udp_port()}",
        ],
    )


async def _two_waiting_lines(daemon) -> list[dict]:
    await daemon.wait_event("waiting for autopilot heartbeat", PATIENCE_S)
    async with asyncio.timeout(PATIENCE_S):
        while len(daemon.find("waiting for autopilot heartbeat")) < 2:
            await asyncio.sleep(0.2)
    lines = daemon.find("waiting for autopilot heartbeat")
    assert all(e["level"] == "info" for e in lines)
    return lines


async def test_a_missing_serial_device_is_named() -> None:
    daemon = await _daemon("serial:/dev/ttyNOPE7:921600")
    try:
        lines = await _two_waiting_lines(daemon)
        assert "/dev/ttyNOPE7" in lines[-1]["why"] and "missing" in lines[-1]["why"], lines[-1]
        # The open error itself is logged at info once, not at debug on every retry
        opened = [e for e in daemon.events if e.get("event") == "link transport cannot open"]
        assert len(opened) == 1 and opened[0]["level"] == "info", opened
    finally:
        await daemon.stop()


async def test_silence_and_frames_without_a_flight_controller_are_told_apart() -> None:
    port = free_udp_port()
    daemon = await _daemon(f"udpin:127.0.0.1:{port}")
    try:
        lines = await _two_waiting_lines(daemon)
        assert f"udpin:127.0.0.1:{port}" in lines[-1]["why"] and "nothing received" in lines[-1]["why"]
        # When a ground station (not a flight controller) talks to the port
        gcs = MavCodec(255, 190)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            seen = len(daemon.find("waiting for autopilot heartbeat"))
            async with asyncio.timeout(PATIENCE_S):
                while len(daemon.find("waiting for autopilot heartbeat")) < seen + 2:
                    s.sendto(
                        gcs.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), ("127.0.0.1", port)
                    )
                    await asyncio.sleep(0.5)
        why = daemon.find("waiting for autopilot heartbeat")[-1]["why"]
        assert "no flight controller heartbeat" in why and "255/190" in why, why
    finally:
        await daemon.stop()
