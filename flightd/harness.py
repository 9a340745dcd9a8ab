"""Start `flightd sim` and `flightd run` as separate processes on loopback, and watch them.

Used by `flightd demo` and by the SITL integration tests: free ports (reserved, see free_udp_port), log capture (the daemon logs
JSON lines when not on a terminal), and a ground-station observer on the simulator's GCS port.

Nothing outlives its parent, however the parent ends: each child asks the kernel for a signal when
the parent dies (PR_SET_PDEATHSIG: SIGTERM, so the simulator still flushes its truth log; SIGKILL
for the load spinners) and leads its own process group, which `Proc.stop` clears of anything the
child left behind. The simulator also stops by itself when its clients fall silent (`--idle-exit`).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import fcntl
import json
import os
import random
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightd.control.core import ODOMETRY_STALE_REASON
from flightd.link.codec import MavCodec, mavlink
from flightd.link.modes import MAV_MODE_FLAG_SAFETY_ARMED, px4_mode_name
from flightd.link.transport import UdpTransport
from flightd.link.url import parse_url
from flightd.operator.statustext import Reassembler

LOOPBACK = "127.0.0.1"
PROCESS_STOP_TIMEOUT_S = 10.0  # SIGTERM grace before SIGKILL
REPO_ROOT = Path(__file__).resolve().parents[1]
LOAD_CODE = "while True: pass"  # one busy CPU spinner (`flightd demo --load N`)
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _find_prctl() -> Callable[..., int] | None:
    """libc's prctl, looked up once here: a forked child must not load libraries (locks)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None
    return getattr(libc, "prctl", None)


_PRCTL = _find_prctl()


