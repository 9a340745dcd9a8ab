"""Asyncio byte transports for MAVLink links, made from a `LinkUrl`.

A transport moves bytes only; framing is the codec's job. `on_bytes(data, peer)` is called for
every datagram / stream chunk. `send(data)` never blocks: a datagram link with no peer yet, or a
stream link that is down, drops the bytes and counts them. Stream transports (tcp, serial)
reconnect on their own with a capped back-off; `tcpin` serves any number of clients.
`send_to(data, peer)` sends to one peer of a listening transport (udpin: an address, tcpin: a
client connection), the key its bytes arrived with: a server answering several stations.

A listening transport (udpin, tcpin) can be locked to one peer (`lock_peer`): from then on it
hears and answers only that peer (udpin: its address and port; tcpin: that one client
connection) and counts what else arrives in `rx_foreign`; `unlock()` hears everyone again (to find
the same peer restarted elsewhere) while still answering no one new. With `learn_peer` off, an
unlocked listening transport sends nothing at all instead of answering whoever sent last.
A port another process already holds fails `start()` with LinkBindError naming the URL.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
from collections.abc import Callable
from typing import Any

from flightd.link.url import LinkUrl, Scheme
from flightd.log import get_logger

OnBytes = Callable[[bytes, Any], None]

RECONNECT_MIN_S = 0.2  # first retry after a stream link drops
RECONNECT_MAX_S = 5.0  # cap of the exponential back-off
TCP_CONNECT_TIMEOUT_S = 3.0  # one connect attempt

log = get_logger("flightd.link.transport")


class LinkBindError(OSError):
    """A listening link could not bind its port; the message names the URL."""

    def __init__(self, url: LinkUrl, cause: OSError) -> None:
        if cause.errno == errno.EADDRINUSE:
            what = "address already in use (another flightd or ground station holds it?)"
        else:
            what = f"cannot bind: {cause.strerror or cause}"
        super().__init__(cause.errno, f"{url}: {what}")
        self.url = url

    def __str__(self) -> str:
        return str(self.strerror)


def describe_open_error(url: LinkUrl, e: BaseException) -> str:
    """Why a stream link did not open, in an operator's words (pyserial's SerialException is an
    OSError carrying the errno)."""
    code = getattr(e, "errno", None)
    where = url.device if url.scheme is Scheme.SERIAL else f"{url.host}:{url.port}"
    if isinstance(e, TimeoutError):
        return f"connecting to {where} timed out"
    if code == errno.ENOENT:
        return f"device {where} missing (not plugged in, or another name: ls /dev/tty*)"
    if code in (errno.EACCES, errno.EPERM):
        return (
            f"permission denied on {where} (the user needs the dialout group; "
            "under systemd the device class must be in the unit's DeviceAllow)"
        )
    if code == errno.EBUSY:
        return f"{where} busy (another program holds it: a console on the UART?)"
    if code == errno.ECONNREFUSED:
        return f"connection refused by {where} (nothing listens there)"
    text = getattr(e, "strerror", None) or str(e) or type(e).__name__
    return f"{where}: {text}"


class Transport:
    """Base: counters and the callback; subclasses implement `start`, `send`, `close`."""

    datagram = False

    def __init__(self, url: LinkUrl, on_bytes: OnBytes) -> None:
        self.url = url
        self.on_bytes = on_bytes
        self.tx_dropped = 0
        self.rx_foreign = 0  # datagrams / chunks from other than the locked peer, dropped
        self.last_foreign_peer: Any = None
        self.connects = 0
        self.connected = asyncio.Event()
        self.open_error = ""  # stream links: why the last open failed ("" while up or not tried)

    def peer_key(self, peer: Any) -> Any:
        """What identifies the sender of bytes delivered with `peer` (None: the only one there is)."""
        return None

    def lock_peer(self, peer: Any) -> None:
        """Hear and answer only the sender of bytes delivered with `peer` from now on."""

    def unlock(self) -> None:
        """Hear everyone again (the locked peer is still the only one answered until the next lock)."""

    async def start(self) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def send_to(self, data: bytes, peer: Any) -> None:
        """Send to one peer of a listening transport (the key its bytes arrived with); a link with
        one peer sends to that one."""
        self.send(data)

    async def close(self) -> None:
        raise NotImplementedError

    def _deliver(self, data: bytes, peer: Any) -> None:
        try:
            self.on_bytes(data, peer)
        except Exception:  # a bug downstream must not kill the socket reader
            log.exception("on_bytes handler failed", url=str(self.url))


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on loopback when nobody listens yet: expected, just count it.
        self.owner.tx_errors += 1


class UdpTransport(Transport):
    """udpin: bound, replies to the most recent sender (or, locked, to one peer only).
    udpout: sends to a fixed address and hears only it."""

    datagram = True

    def __init__(self, url: LinkUrl, on_bytes: OnBytes, *, bind_port_for_out: int = 0) -> None:
        super().__init__(url, on_bytes)
        self._tr: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self.locked = False
        self.learn_peer = True  # udpin: answer whoever sent last until locked
        self.tx_errors = 0
        self._bind_port_for_out = bind_port_for_out

    def peer_key(self, peer: Any) -> Any:
        return (peer[0], peer[1]) if peer is not None else None

    def lock_peer(self, peer: Any) -> None:
        self.peer = self.peer_key(peer)
        self.locked = True
        self.connected.set()

    def unlock(self) -> None:
        self.locked = False

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._tr is not None
        return self._tr.get_extra_info("sockname")[:2]  # type: ignore[no-any-return]

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.url.scheme is Scheme.UDPIN:
            # No SO_REUSEADDR: on UDP it would let a second process bind the same port and take
            # the vehicle's datagrams; a port in use must fail here.
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((self.url.host, self.url.port))
            except OSError as e:
                sock.close()
                raise LinkBindError(self.url, e) from None
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(
                ("127.0.0.1" if self.url.host.startswith("127.") else "0.0.0.0", self._bind_port_for_out)
            )
            self.peer = (self.url.host, self.url.port)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.setblocking(False)
        self._tr, _ = await loop.create_datagram_endpoint(lambda: _DatagramProtocol(self), sock=sock)
        self.connects += 1
        if self.peer is not None:
            self.connected.set()

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        peer = (addr[0], addr[1])
        if self.url.scheme is Scheme.UDPIN and not self.locked:
            if self.learn_peer and peer != self.peer:
                self.peer = peer
                self.connected.set()
        elif peer != self.peer:
            self.rx_foreign += 1  # udpout, or a locked udpin, hears only its own peer
            self.last_foreign_peer = peer
            return
        self._deliver(data, addr)

    def send(self, data: bytes) -> None:
        if self._tr is None or self.peer is None or self._tr.is_closing():
            self.tx_dropped += 1
            return
        self._tr.sendto(data, self.peer)

    def send_to(self, data: bytes, peer: Any) -> None:
        addr = (peer[0], peer[1])
        if self._tr is None or self._tr.is_closing():
            self.tx_dropped += 1
            return
        self._tr.sendto(data, addr)

    async def close(self) -> None:
        if self._tr is not None:
            self._tr.close()
            self._tr = None


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, on_data: Callable[[bytes], None], on_lost: Callable[[], None]) -> None:
        self._on_data = on_data
        self._on_lost = on_lost
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        self._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost()


class _ReconnectingStream(Transport):
    """A client stream (tcp, serial) kept up by a background task."""

    def __init__(self, url: LinkUrl, on_bytes: OnBytes) -> None:
        super().__init__(url, on_bytes)
        self._proto: _StreamProtocol | None = None
        self._lost = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._closing = False

    async def _open(self) -> _StreamProtocol:
        raise NotImplementedError

    async def start(self) -> None:
        self._task = asyncio.create_task(self._keep_up(), name=f"transport {self.url}")

    async def _keep_up(self) -> None:
        backoff = RECONNECT_MIN_S
        while not self._closing:
            try:
                self._lost.clear()
                self._proto = await self._open()
                self.connects += 1
                self.open_error = ""
                self.connected.set()
                log.info("link transport up", url=str(self.url), connects=self.connects)
                backoff = RECONNECT_MIN_S
                await self._lost.wait()
                log.warning("link transport lost", url=str(self.url))
            except (OSError, TimeoutError) as e:
                why = describe_open_error(self.url, e)
                # Said at info when the reason is new; the retries behind it at debug.
                if why != self.open_error:
                    log.info("link transport cannot open", url=str(self.url), why=why)
                else:
                    log.debug("link transport connect failed", url=str(self.url), error=str(e))
                self.open_error = why
            self.connected.clear()
            self._proto = None
            if self._closing:
                return
            await asyncio.sleep(backoff)
            backoff = min(RECONNECT_MAX_S, backoff * 2)

    def _make_protocol(self) -> _StreamProtocol:
        return _StreamProtocol(lambda d: self._deliver(d, None), self._lost.set)

    def send(self, data: bytes) -> None:
        p = self._proto
        if p is None or p.transport is None or p.transport.is_closing():
            self.tx_dropped += 1
            return
        p.transport.write(data)

    def drop(self) -> None:
        """Force a reconnect (used when the link layer declares the peer lost)."""
        p = self._proto
        if p is not None and p.transport is not None:
            p.transport.close()

    async def close(self) -> None:
        self._closing = True
        self.drop()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


class TcpClientTransport(_ReconnectingStream):
    async def _open(self) -> _StreamProtocol:
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(TCP_CONNECT_TIMEOUT_S):
            _, proto = await loop.create_connection(self._make_protocol, self.url.host, self.url.port)
        return proto


class SerialTransport(_ReconnectingStream):
    async def _open(self) -> _StreamProtocol:
        import serial_asyncio  # type: ignore[import-untyped]

        loop = asyncio.get_running_loop()
        _, proto = await serial_asyncio.create_serial_connection(
            loop, self._make_protocol, self.url.device, baudrate=self.url.baud
        )
        return proto  # type: ignore[no-any-return]


class TcpServerTransport(Transport):
    """tcpin: any number of clients; bytes sent go to all of them."""

    def __init__(self, url: LinkUrl, on_bytes: OnBytes) -> None:
        super().__init__(url, on_bytes)
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.Transport] = set()
        self._locked: asyncio.Transport | None = None  # the one client heard and answered
        self._listening_all = True  # unlocked: every client is heard
        self.learn_peer = True  # send to every client until locked

    def peer_key(self, peer: Any) -> Any:
        name = peer.get_extra_info("peername") if peer is not None else None
        return (name[0], name[1]) if name else None

    def lock_peer(self, peer: Any) -> None:
        self._locked = peer
        self._listening_all = False

    def unlock(self) -> None:
        self._listening_all = True

    def _is_locked_out(self, client: asyncio.Transport | None) -> bool:
        return not self._listening_all and client is not self._locked

    async def start(self) -> None:
        loop = asyncio.get_running_loop()

        def factory() -> asyncio.Protocol:
            holder: dict[str, asyncio.Transport] = {}

            def on_data(d: bytes) -> None:
                client = holder.get("t")
                if self._is_locked_out(client):
                    self.rx_foreign += 1
                    self.last_foreign_peer = self.peer_key(client)
                    return
                self._deliver(d, client)

            def on_lost() -> None:
                t = holder.get("t")
                if t is not None:
                    self._clients.discard(t)
                if not self._clients:
                    self.connected.clear()

            proto = _StreamProtocol(on_data, on_lost)
            orig = proto.connection_made

            def made(transport: asyncio.BaseTransport) -> None:
                orig(transport)
                holder["t"] = transport  # type: ignore[assignment]
                self._clients.add(transport)  # type: ignore[arg-type]
                self.connects += 1
                self.connected.set()

            proto.connection_made = made  # type: ignore[method-assign]
            return proto

        try:
            # SO_REUSEADDR on a TCP listener (Linux) only lets a restarted daemon rebind while old
            # connections linger in TIME_WAIT; a second listener on the port still fails.
            self._server = await loop.create_server(factory, self.url.host, self.url.port, reuse_address=True)
        except OSError as e:
            raise LinkBindError(self.url, e) from None

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._server is not None
        return self._server.sockets[0].getsockname()[:2]  # type: ignore[no-any-return]

    def send_to(self, data: bytes, peer: Any) -> None:
        """Write to one client connection (as delivered to on_bytes), if it is still open."""
        if peer not in self._clients or peer.is_closing():
            self.tx_dropped += 1
            return
        peer.write(data)

    def send(self, data: bytes) -> None:
        if self._locked is not None or not self.learn_peer:
            c = self._locked
            if c is None or c.is_closing():
                self.tx_dropped += 1
            else:
                c.write(data)
            return
        if not self._clients:
            self.tx_dropped += 1
            return
        for c in list(self._clients):
            if not c.is_closing():
                c.write(data)

    async def close(self) -> None:
        for c in list(self._clients):
            c.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()


def make_transport(url: LinkUrl, on_bytes: OnBytes) -> Transport:
    if url.scheme in (Scheme.UDPIN, Scheme.UDPOUT):
        return UdpTransport(url, on_bytes)
    if url.scheme is Scheme.TCP:
        return TcpClientTransport(url, on_bytes)
    if url.scheme is Scheme.TCPIN:
        return TcpServerTransport(url, on_bytes)
    return SerialTransport(url, on_bytes)
