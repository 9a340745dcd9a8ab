"""Thin asyncio shell around the simulated autopilot: UDP sockets, pacing, truth log.

Two links, as PX4 SITL has them: the offboard API link (bound 127.0.0.1:14580, streaming to
127.0.0.1:14540 where MAVSDK / flightd listen) and the ground-station link (bound 18570, streaming
to 14550). Each socket answers whoever sent to it most recently and streams to the configured port
until somebody does. Bytes in -> MavCodec.decode -> Autopilot.handle -> encode -> bytes out, with
one codec (one sequence counter) per link.

Sockets are bound exclusively (no SO_REUSEADDR): on Linux that option lets two UDP sockets share
a port, so a second sim on a fixed port would silently split the traffic with the first. Here it
fails with EADDRINUSE instead.

Pacing: sim time advances in the vehicle's fixed steps; step k is due at wall time
t0 + k * dt / speed on the monotonic clock, so sim time never drifts from the wall clock. When
the loop is late it runs the missing steps back to back (in batches, serving the sockets between
batches) to catch up; if it falls more than LAG_WARN_S behind it says so once. speed = 0 runs
unpaced, as fast as the CPU allows. Timestamps on the wire are sim time (see autopilot.py).

The truth log (JSON lines, TRUE state, see `Autopilot.truth_record`) is written at t = 0 and then
every TRUTH_PERIOD_US of sim time, and flushed every TRUTH_FLUSH_EVERY lines and at the end.
This module has no frames of its own: it moves bytes (frames are documented in autopilot.py), and
sends a STATUSTEXT longer than 50 characters in MAVLink 2 chunks (flightd.operator.statustext).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import json
import math
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from flightd import lockstep
from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.log import get_logger
from flightd.operator.statustext import STATUSTEXT_CHARS, chunk
from flightd.sim.autopilot import LINK_NAMES, Autopilot, Out
from flightd.sim.sensors import SensorStreamer
from flightd.sim.vo_camera import VoCameraStreamer

log = get_logger("flightd.sim.server")

MAX_BATCH_STEPS = 100  # steps run back to back before the sockets are served again (--speed 0)
MAX_CATCHUP_STEPS = 4  # when paced: at most 20 ms of physics (at 200 Hz) between two socket reads
LAG_WARN_S = 0.5  # wall seconds behind schedule before "cannot keep up" is logged (once)
TRUTH_PERIOD_US = 50_000  # truth log at 20 Hz of sim time
TRUTH_FLUSH_EVERY = 20  # lines between flushes (1 s of sim time)
RTF_REPORT_S = 5.0  # wall seconds between "sim real-time factor" lines


RCVBUF_BYTES = 1 << 20  # a burst of setpoints at --speed 0 must not be dropped by the kernel


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, tuple[str, int]], None]) -> None:
        self._on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._on_datagram(data, (addr[0], addr[1]))


class SimUdpSocket:
    """One exclusively bound UDP socket: answers whoever sent to it most recently, else `peer`."""

    def __init__(self, host: str, port: int, on_bytes: Callable[[bytes], None]) -> None:
        self.host = host
        self.port = port
        self.peer: tuple[str, int] | None = None
        self.tx_dropped = 0
        self.tx_sent = 0  # datagrams sent (lockstep counts them)
        self.rx_datagrams = 0
        self.on_rx: Callable[[], None] | None = None  # told after each datagram (lockstep waits on it)
        self._on_bytes = on_bytes
        self._tr: asyncio.DatagramTransport | None = None

    async def start(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))  # no SO_REUSEADDR: a taken port is an error
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        loop = asyncio.get_running_loop()
        self._tr, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self._on_datagram), sock=sock)

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._tr is not None
        return self._tr.get_extra_info("sockname")[:2]  # type: ignore[no-any-return]

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self.peer = addr
        self.rx_datagrams += 1
        self._on_bytes(data)
        if self.on_rx is not None:
            self.on_rx()

    def send(self, data: bytes) -> None:
        if self._tr is None or self.peer is None or self._tr.is_closing():
            self.tx_dropped += 1
            return
        self._tr.sendto(data, self.peer)
        self.tx_sent += 1

    async def close(self) -> None:
        if self._tr is not None:
            self._tr.close()
            self._tr = None


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One UDP link: bind host:bind_port, stream to host:remote_port until a peer talks to us."""

    name: str
    host: str
    bind_port: int
    remote_port: int


