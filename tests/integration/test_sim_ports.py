"""Two `flightd sim` on the same ports: the second refuses to start, in one line naming the port.

On Linux SO_REUSEADDR lets two UDP sockets bind one port and the kernel then splits the datagrams
between them, so two simulators (or a simulator and a stale one) would each get part of a
daemon's setpoints without a word. The simulator binds exclusively; this is the check, with two
real simulator processes.
"""

from __future__ import annotations

import asyncio

import pytest

from flightd.harness import free_udp_port, spawn

from .test_bad_input import assert_one_clear_line, run_child

pytestmark = pytest.mark.timeout(120)


async def test_a_second_sim_on_the_same_ports_exits_2_with_one_address_in_use_line() -> None:
    offboard, gcs = free_udp_port(), free_udp_port()
    # Streaming to free ports, not the defaults another test's daemon may listen on
    to = ["--offboard-port", str(free_udp_port()), "--gcs-port", str(free_udp_port())]
    ports = ["--offboard-bind-port", str(offboard), "--gcs-bind-port", str(gcs), *to]
    first = await spawn("sim", ["sim", "--speed", "1", *ports])
    try:
        await first.wait_event("sim ready", 30.0)
        second = await asyncio.to_thread(run_child, ["sim", "--speed", "1", "--duration", "5", *ports])
        assert_one_clear_line(second, [str(offboard), "address already in use"])
        assert first.proc.returncode is None  # the first one keeps its ports and runs on
    finally:
        await first.stop()
