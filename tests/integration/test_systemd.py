"""The systemd unit verifies, and the daemon speaks the sd_notify protocol (READY, STATUS, WATCHDOG)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightd.harness import REPO_ROOT, free_udp_port
from flightd.notify import LoopWatchdog, SystemdNotifier

UNIT = REPO_ROOT / "systemd" / "flightd.service"
pytestmark = pytest.mark.timeout(60)


def test_unit_has_the_service_contract():
    text = UNIT.read_text()
    for directive in (
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "User=flightd",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "DevicePolicy=closed",
        "EnvironmentFile=/etc/flightd/flightd.env",
        "--profile ${FLIGHTD_PROFILE}",
    ):
        assert directive in text, directive


# Serial device classes (the major's name in /proc/devices, as DeviceAllow=char-NAME takes it) of the
# boards a flight controller's UART or USB hangs on.
SERIAL_CLASSES = {
    "ttyTHS": "Jetson UART (/dev/ttyTHS*)",
    "ttyAMA": "Raspberry Pi PL011 UART (/dev/ttyAMA*)",
    "ttyS": "Raspberry Pi mini UART, x86 8250 (/dev/ttyS*)",
    "ttyUSB": "USB serial adapter (/dev/ttyUSB*)",
    "ttyACM": "flight controller on USB (/dev/ttyACM*)",
}


def _device_allow(text: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        if line.startswith("DeviceAllow="):
            spec, _, access = line.removeprefix("DeviceAllow=").partition(" ")
            out[spec] = access.strip()
    return out


def test_unit_allows_the_serial_devices_of_jetson_raspberry_pi_and_usb():
    allowed = _device_allow(UNIT.read_text())
    for name, what in SERIAL_CLASSES.items():
        assert allowed.get(f"char-{name}") == "rw", f"DeviceAllow=char-{name} rw missing: {what}"


def test_every_serial_device_a_profile_names_is_allowed_by_the_unit():
    import re

    from flightd.config import load_profile
    from flightd.link.url import Scheme, parse_url

    allowed = _device_allow(UNIT.read_text())
    for path in sorted((REPO_ROOT / "profiles").glob("*.yaml")):
        p = load_profile(path)
        for url in (p.autopilot.url, p.operator.url):
            u = parse_url(url)
            if u.scheme is Scheme.SERIAL:
                cls = re.sub(r"\d+$", "", Path(u.device).name)
                assert allowed.get(f"char-{cls}") == "rw", f"{path.name}: {u.device} not in DeviceAllow"


def test_the_state_directory_is_writable_and_the_daemon_is_told_where_it_is():
    text = UNIT.read_text()
    assert "StateDirectory=flightd" in text
    rw = next(line for line in text.splitlines() if line.startswith("ReadWritePaths="))
    assert "/var/lib/flightd" in rw.split("=", 1)[1].split()
    # systemd sets $STATE_DIRECTORY for a unit with StateDirectory=; nothing may override it
    assert "STATE_DIRECTORY=" not in (REPO_ROOT / "systemd" / "flightd.env").read_text()


def test_systemd_analyze_verify_passes(tmp_path):
    # The shipped unit names the install location; point it at this checkout's entry point to verify it here.
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze missing: .ci/run installs Debian's systemd package"
    flightd_bin = Path(sys.executable).parent / "flightd"
    assert flightd_bin.exists()
    unit = tmp_path / "flightd.service"
    unit.write_text(UNIT.read_text().replace("/opt/flightd/venv/bin/flightd", str(flightd_bin)))
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=30)
    # verify prints problems of *other* units on some hosts; ours must contribute none.
    ours = [line for line in (r.stdout + r.stderr).splitlines() if "flightd.service" in line]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr


def test_watchdog_gate_feeds_only_while_the_loop_steps():
    gate = LoopWatchdog()
    assert gate.should_feed(10)
    assert gate.should_feed(25)
    assert not gate.should_feed(25)  # the loop stalled: no ping, systemd restarts the service
    assert gate.should_feed(26)


def test_notifier_is_a_no_op_outside_systemd():
    n = SystemdNotifier(environ={})
    assert not n.enabled and not n.ready() and n.watchdog_s is None


def test_daemon_sends_ready_status_and_watchdog(tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.5)
    env = {**os.environ, "NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000", "FLIGHTD_LOG_JSON": "1"}
    env.pop("WATCHDOG_PID", None)
    port = free_udp_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flightd",
            "run",
            "--profile",
            "profiles/sitl.yaml",
            "--set",
            f"autopilot.url=udpin:127.0.0.1:{port}",
            "--set",
            "autopilot.connect_timeout_s=30",
        ],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    got: list[str] = []
    try:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and sum("WATCHDOG=1" in g for g in got) < 3:
            try:
                got.append(srv.recv(4096).decode())
            except TimeoutError:
                continue
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        while True:
            try:
                got.append(srv.recv(4096).decode())
            except (TimeoutError, OSError):
                break
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.close()
    assert any(g.startswith("READY=1") for g in got), got
    assert sum("WATCHDOG=1" in g for g in got) >= 3, got
    assert any(g.startswith("STATUS=") and "waiting" in g for g in got), got
    # systemctl status says why the autopilot is not heard
    assert any(
        g.startswith("STATUS=") and f"udpin:127.0.0.1:{port}" in g and "nothing received" in g for g in got
    ), got
    assert any("STOPPING=1" in g for g in got), got
    assert proc.returncode == 0


def test_unit_starts_the_daemon_at_the_latency_priority_without_a_capability():
    # The service manager applies Nice= before it drops privileges, so the pixel-to-setpoint
    # threads start at LATENCY_NICE although the unit grants no CAP_SYS_NICE.
    from flightd.priority import LATENCY_NICE

    nice = [line.removeprefix("Nice=") for line in UNIT.read_text().splitlines() if line.startswith("Nice=")]
    assert nice == [str(LATENCY_NICE)], nice
    assert "AmbientCapabilities=\n" in UNIT.read_text()  # still no capabilities