@dataclass(frozen=True, slots=True)
class SimReport:
    steps: int
    sim_s: float
    wall_s: float
    busy_s: float  # wall time spent stepping, building and sending
    max_lag_s: float  # worst wall-clock lateness of a step
    fell_behind: bool
    slowed_s: float = 0.0  # wall time the sim ran slower than requested (real-time factor < speed)
    speed: float = 1.0  # requested (0: unpaced)
    render_waits: int = 0  # steps held back for a render still running when the next capture was due
    lockstep: dict[str, Any] | None = None  # LockstepServer.status() when in lockstep

    @property
    def steps_per_s(self) -> float:
        """Achieved steps per wall second."""
        return self.steps / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def capacity_steps_per_s(self) -> float:
        """Steps per second of busy time: what the machine could do unpaced."""
        return self.steps / self.busy_s if self.busy_s > 0 else 0.0

    @property
    def real_time_factor(self) -> float:
        """Sim seconds per wall second (Gazebo's real-time factor): --speed when it kept up."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        out = {
            "steps": self.steps,
            "sim_s": round(self.sim_s, 3),
            "wall_s": round(self.wall_s, 3),
            "speed": self.speed,
            "real_time_factor": round(self.real_time_factor, 3),
            "steps_per_s": round(self.steps_per_s, 1),
            "capacity_steps_per_s": round(self.capacity_steps_per_s, 1),
            "max_lag_s": round(self.max_lag_s, 4),
            "fell_behind": self.fell_behind,
            "slowed_s": round(self.slowed_s, 3),
            "render_waits": self.render_waits,
        }
        if self.lockstep is not None:
            out["lockstep"] = self.lockstep
        return out


class RtfMeter:
    """Real-time factor over the last report period, for a line every RTF_REPORT_S wall seconds
    (pure: the caller passes both clocks)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._wall0 = math.nan
        self._sim0 = 0.0

    def update(self, wall_s: float, sim_s: float) -> float | None:
        """The factor since the last report when a period has passed, else None."""
        if not math.isfinite(self._wall0):
            self._wall0, self._sim0 = wall_s, sim_s
            return None
        dw = wall_s - self._wall0
        if dw < self.period_s:
            return None
        rtf = (sim_s - self._sim0) / dw
        self._wall0, self._sim0 = wall_s, sim_s
        return rtf