def _die_with_parent(death_signal: int) -> Callable[[], None]:
    """A preexec_fn: the child gets `death_signal` when the process that started it dies."""
    parent = os.getpid()

    def setup() -> None:
        if _PRCTL is not None:
            _PRCTL(PR_SET_PDEATHSIG, int(death_signal), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect: nobody would stop us
            os._exit(1)

    return setup


# Loopback ports for flights side by side. A port found free by a port-0 bind is one the kernel may
# hand to anyone else's port-0 bind before the flight binds it (a campaign worker beside this one:
# LinkBindError). So a picked port lies below the kernel's ephemeral range, where no port-0 bind
# lands, and is reserved by an advisory lock (flock) on a file named after it, which every flightd
# picker respects: held until release_port() or this process's end (the kernel drops the lock).
PORT_LOCK_DIR = Path(tempfile.gettempdir()) / "flightd-ports"
PICK_PORT_MIN = 10000  # below: well-known services' habits
PICK_TRIES = 500
DEFAULT_EPHEMERAL = (32768, 60999)  # Linux's default ip_local_port_range
_held_ports: dict[int, int] = {}  # port -> the lock file's descriptor


def ephemeral_port_range() -> tuple[int, int]:
    """The ports the kernel hands to port-0 binds (Linux's ip_local_port_range)."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return DEFAULT_EPHEMERAL


def _pick_range() -> tuple[int, int] | None:
    """Where to pick: below the ephemeral range, else above it; None when neither leaves room."""
    lo, hi = ephemeral_port_range()
    if lo - PICK_PORT_MIN >= 1000:
        return PICK_PORT_MIN, lo - 1
    if 65535 - hi >= 1000:
        return hi + 1, 65535
    return None


def _candidate_port(lo: int, hi: int) -> int:
    return random.SystemRandom().randint(lo, hi)


def _reserve(port: int) -> bool:
    """Lock `port` for this process if no other picker holds it and nothing is bound to it."""
    if port in _held_ports:
        return False
    PORT_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    fd = os.open(PORT_LOCK_DIR / f"udp-{port}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    try:  # held by something that is not a flightd picker (a ground station on its own)?
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((LOOPBACK, port))
    except OSError:
        os.close(fd)
        return False
    _held_ports[port] = fd
    return True


def free_udp_port() -> int:
    """A loopback UDP port nothing holds, reserved for this process until `release_port`."""
    span = _pick_range()
    if span is not None:
        for _ in range(PICK_TRIES):
            port = _candidate_port(*span)
            if _reserve(port):
                return port
    # no room outside the ephemeral range (or all taken): a port-0 pick, racy but working
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def release_port(port: int) -> None:
    """Give a picked port back to the other pickers (a no-op for one this process does not hold)."""
    fd = _held_ports.pop(port, None)
    if fd is not None:
        os.close(fd)  # closing the descriptor drops its flock


@dataclass
class Proc:
    name: str
    proc: asyncio.subprocess.Process
    lines: list[str] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    _reader: asyncio.Task[None] | None = None

    async def _read(self) -> None:
        assert self.proc.stderr is not None
        while True:
            raw = await self.proc.stderr.readline()
            if not raw:
                return
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    self.events.append(json.loads(line))

    def find(self, event: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == event]

    async def wait_event(self, event: str, timeout_s: float, **match: Any) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for e in self.events:
                if e.get("event") == event and all(e.get(k) == v for k, v in match.items()):
                    return e
            if self.proc.returncode is not None:
                break
            await asyncio.sleep(0.05)
        tail = "\n".join(self.lines[-30:])
        raise TimeoutError(
            f"{self.name}: no {event!r} {match or ''} within {timeout_s}s; last output:\n{tail}"
        )

    async def wait_count(self, event: str, count: int, timeout_s: float) -> list[dict[str, Any]]:
        """Wait until `event` has been logged at least `count` times (new ones, not just the first)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = self.find(event)
            if len(found) >= count:
                return found
            if self.proc.returncode is not None:
                break
            await asyncio.sleep(0.05)
        tail = "\n".join(self.lines[-30:])
        raise TimeoutError(
            f"{self.name}: {event!r} seen {len(self.find(event))} < {count} times; last output:\n{tail}"
        )

    def cpu_s(self) -> float | None:
        """CPU seconds (user + system) the process has used so far; None once it is gone."""
        return cpu_seconds(self.proc.pid) if self.proc.returncode is None else None

    async def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                async with asyncio.timeout(PROCESS_STOP_TIMEOUT_S):
                    await self.proc.wait()
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                await self.proc.wait()
        # Whatever the child started and left in its group goes with it (the group outlives its
        # leader while a member lives, so its id cannot have been reused).
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                async with asyncio.timeout(2.0):
                    await self._reader
        return int(self.proc.returncode or 0)


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a live process from /proc (Linux), None when unreadable."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the name in parentheses may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _spawn_python(
    name: str, argv: Sequence[str], env: dict[str, str] | None, death_signal: int
) -> Proc:
    full_env = {**os.environ, "FLIGHTD_LOG_JSON": "1", "PYTHONUNBUFFERED": "1", **(env or {})}
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *argv,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
        env=full_env,
        cwd=str(REPO_ROOT),
        process_group=0,  # its own group: Proc.stop takes the child's own children with it
        preexec_fn=_die_with_parent(death_signal),
    )
    p = Proc(name, proc)
    p._reader = asyncio.create_task(p._read(), name=f"{name} log reader")
    return p


async def spawn(name: str, args: Sequence[str], env: dict[str, str] | None = None) -> Proc:
    """`python -m flightd ARGS`, stopped by SIGTERM when this process dies."""
    return await _spawn_python(name, ["-m", "flightd", *args], env, signal.SIGTERM)


async def start_load(n: int) -> list[Proc]:
    """`n` busy CPU spinners (pure Python loops) beside the simulator and the daemon; each is
    SIGKILLed when this process dies. Stop them with `stop(signal.SIGKILL)`."""
    return [await _spawn_python(f"load{i}", ["-c", LOAD_CODE], None, signal.SIGKILL) for i in range(n)]


