"""Shared test fixtures.

`free_udp_port()` / `free_tcp_port()` return a port on 127.0.0.1 that was free a moment ago (the
kernel picks it when binding port 0). Tests bind only the loopback address.

Hypothesis runs derandomized (the same examples every run, seeded from each test) so a failure
reproduces; HYPOTHESIS_PROFILE=explore draws fresh examples each run to search further.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

# The package is not installed into the venv; make `import flightd` work from a plain `pytest` run.
_REPO_ROOT = str(Path(__file__).resolve().parents[1])
if _REPO_ROOT not in sys.path:
    sys.path.insert(0, _REPO_ROOT)

LOOPBACK = "127.0.0.1"

# No per-example deadline: on a loaded machine an example's wall time says nothing about the code
# (a 200 ms default deadline failed a pure-function property at load average 13).
settings.register_profile("deterministic", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))


def _free_port(kind: socket.SocketKind) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody had bound when this returned."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nobody had bound when this returned."""
    return _free_port(socket.SOCK_STREAM)


@pytest.fixture(name="free_udp_port")
def free_udp_port_fixture() -> Callable[[], int]:
    """Call it for each port a test needs: `port = free_udp_port()`."""
    return free_udp_port


@pytest.fixture(name="free_tcp_port")
def free_tcp_port_fixture() -> Callable[[], int]:
    """Call it for each port a test needs: `port = free_tcp_port()`."""
    return free_tcp_port