class LockstepServer:
    """The simulator's side of lockstep (flightd.lockstep): a UDP port the daemon says HELLO to;
    after every step a TICK, then wait for its ACK and for the daemon's datagrams it counts.

    A daemon that does not answer within `ack_timeout_s` (wall) releases the simulator: it steps
    on alone (paced at --speed, or real time when unpaced), counted in `released`, until an ACK
    comes again."""

    def __init__(self, host: str, port: int, ack_timeout_s: float = 10.0) -> None:
        self.host, self.port = host, port
        self.ack_timeout_s = ack_timeout_s
        self.daemon: tuple[str, int] | None = None
        self.acked_seq = 0
        self.acked_tx = 0
        self.ticks = 0
        self.released = 0  # times the daemon did not answer in time
        self.engaged = False
        self.stop: asyncio.Event | None = None  # set: no more waiting (the sim is shutting down)
        self._changed = asyncio.Event()
        self._tr: asyncio.DatagramTransport | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._tr, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self._on_datagram), local_addr=(self.host, self.port)
        )
        self.port = int(self._tr.get_extra_info("sockname")[1])

    async def close(self) -> None:
        if self._tr is not None:
            self._tr.close()
            self._tr = None

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        msg = lockstep.decode(data)
        if isinstance(msg, lockstep.Hello):
            if self.daemon is None:
                log.info("lockstep: daemon joined", daemon=f"{addr[0]}:{addr[1]}")
                self.daemon = addr
                self.engaged = True
        elif isinstance(msg, lockstep.Ack) and addr == self.daemon and msg.seq > self.acked_seq:
            self.acked_seq, self.acked_tx = msg.seq, msg.n_tx
            if not self.engaged:
                log.info("lockstep: daemon answers again", seq=msg.seq)
                self.engaged = True
        self._changed.set()

    def notify(self) -> None:
        """A datagram arrived on the offboard link (the ACK's count may now be complete)."""
        self._changed.set()

    async def wait_daemon(self, stop: asyncio.Event) -> None:
        self.stop = stop
        log.info("lockstep: waiting for the daemon", port=self.port)
        while self.daemon is None and not stop.is_set():
            await self._wait_change(0.5)

    def _stopping(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    async def _wait_change(self, timeout_s: float) -> None:
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            # At most 0.1 s at a time: a SIGTERM must end the wait at once.
            await asyncio.wait_for(self._changed.wait(), min(timeout_s, 0.1))

    async def exchange(self, tick: lockstep.Tick, rx_datagrams: Callable[[], int]) -> None:
        """Send `tick`; while engaged, wait for its ACK and for the datagrams the ACK counts."""
        assert self._tr is not None and self.daemon is not None
        self._tr.sendto(lockstep.encode(tick), self.daemon)
        self.ticks += 1
        if not self.engaged:
            return
        deadline = time.monotonic() + self.ack_timeout_s
        while (self.acked_seq < tick.seq or rx_datagrams() < self.acked_tx) and not self._stopping():
            left = deadline - time.monotonic()
            if left <= 0.0:
                self.released += 1
                self.engaged = False
                log.warning(
                    "lockstep: the daemon did not answer; stepping on alone",
                    seq=tick.seq,
                    acked=self.acked_seq,
                    timeout_s=self.ack_timeout_s,
                )
                return
            await self._wait_change(left)

    def status(self) -> dict[str, Any]:
        return {"port": self.port, "ticks": self.ticks, "acked": self.acked_seq, "released": self.released}


class SimServer:
    """Runs one Autopilot on its links until stopped or `duration_s` of sim time has passed."""

    def __init__(
        self,
        autopilot: Autopilot,
        links: Sequence[LinkSpec],
        *,
        speed: float = 1.0,
        truth_log: TextIO | None = None,
        duration_s: float | None = None,
        sensors: SensorStreamer | None = None,
        vo_camera: VoCameraStreamer | None = None,
        rc_port: int | None = None,
        lockstep_port: int | None = None,
        tx_filter: Callable[[MAVLinkMessage], bool] | None = None,
    ) -> None:
        if len(links) != len(LINK_NAMES):
            raise ValueError(f"expected {len(LINK_NAMES)} links ({', '.join(LINK_NAMES)}), got {len(links)}")
        if speed < 0:
            raise ValueError(f"speed must be >= 0 (0 = unpaced), is {speed}")
        self.ap = autopilot
        self.links = list(links)
        self.speed = speed
        self.truth_log = truth_log
        self.duration_s = duration_s
        self.sensors = sensors
        self.vo_camera = vo_camera
        self.codecs = [MavCodec(autopilot.system_id, autopilot.component_id) for _ in links]
        self.transports: list[SimUdpSocket] = []
        self.rc_port = rc_port  # ArduPilot SITL-style RC input (UDP), None: off
        self.rc: SimUdpSocket | None = None
        self.tx_counts: collections.Counter[str] = collections.Counter()
        self.lockstep = LockstepServer(links[0].host, lockstep_port) if lockstep_port is not None else None
        self.render_waits = 0
        self.tx_filter = tx_filter  # False: the message is withheld (injected faults)
        self._truth_next_us = 0
        self._truth_lines = 0
        self._statustext_id = 0  # the id of the last chunked STATUSTEXT

    async def start(self) -> None:
        if self.sensors is not None:
            await self.sensors.start()
        if self.vo_camera is not None:
            await self.vo_camera.start()
        for i, spec in enumerate(self.links):
            tr = SimUdpSocket(spec.host, spec.bind_port, functools.partial(self._on_bytes, i))
            try:
                await tr.start()
            except OSError as e:  # name the port: "address already in use" alone does not say which
                raise OSError(e.errno, f"{spec.name} link {spec.host}:{spec.bind_port}: {_reason(e)}") from e
            tr.peer = (spec.host, spec.remote_port)  # stream here until someone sends to us
            self.transports.append(tr)
        if self.lockstep is not None:
            try:
                await self.lockstep.start()
            except OSError as e:
                raise OSError(
                    e.errno, f"lockstep {self.links[0].host}:{self.lockstep.port}: {_reason(e)}"
                ) from e
            self.transports[0].on_rx = self.lockstep.notify
        if self.rc_port is not None:
            rc_input = getattr(self.ap, "rc_input", None)
            if rc_input is None:
                raise ValueError("RC input needs the ardupilot personality (autopilot.flavour: ardupilot)")
            host = self.links[0].host
            self.rc = SimUdpSocket(host, self.rc_port, rc_input)
            try:
                await self.rc.start()
            except OSError as e:
                self.rc = None
                raise OSError(e.errno, f"rc input {host}:{self.rc_port}: {_reason(e)}") from e

    def bound_ports(self) -> dict[str, int]:
        ports = {spec.name: tr.local_address[1] for spec, tr in zip(self.links, self.transports, strict=True)}
        if self.rc is not None:
            ports["rc"] = self.rc.local_address[1]
        if self.lockstep is not None:
            ports["lockstep"] = self.lockstep.port
        return ports

    async def close(self) -> None:
        if self.sensors is not None:
            await self.sensors.close()
        if self.vo_camera is not None:
            await self.vo_camera.close()
        for tr in self.transports:
            await tr.close()
        if self.rc is not None:
            await self.rc.close()
        if self.lockstep is not None:
            await self.lockstep.close()
        if self.truth_log is not None:
            self.truth_log.flush()

    # --- bytes in / out -------------------------------------------------------------------------

    def _on_bytes(self, link: int, data: bytes) -> None:
        for msg in self.codecs[link].decode(data, datagram=True):
            self._send(self.ap.handle(msg, link))

    def _send(self, outs: list[Out]) -> None:
        for link, whole in outs:
            for msg in self._chunked(whole):
                if link is None:
                    for i in range(len(self.transports)):
                        self._send_one(i, msg)
                else:
                    self._send_one(link, msg)

    def _chunked(self, msg: MAVLinkMessage) -> list[MAVLinkMessage]:
        """A STATUSTEXT longer than its 50 characters as MAVLink 2 chunks sharing one id (as PX4
        sends them); anything else as it is."""
        if msg.get_type() != "STATUSTEXT" or len(msg.text) <= STATUSTEXT_CHARS:
            return [msg]
        text = msg.text.decode("ascii", "replace") if isinstance(msg.text, bytes) else str(msg.text)
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        return [
            mavlink.MAVLink_statustext_message(msg.severity, piece, text_id, seq)
            for text_id, seq, piece in chunk(text, self._statustext_id)
        ]

    def _send_one(self, link: int, msg: MAVLinkMessage) -> None:
        if self.tx_filter is not None and not self.tx_filter(msg):
            return
        self.transports[link].send(self.codecs[link].encode(msg))
        self.tx_counts[msg.get_type()] += 1

    # --- stepping ---------------------------------------------------------------------------------

    def _done(self) -> bool:
        return self.duration_s is not None and self.ap.t_s >= self.duration_s - 1e-9

    def _step(self) -> None:
        self._send(self.ap.step())
        if self.sensors is not None:
            self.sensors.tick(self.ap.t_s, self.ap.vehicle, self.ap.servo.angle_rad)
        if self.vo_camera is not None:
            self.vo_camera.tick(self.ap.t_s, self.ap.vehicle)
        if self.truth_log is not None and self.ap.t_us >= self._truth_next_us:
            self._write_truth()

    def _write_truth(self) -> None:
        assert self.truth_log is not None
        self._truth_next_us += TRUTH_PERIOD_US
        self.truth_log.write(json.dumps(self.ap.truth_record()) + "\n")
        self._truth_lines += 1
        if self._truth_lines % TRUTH_FLUSH_EVERY == 0:
            self.truth_log.flush()

    def _report_rtf(self, meter: RtfMeter) -> None:
        rtf = meter.update(time.monotonic(), self.ap.t_s)
        if rtf is not None:
            log.info("sim real-time factor", rtf=round(rtf, 3), speed=self.speed, sim_s=round(self.ap.t_s, 1))

    def _render_blocking(self) -> Any:
        """The render the next step would have to drop (it is due, the last one still runs)."""
        if self.sensors is None:
            return None
        return self.sensors.blocking_render(self.ap.t_s + self.ap.dt_s)

    async def run(self, stop: asyncio.Event) -> SimReport:
        if self.truth_log is not None and self._truth_lines == 0:
            self._truth_next_us = self.ap.t_us
            self._write_truth()  # the state at the start, t = 0
        if self.lockstep is not None:
            report = await self._run_lockstep(stop, self.lockstep)
        else:
            report = await self._run_paced(stop)
        if self.truth_log is not None:
            self.truth_log.flush()
        return report

    async def _run_paced(self, stop: asyncio.Event) -> SimReport:
        dt_s = self.ap.dt_s
        speed = self.speed
        wall_per_step_s = dt_s / speed if speed > 0 else 0.0
        t0 = time.monotonic()
        t_start = t0
        done = 0
        busy_s = 0.0
        max_lag_s = 0.0
        slowed_s = 0.0
        warned = False
        meter = RtfMeter(RTF_REPORT_S)
        while not stop.is_set() and not self._done():
            now = time.monotonic()
            if speed > 0:
                due = int((now - t0) / wall_per_step_s) - done
                lag_s = max(0.0, due - 1) * wall_per_step_s
                max_lag_s = max(max_lag_s, lag_s)
                if lag_s > LAG_WARN_S and not warned:
                    warned = True
                    log.warning(
                        "sim cannot keep up with the requested speed",
                        speed=speed,
                        behind_s=round(lag_s, 3),
                        sim_s=round(self.ap.t_s, 3),
                    )
                n = min(max(due, 0), MAX_CATCHUP_STEPS)
                if due > n:
                    # Behind: run slower than real time (as a SITL's real-time factor < 1) rather
                    # than race through steps with the sockets unread: a burst would fly the
                    # vehicle open loop on a stale setpoint.
                    t0 += (due - n) * wall_per_step_s
                    slowed_s += (due - n) * wall_per_step_s
            else:
                n = MAX_BATCH_STEPS
            b0 = time.perf_counter()
            rendering = None
            for _ in range(n):
                rendering = self._render_blocking()
                if rendering is not None:
                    break
                self._step()
                done += 1
                if self._done():
                    break
            busy_s += time.perf_counter() - b0
            if rendering is not None:
                # A capture is due and the renderer is still busy: hold sim time (the real-time
                # factor drops, reported) instead of dropping the frame or sending it late.
                self.render_waits += 1
                await asyncio.wrap_future(rendering)
                continue
            self._report_rtf(meter)
            if speed > 0:
                delay_s = t0 + (done + 1) * wall_per_step_s - time.monotonic()
                await asyncio.sleep(max(0.0, delay_s))
            else:
                await asyncio.sleep(0)  # serve the sockets between batches
        wall_s = time.monotonic() - t_start
        return SimReport(
            done, self.ap.t_s, wall_s, busy_s, max_lag_s, warned, slowed_s, speed, self.render_waits
        )

    async def _run_lockstep(self, stop: asyncio.Event, ls: LockstepServer) -> SimReport:
        await ls.wait_daemon(stop)
        if self.sensors is not None:
            await self.sensors.wait_client(stop)
        dt_s = self.ap.dt_s
        # Paced at --speed at most; a daemon that answers slowly slows sim time down. Released
        # (the daemon silent), it runs at --speed, or real time when unpaced.
        t_start = time.monotonic()
        done = 0
        busy_s = 0.0
        waited_s = 0.0
        meter = RtfMeter(RTF_REPORT_S)
        offboard = self.transports[0]
        next_due = t_start
        while not stop.is_set() and not self._done():
            b0 = time.perf_counter()
            self._step()
            done += 1
            frames = self.sensors.frames_sent if self.sensors is not None else 0
            busy_s += time.perf_counter() - b0
            w0 = time.perf_counter()
            tick = lockstep.Tick(done, self.ap.t_us, offboard.tx_sent, frames)
            await ls.exchange(tick, lambda: offboard.rx_datagrams)
            waited_s += time.perf_counter() - w0
            self._report_rtf(meter)
            # Released and unpaced: about real time, not a runaway without its daemon.
            speed = self.speed if self.speed > 0 else (0.0 if ls.engaged else 1.0)
            if speed > 0:
                # A rolling schedule: time lost waiting for the daemon is not made up later in a burst.
                next_due = max(next_due, time.monotonic() - dt_s / speed) + dt_s / speed
                delay_s = next_due - time.monotonic()
                if delay_s > 0:
                    await asyncio.sleep(delay_s)
        wall_s = time.monotonic() - t_start
        status = ls.status() | {"waited_s": round(waited_s, 3)}
        slowed_s = max(0.0, wall_s - self.ap.t_s / self.speed) if self.speed > 0 else 0.0
        return SimReport(
            done, self.ap.t_s, wall_s, busy_s, 0.0, False, slowed_s, self.speed, self.render_waits, status
        )


def _reason(e: OSError) -> str:
    """The OS's reason in the words the rest of flightd uses ("address already in use")."""
    return (e.strerror or str(e)).lower()