@dataclass(frozen=True)
class SitlPorts:
    offboard: int
    gcs: int
    operator: int = 0  # flightd's operator link; 0 = the profile's

    @staticmethod
    def pick() -> SitlPorts:
        return SitlPorts(free_udp_port(), free_udp_port(), free_udp_port())

    def release(self) -> None:
        """Give the ports back once the flight that used them has stopped."""
        for p in (self.offboard, self.gcs, self.operator):
            release_port(p)


async def start_sim(
    ports: SitlPorts,
    *,
    scenario: str | None = None,
    speed: float = 1.0,
    seed: int = 1,
    truth_log: str | None = None,
    extra: Sequence[str] = (),
    lockstep: bool = False,
) -> Proc:
    """`flightd sim` on `ports`; with `lockstep`, its lockstep port is `lockstep_port(proc)`."""
    args = [
        "sim",
        "--speed",
        str(speed),
        "--seed",
        str(seed),
        "--host",
        LOOPBACK,
        "--offboard-port",
        str(ports.offboard),
        "--offboard-bind-port",
        "0",
        "--gcs-port",
        str(ports.gcs),
        "--gcs-bind-port",
        "0",
    ]
    if scenario:
        args += ["--scenario", scenario]
    if truth_log:
        args += ["--truth-log", truth_log]
    if lockstep:
        args += ["--lockstep", "0"]
    p = await spawn("sim", [*args, *extra])
    try:
        await p.wait_event("sim ready", 30.0)
    except BaseException:  # refused, or hung: a simulator that never got ready is not left running
        await p.stop()
        raise
    return p


def lockstep_port(sim: Proc) -> int:
    """The lockstep port a `start_sim(..., lockstep=True)` simulator listens on."""
    return int(sim.find("sim ready")[0]["lockstep_port"])


async def start_daemon(
    ports: SitlPorts,
    *,
    profile: str = "profiles/sitl.yaml",
    overrides: Sequence[str] = (),
    lockstep_port: int = 0,
) -> Proc:
    args = ["run", "--profile", profile, "--set", f"autopilot.url=udpin:{LOOPBACK}:{ports.offboard}"]
    if lockstep_port:
        args += ["--set", f"autopilot.lockstep_port={lockstep_port}"]
    if ports.operator:
        args += ["--set", f"operator.url=udpin:{LOOPBACK}:{ports.operator}"]
    for o in overrides:
        args += ["--set", o]
    return await spawn("daemon", args)


@dataclass
class VehicleView:
    t_local_s: float
    mode: str
    armed: bool
    p_ned_m: tuple[float, float, float] | None


