"""Transports on real loopback sockets: one owner per listening port, and a udpin link locked to
the peer the connection identified."""

from __future__ import annotations

import asyncio
import errno
import socket
from collections.abc import Callable
from typing import Any

import pytest

from flightd.bus import Bus
from flightd.link.connection import LinkConfig, MavlinkConnection
from flightd.link.transport import LinkBindError, UdpTransport, describe_open_error, make_transport
from flightd.link.url import parse_url


def _ignore(_data: bytes, _peer: Any) -> None:
    pass


@pytest.mark.parametrize("scheme", ["udpin", "tcpin"])
async def test_a_second_listener_on_the_same_port_fails_naming_the_url(
    scheme: str, free_udp_port: Callable[[], int], free_tcp_port: Callable[[], int]
) -> None:
    # Given one listening transport
    port = free_udp_port() if scheme == "udpin" else free_tcp_port()
    url = f"{scheme}:127.0.0.1:{port}"
    first = make_transport(parse_url(url), _ignore)
    await first.start()
    second = make_transport(parse_url(url), _ignore)
    try:
        # When a second one binds the same port, it fails with the URL in one clear message
        with pytest.raises(LinkBindError) as err:
            await second.start()
        assert (
            str(err.value) == f"{url}: address already in use (another flightd or ground station holds it?)"
        )
        assert isinstance(err.value, OSError)
    finally:
        await second.close()
        await first.close()


def test_no_listening_socket_sets_so_reuseaddr_on_udp(free_udp_port: Callable[[], int]) -> None:
    # A plain socket that sets SO_REUSEADDR must not be able to share a udpin port either.
    async def run() -> None:
        port = free_udp_port()
        tr = UdpTransport(parse_url(f"udpin:127.0.0.1:{port}"), _ignore)
        await tr.start()
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                with pytest.raises(OSError):
                    s.bind(("127.0.0.1", port))
        finally:
            await tr.close()

    asyncio.run(run())


async def test_tcpin_keeps_so_reuseaddr_to_rebind_after_a_restart_and_still_owns_its_port(
    free_tcp_port: Callable[[], int],
) -> None:
    # tcpin sets SO_REUSEADDR. On a TCP listener (Linux) that only lets a restarted daemon bind
    # while connections it closed linger in TIME_WAIT; a second listener still fails (test above).
    port = free_tcp_port()
    url = parse_url(f"tcpin:127.0.0.1:{port}")
    first = make_transport(url, _ignore)
    await first.start()
    # Given a station connected, and the daemon closing first (its side goes to TIME_WAIT)
    _reader, writer = await asyncio.open_connection("127.0.0.1", port)
    await asyncio.sleep(0.1)
    await first.close()
    await asyncio.sleep(0.1)
    writer.close()
    # Then a listener without SO_REUSEADDR could not take the port back for a minute ...
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as plain, pytest.raises(OSError):
        plain.bind(("127.0.0.1", port))
    # ... and the restarted tcpin link can
    again = make_transport(url, _ignore)
    try:
        await again.start()
        # while a plain socket asking for SO_REUSEADDR still cannot share the listening port
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as other:
            other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with pytest.raises(OSError):
                other.bind(("127.0.0.1", port))
                other.listen()
    finally:
        await again.close()


async def test_a_second_daemon_link_on_the_same_port_fails_at_start(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    a = MavlinkConnection(LinkConfig(url=f"udpin:127.0.0.1:{port}"), Bus())
    await a.start()
    b = MavlinkConnection(LinkConfig(url=f"udpin:127.0.0.1:{port}"), Bus())
    try:
        with pytest.raises(LinkBindError, match=f"udpin:127.0.0.1:{port}: address already in use"):
            await b.start()
    finally:
        await b.close()
        await a.close()


async def test_udpin_locked_to_a_peer_drops_and_counts_everyone_else(
    free_udp_port: Callable[[], int],
) -> None:
    # Given a udpin transport that has heard two senders and is then locked to the first
    port = free_udp_port()
    got: list[tuple[bytes, Any]] = []
    server = UdpTransport(parse_url(f"udpin:127.0.0.1:{port}"), lambda d, p: got.append((d, p)))
    server.learn_peer = False
    await server.start()
    heard: dict[str, list[bytes]] = {"a": [], "b": []}
    a = UdpTransport(parse_url(f"udpout:127.0.0.1:{port}"), lambda d, _p: heard["a"].append(d))
    b = UdpTransport(parse_url(f"udpout:127.0.0.1:{port}"), lambda d, _p: heard["b"].append(d))
    await a.start()
    await b.start()
    try:
        a.send(b"from a")
        b.send(b"from b")
        async with asyncio.timeout(5):
            while len(got) < 2:
                await asyncio.sleep(0.01)
        # Unlocked and not learning, it sends nothing to anyone
        server.send(b"nobody")
        assert server.tx_dropped == 1
        peer_a = next(p for d, p in got if d == b"from a")
        server.lock_peer(peer_a)
        # When both send again and the server replies
        got.clear()
        a.send(b"from a")
        b.send(b"from b")
        async with asyncio.timeout(5):
            while server.rx_foreign < 1 or not got:
                await asyncio.sleep(0.01)
        server.send(b"reply")
        async with asyncio.timeout(5):
            while not heard["a"]:
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        # Then only the locked peer is heard and answered; the other is counted.
        assert [d for d, _ in got] == [b"from a"]
        assert heard == {"a": [b"reply"], "b": []}
        assert server.rx_foreign == 1
    finally:
        for t in (a, b, server):
            await t.close()


@pytest.mark.parametrize(
    ("url", "err", "words"),
    [
        ("serial:/dev/ttyAMA0:921600", OSError(errno.ENOENT, "No such file"), ["/dev/ttyAMA0", "missing"]),
        (
            "serial:/dev/ttyTHS1:921600",
            OSError(errno.EACCES, "Permission denied"),
            ["/dev/ttyTHS1", "permission denied", "dialout", "DeviceAllow"],
        ),
        ("serial:/dev/ttyS0:57600", OSError(errno.EBUSY, "busy"), ["/dev/ttyS0", "busy"]),
        (
            "tcp:127.0.0.1:5760",
            ConnectionRefusedError(errno.ECONNREFUSED, "refused"),
            ["127.0.0.1:5760", "refused"],
        ),
        ("tcp:10.0.0.2:5760", TimeoutError(), ["10.0.0.2:5760", "timed out"]),
    ],
)
def test_an_open_error_is_told_in_an_operator_s_words(url: str, err: BaseException, words: list[str]) -> None:
    text = describe_open_error(parse_url(url), err)
    for w in words:
        assert w in text, text
