"""The harness's loopback ports cannot be taken by a flight beside this one.

Two flights side by side (campaign workers, a demo beside a test) used to pick "free" ports by
binding port 0 and closing: the kernel then handed the same port to the other flight's port-0 bind
before this flight's daemon or ground station bound it (LinkBindError). A picked port now lies
outside the kernel's ephemeral range, so no port-0 bind can get it, and is reserved by a lock that
every flightd picker respects until the flight releases it.
"""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from flightd import harness
from flightd.harness import LOOPBACK, SitlPorts, ephemeral_port_range

pytestmark = pytest.mark.timeout(60)


def test_picked_ports_lie_outside_the_kernels_ephemeral_range() -> None:
    lo, hi = ephemeral_port_range()
    ports = SitlPorts.pick()
    try:
        for p in (ports.offboard, ports.gcs, ports.operator):
            assert not lo <= p <= hi, f"port {p} is one a port-0 bind elsewhere may get"
        assert len({ports.offboard, ports.gcs, ports.operator}) == 3
    finally:
        ports.release()


def test_many_port_zero_binds_never_get_a_picked_port() -> None:
    ports = SitlPorts.pick()
    held: list[socket.socket] = []
    try:
        for _ in range(500):  # a busy neighbour binding port 0 over and over
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((LOOPBACK, 0))
            held.append(s)
        taken = {s.getsockname()[1] for s in held}
        assert not taken & {ports.offboard, ports.gcs, ports.operator}
        for p in (ports.offboard, ports.gcs, ports.operator):  # and each still binds
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind((LOOPBACK, p))
    finally:
        for s in held:
            s.close()
        ports.release()


def test_a_port_reserved_by_another_process_is_not_picked(monkeypatch: pytest.MonkeyPatch) -> None:
    code = (
        "import sys; from flightd.harness import free_udp_port; p = free_udp_port(); "
        "print(p, flush=True); sys.stdin.read()"
    )
    other = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert other.stdout is not None
        theirs = int(other.stdout.readline())
        # the first candidate this process draws is the other's port: it must be passed over
        draws = iter([theirs, theirs + 1 if theirs + 1 < ephemeral_port_range()[0] else theirs - 1])
        monkeypatch.setattr(harness, "_candidate_port", lambda lo, hi: next(draws))
        mine = harness.free_udp_port()
        assert mine != theirs
        harness.release_port(mine)
    finally:
        assert other.stdin is not None
        other.stdin.close()
        other.wait(timeout=30)


def test_a_released_port_can_be_picked_again(monkeypatch: pytest.MonkeyPatch) -> None:
    p = harness.free_udp_port()
    harness.release_port(p)
    monkeypatch.setattr(harness, "_candidate_port", lambda lo, hi: p)
    assert harness.free_udp_port() == p
    harness.release_port(p)