class GcsObserver:
    """A ground station on the simulator's GCS port: records modes, positions and STATUSTEXT."""

    def __init__(self, port: int) -> None:
        self.codec = MavCodec(255, 190)
        self.transport = UdpTransport(parse_url(f"udpin:{LOOPBACK}:{port}"), self._on_bytes)
        self.mode = ""
        self.armed = False
        self.p_ned_m: tuple[float, float, float] | None = None
        self.history: list[VehicleView] = []
        self.estimate: list[tuple[float, tuple[float, float, float]]] = []  # (sim t_s, reported p_ned_m)
        self.statustext: list[str] = []
        self._texts = Reassembler()
        self.heartbeats = 0
        self.servo_pwm: dict[int, int] = {}

    async def start(self) -> None:
        await self.transport.start()
        self._hb = asyncio.create_task(self._heartbeat())

    async def close(self) -> None:
        self._hb.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._hb
        await self.transport.close()

    async def _heartbeat(self) -> None:
        while True:
            self.transport.send(self.codec.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
            await asyncio.sleep(1.0)

    def _on_bytes(self, data: bytes, _peer: Any) -> None:
        for m in self.codec.decode(data, datagram=True):
            t = m.get_type()
            if t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.heartbeats += 1
                self.mode = px4_mode_name(int(m.custom_mode))
                self.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                self.history.append(VehicleView(time.monotonic(), self.mode, self.armed, self.p_ned_m))
            elif t == "LOCAL_POSITION_NED":
                self.p_ned_m = (float(m.x), float(m.y), float(m.z))
                self.estimate.append((m.time_boot_ms * 1e-3, self.p_ned_m))
            elif t == "STATUSTEXT":
                txt = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
                whole = self._texts.feed(m.get_srcSystem(), m.get_srcComponent(), m.id, m.chunk_seq, txt)
                if whole is not None:  # a long text arrives in MAVLink 2 chunks
                    self.statustext.append(whole)
            elif t == "SERVO_OUTPUT_RAW":
                self.servo_pwm = {
                    i: getattr(m, f"servo{i}_raw") for i in range(1, 17) if hasattr(m, f"servo{i}_raw")
                }

    async def wait(self, predicate: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return
            await asyncio.sleep(0.05)
        raise TimeoutError(
            f"GCS observer: {what} not seen within {timeout_s}s (mode={self.mode}, "
            f"armed={self.armed}, p={self.p_ned_m})"
        )


async def watch_flight(
    daemon: Proc,
    gcs: GcsObserver,
    timeout_s: float,
    on_tick: Callable[[], str | None] | None = None,
    poll_s: float = 0.1,
    stale_hold_grace_s: float = 20.0,
) -> str:
    """Poll a flight until the plan is done and the vehicle disarmed; returns why it stopped early
    ("" when it finished): a control hold (one on stale odometry only once it has not resumed
    within `stale_hold_grace_s`), the daemon exiting, `on_tick`'s reason (it also prints
    progress), or the timeout."""
    deadline = time.monotonic() + timeout_s
    stale_hold: tuple[int, float] | None = None  # (index of the state, when first seen)
    while time.monotonic() < deadline:
        if on_tick is not None and (why := on_tick()):
            return why
        states = daemon.find("control state")
        if any(d.get("mode") == "done" for d in states) and not gcs.armed and gcs.heartbeats > 0:
            return ""
        if states and states[-1].get("mode") == "hold":
            reason = str(states[-1].get("reason", ""))
            if reason != ODOMETRY_STALE_REASON:
                return f"control hold: {reason}"
            # A mission held on stale odometry resumes by itself once odometry is back: only a
            # hold that lasts is the end of the flight.
            if stale_hold is None or stale_hold[0] != len(states):
                stale_hold = (len(states), time.monotonic())
            elif time.monotonic() - stale_hold[1] > stale_hold_grace_s:
                return f"control hold: {reason} (not resumed within {stale_hold_grace_s:g} s)"
        else:
            stale_hold = None
        if daemon.proc.returncode is not None:
            return f"daemon exited with {daemon.proc.returncode}"
        await asyncio.sleep(poll_s)
    return f"timed out after {timeout_s:.0f}s (mode {gcs.mode})"


async def relay_mission_states(daemon: Proc, control_port: int, poll_s: float = 0.05) -> None:
    """Tell the simulator's control port each mission state the daemon enters (its "mission state"
    log events, with the daemon's time of each), for faults that start on one; runs until cancelled."""
    seen = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while True:
            events = daemon.events
            for e in events[seen:]:
                if e.get("event") == "mission state" and isinstance(e.get("state"), str):
                    note = {"mission_state": e["state"], "t_s": e.get("t_s")}
                    with contextlib.suppress(OSError):  # a simulator gone: nothing to tell
                        sock.sendto(json.dumps(note).encode(), (LOOPBACK, control_port))
            seen = len(events)
            await asyncio.sleep(poll_s)


def read_truth(path: str | Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    p = Path(path)
    if not p.exists():
        return rows
    for line in p.read_text().splitlines():
        with contextlib.suppress(ValueError):
            rows.append(json.loads(line))
    return rows
