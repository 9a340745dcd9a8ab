"""Fly `flightd run` against the real ArduCopter SITL, all inside one private network namespace.

Run as a script inside `unshare -n` (the tests do this):

    unshare -n python tests/integration/ardupilot/harness.py --out result.json plan sigterm ...

It brings loopback up, boots one `arducopter` in a scratch directory (serial0 to the daemon's
udpin, serial1 to the observer here), and runs the named scenarios one after the other against
that one boot, each with a fresh daemon. The observer is a second MAVLink client of the SITL: it
records the SITL's own telemetry (LOCAL_POSITION_NED stamped with its time_boot_ms, modes,
arming, SERVO_OUTPUT_RAW), sends the RC sticks (UDP 5501, throttle at minimum) and forces a
disarm when a scenario asks. All times in the result are SITL seconds since boot. The JSON result
holds, per scenario, the raw telemetry, the daemon's log events and the instants the scenario
marked; the tests compute their figures from it (`metrics` below).

Environment: FLIGHTD_ARDUPILOT_BIN (default ../shared/ardupilot/arducopter beside the repository) and
FLIGHTD_ARDUPILOT_DEFAULTS (default copter.parm beside the binary).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fcntl
import json
import math
import os
import signal
import socket
import struct
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[3]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from flightd.harness import Proc, spawn  # noqa: E402
from flightd.link.codec import MavCodec, mavlink  # noqa: E402
from flightd.link.modes import MAV_MODE_FLAG_SAFETY_ARMED, copter_mode_name  # noqa: E402
from flightd.link.transport import UdpTransport  # noqa: E402
from flightd.link.url import parse_url  # noqa: E402
from flightd.operator.statustext import Reassembler  # noqa: E402

# The project's checkout sits beside shared/ (as in CI), which holds the ArduCopter SITL build.
DEFAULT_BIN = str(Path(__file__).resolve().parents[3].parent / "shared" / "ardupilot" / "arducopter")
LOOPBACK = "127.0.0.1"
DAEMON_PORT = 14540  # the daemon's udpin; the namespace is private, so fixed ports are safe
OBSERVER_PORT = 14550
OPERATOR_PORT = 14560
RC_PORT = 5501
PROFILE = "profiles/sitl_ardupilot.yaml"
FORCE_DISARM_MAGIC = 21196
EXTRA_OVERRIDES: list[str] = []  # --set KEY=VALUE for every daemon (experiments)
EKF_READY_TIMEOUT_S = 120.0  # SITL seconds until it accepts arming after boot
RC_PERIOD_S = 0.01  # wall seconds between RC datagrams (SITL counts RC lost after ~0.5 s of its time)


def ardupilot_bin() -> Path:
    return Path(os.environ.get("FLIGHTD_ARDUPILOT_BIN", DEFAULT_BIN))


def ardupilot_defaults(bin_path: Path) -> str:
    return os.environ.get("FLIGHTD_ARDUPILOT_DEFAULTS", str(bin_path.parent / "copter.parm"))


def loopback_up() -> None:
    """`ip link set lo up` without iproute2: SIOCSIFFLAGS with IFF_UP on lo."""
    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ifreq = struct.pack("16sh14x", b"lo", 0)
        flags = struct.unpack("16sh14x", fcntl.ioctl(s, siocgifflags, ifreq))[1]
        fcntl.ioctl(s, siocsifflags, struct.pack("16sh14x", b"lo", flags | iff_up))


# --- the observer: a second MAVLink client of the SITL ------------------------------------------


@dataclass
class Sample:
    t_s: float
    p: tuple[float, float, float]
    v: tuple[float, float, float]
    wall_s: float  # local monotonic time of arrival: shows where the SITL itself stalled


@dataclass
class Observer:
    """Ground truth from the SITL's own telemetry on its serial1, and the pilot's RC sticks."""

    port: int = OBSERVER_PORT
    samples: list[Sample] = field(default_factory=list)
    heartbeats: list[tuple[float, str, bool]] = field(default_factory=list)  # (t_s, mode, armed)
    statustext: list[tuple[float, str]] = field(default_factory=list)
    servo: list[tuple[float, dict[int, int]]] = field(default_factory=list)
    acks: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, command, result)
    t_s: float = 0.0  # latest SITL time seen
    mode: str = ""
    armed: bool = False
    rc: list[int] = field(default_factory=lambda: [1500] * 16)

    def __post_init__(self) -> None:
        self.codec = MavCodec(255, 190)
        self.transport = UdpTransport(parse_url(f"udpin:{LOOPBACK}:{self.port}"), self._on_bytes)
        self._tasks: list[asyncio.Task[None]] = []
        self.rc[2] = 1000  # throttle stick at minimum: what SITL assumes without a pilot
        # Channel 5 is copter.parm's flight-mode switch: at 1500 us it selects AUTO on the first
        # datagram; above 1750 us it is FLTMODE6, STABILIZE, the mode the SITL boots in.
        self.rc[4] = 1800
        self._rc_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._texts = Reassembler()

    async def start(self) -> None:
        await self.transport.start()
        self._tasks = [
            asyncio.create_task(self._heartbeat_loop(), name="observer heartbeat"),
            asyncio.create_task(self._rc_loop(), name="observer rc"),
        ]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        await self.transport.close()
        self._rc_sock.close()

    def send(self, msg: Any) -> None:
        self.transport.send(self.codec.encode(msg))

    def command(self, cmd: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))

    def request_streams(self) -> None:
        for msg_id, hz in ((32, 50.0), (36, 10.0), (245, 4.0), (2, 2.0)):
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    async def _heartbeat_loop(self) -> None:
        while True:
            self.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            await asyncio.sleep(0.5)

    async def _rc_loop(self) -> None:
        while True:
            with contextlib.suppress(OSError):
                self._rc_sock.sendto(struct.pack("<16H", *self.rc), (LOOPBACK, RC_PORT))
            await asyncio.sleep(RC_PERIOD_S)

    def _on_bytes(self, data: bytes, _peer: Any) -> None:
        for m in self.codec.decode(data, datagram=True):
            hdr = m.get_header()
            if hdr.srcSystem != 1 or hdr.srcComponent != 1:
                continue
            kind = m.get_type()
            t_ms = getattr(m, "time_boot_ms", None)
            if t_ms is not None:
                self.t_s = max(self.t_s, t_ms * 1e-3)
            if kind == "HEARTBEAT":
                self.mode = copter_mode_name(int(m.custom_mode))
                self.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                self.heartbeats.append((self.t_s, self.mode, self.armed))
            elif kind == "LOCAL_POSITION_NED":
                self.samples.append(
                    Sample(m.time_boot_ms * 1e-3, (m.x, m.y, m.z), (m.vx, m.vy, m.vz), time.monotonic())
                )
            elif kind == "SERVO_OUTPUT_RAW":
                self.t_s = max(self.t_s, m.time_usec * 1e-6)
                pwm = {i: int(getattr(m, f"servo{i}_raw", 0)) for i in range(1, 17)}
                self.servo.append((m.time_usec * 1e-6, pwm))
            elif kind == "STATUSTEXT":
                # ArduPilot sends a text longer than 50 characters as chunks (id, chunk_seq)
                txt = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
                whole = self._texts.feed(
                    hdr.srcSystem,
                    hdr.srcComponent,
                    int(getattr(m, "id", 0)),
                    int(getattr(m, "chunk_seq", 0)),
                    txt,
                )
                if whole is not None:
                    self.statustext.append((self.t_s, whole))
            elif kind == "COMMAND_ACK":
                self.acks.append((self.t_s, int(m.command), int(m.result)))

    # --- waiting in SITL time -----------------------------------------------------------------

    async def until(
        self, pred: Callable[[], bool], sim_s: float, what: str, wall_cap_s: float = 300.0
    ) -> float:
        """Wait until `pred()`, at most `sim_s` SITL seconds (and `wall_cap_s` wall seconds)."""
        t0 = self.t_s
        wall0 = time.monotonic()
        while not pred():
            if self.t_s - t0 > sim_s or time.monotonic() - wall0 > wall_cap_s:
                raise ScenarioError(
                    f"{what}: not within {sim_s:g} s SITL time (t={self.t_s:.2f}, mode={self.mode}, "
                    f"armed={self.armed}, z={self.z():.2f})"
                )
            await asyncio.sleep(0.005)
        return self.t_s

    async def sleep(self, sim_s: float, wall_cap_s: float = 120.0) -> None:
        t_end = self.t_s + sim_s
        wall0 = time.monotonic()
        while self.t_s < t_end:
            if time.monotonic() - wall0 > wall_cap_s:
                raise ScenarioError(f"SITL time stood still for {wall_cap_s:g} s of wall time")
            await asyncio.sleep(0.005)

    def z(self) -> float:
        return self.samples[-1].p[2] if self.samples else math.nan

    def p(self) -> tuple[float, float, float]:
        return self.samples[-1].p if self.samples else (math.nan,) * 3  # type: ignore[return-value]

    def landed_disarmed(self) -> bool:
        return not self.armed and abs(self.z()) < 0.3 if self.samples else False

    def snapshot(self, t0: float) -> dict[str, Any]:
        """Telemetry from SITL time t0 on, as JSON-able lists."""
        return {
            "samples": [[s.t_s, *s.p, *s.v, s.wall_s] for s in self.samples if s.t_s >= t0],
            "heartbeats": [list(h) for h in self.heartbeats if h[0] >= t0],
            "statustext": [list(s) for s in self.statustext if s[0] >= t0],
            "servo": [[t, pwm.get(9, 0), pwm.get(1, 0)] for t, pwm in self.servo if t >= t0],
            "acks": [list(a) for a in self.acks if a[0] >= t0],
        }


class ScenarioError(RuntimeError):
    """A scenario could not go on; its message says where it stood."""


# --- the SITL --------------------------------------------------------------------------------------


async def start_sitl(workdir: Path, speedup: float) -> asyncio.subprocess.Process:
    binary = ardupilot_bin()
    args = [
        str(binary),
        "--model",
        "quad",
        "--speedup",
        f"{speedup:g}",
        "--defaults",
        ardupilot_defaults(binary),
        "-I0",
        "-w",
        "--serial0",
        f"udpclient:{LOOPBACK}:{DAEMON_PORT}",
        "--serial1",
        f"udpclient:{LOOPBACK}:{OBSERVER_PORT}",
        "--serial2",
        "none",
    ]
    return await asyncio.create_subprocess_exec(
        *args,
        cwd=str(workdir),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )


def set_param(obs: Observer, name: str, value: float) -> None:
    obs.send(
        mavlink.MAVLink_param_set_message(1, 1, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32)
    )


async def wait_ready(obs: Observer) -> None:
    """Until the SITL streams local position (the EKF has settled: arming is possible)."""
    wall0 = time.monotonic()
    while not obs.samples:
        if obs.heartbeats:
            obs.request_streams()
        if time.monotonic() - wall0 > 120.0 or obs.t_s > EKF_READY_TIMEOUT_S:
            raise ScenarioError(
                f"SITL not streaming position (t={obs.t_s:.1f} s, heard={len(obs.heartbeats)})"
            )
        await asyncio.sleep(0.2)
    obs.request_streams()


# --- scenarios -------------------------------------------------------------------------------------


@dataclass
class Context:
    obs: Observer
    sitl: asyncio.subprocess.Process
    marks: dict[str, Any] = field(default_factory=dict)
    daemons: list[Proc] = field(default_factory=list)

    def mark(self, name: str) -> float:
        self.marks[name] = self.obs.t_s
        return self.obs.t_s


HOLD_PLAN = (
    "control.plan=[{action: takeoff, altitude_m: 2.0, speed_mps: 0.6, tolerance_m: 0.05},"
    " {action: hold, duration_s: 600}]"
)
FREEZE_PLAN = (
    "control.plan=[{action: takeoff, altitude_m: 2.0, speed_mps: 0.6, tolerance_m: 0.05},"
    " {action: hold, duration_s: 8}, {action: move, offset_ned_m: [1.0, 0.0, 0.0], speed_mps: 0.4},"
    " {action: hold, duration_s: 3}, {action: land}]"
)


async def start_daemon(ctx: Context, overrides: tuple[str, ...] = ()) -> Proc:
    args = ["run", "--profile", PROFILE, "--set", f"autopilot.url=udpin:{LOOPBACK}:{DAEMON_PORT}"]
    args += ["--set", f"operator.url=udpin:{LOOPBACK}:{OPERATOR_PORT}"]
    for o in (*EXTRA_OVERRIDES, *overrides):
        args += ["--set", o]
    d = await spawn(f"daemon {len(ctx.daemons)}", args)
    ctx.daemons.append(d)
    return d


async def wait_event(
    ctx: Context, d: Proc, event: str, sim_s: float, *, hold_after: float = math.inf, **match: Any
) -> dict[str, Any]:
    """The daemon's first log event `event` with fields `match`, within sim_s SITL seconds; a control
    hold after SITL time `hold_after` ends the wait at once (the scenario cannot go on)."""
    found: list[dict[str, Any]] = []

    def seen() -> bool:
        if d.proc.returncode is not None:
            raise ScenarioError(f"the daemon exited ({d.proc.returncode}) before {event!r} {match}")
        for e in d.events:
            if e.get("event") == "control state" and e.get("mode") == "hold" and e["t_s"] > hold_after:
                raise ScenarioError(f"the daemon held ({e['reason']}) before {event!r} {match}")
        found[:] = [
            e for e in d.events if e.get("event") == event and all(e.get(k) == v for k, v in match.items())
        ]
        return bool(found)

    await ctx.obs.until(seen, sim_s, f"daemon {event!r} {match}")
    return found[0]


async def flightctl_status(tries: int = 3) -> dict[str, Any]:
    """The last line of `flightctl watch 2 --json` over the daemon's operator link: what an operator
    sees (the control loop's rate among it)."""
    out: dict[str, Any] = {}
    for _ in range(tries):
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            "import sys; from flightd.console import main; sys.exit(main(sys.argv[1:]))",
            "--connect",
            f"udpout:{LOOPBACK}:{OPERATOR_PORT}",
            "--timeout",
            "5",
            "watch",
            "2",
            "--json",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.DEVNULL,
            cwd=str(REPO_ROOT),
        )
        raw, _ = await proc.communicate()
        lines = raw.decode().strip().splitlines()
        with contextlib.suppress(ValueError):
            out = json.loads(lines[-1] if lines else "{}")
        if "loop_hz" in out.get("flightd", {}).get("telemetry", {}):
            return out
    return out


async def until_airborne(ctx: Context, altitude_m: float, sim_s: float = 60.0) -> float:
    obs = ctx.obs
    return await obs.until(lambda: -obs.z() > altitude_m, sim_s, f"climb above {altitude_m} m")


async def land_and_disarm(ctx: Context) -> None:
    """Leave the vehicle on the ground and disarmed for the next scenario."""
    obs = ctx.obs
    if obs.landed_disarmed():
        return
    for _ in range(3):
        if obs.mode == "LAND":
            break
        obs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 9)
        await obs.sleep(1.0)
    try:
        await obs.until(lambda: not obs.armed, 30.0, "disarm after LAND")
    except ScenarioError:
        if abs(obs.z()) > 0.3:
            raise
        # On the ground but still armed (a failed scenario left it so): disarm it for the next one.
        obs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC)
        await obs.until(lambda: not obs.armed, 5.0, "forced disarm on the ground")


async def scenario_plan(ctx: Context) -> None:
    """The daemon alone (auto_engage): GUIDED, arm, take off by itself, hold, move 1 m, hold, land."""
    obs = ctx.obs
    d = await start_daemon(ctx)
    await wait_event(ctx, d, "autopilot connected", 300)
    ctx.mark("connected")
    await obs.until(lambda: obs.armed, 60.0, "armed by the daemon")
    ctx.mark("armed")
    await until_airborne(ctx, 0.5, 30.0)
    ctx.mark("airborne")
    await wait_event(ctx, d, "plan step", 120, index=1, hold_after=0.0)
    ctx.marks["flightctl"] = await flightctl_status()
    await wait_event(ctx, d, "control state", 120, mode="done", hold_after=0.0)
    ctx.mark("done")
    await obs.until(lambda: not obs.armed, 60.0, "disarmed after landing")
    ctx.mark("disarmed")


async def scenario_sigterm(ctx: Context) -> None:
    """SIGTERM mid-hover with the throttle stick at minimum: the vehicle must stay where it is."""
    obs = ctx.obs
    d = await start_daemon(ctx, (HOLD_PLAN,))
    await wait_event(ctx, d, "plan step", 120, name="hold 600s", hold_after=0.0)
    await obs.sleep(3.0)
    ctx.mark("sigterm")
    ctx.marks["daemon_rc"] = await d.stop(signal.SIGTERM)
    ctx.mark("exited")
    await obs.sleep(12.0)
    ctx.mark("end")
    await land_and_disarm(ctx)


async def scenario_freeze(ctx: Context) -> None:
    """The autopilot frozen 5 s (SIGSTOP) mid-hover; then no motion until an operator engage."""
    obs = ctx.obs
    d = await start_daemon(ctx, (FREEZE_PLAN,))
    await wait_event(ctx, d, "plan step", 120, name="hold 8s", hold_after=0.0)
    await obs.sleep(2.0)
    ctx.mark("freeze")
    ctx.sitl.send_signal(signal.SIGSTOP)
    await asyncio.sleep(5.0)
    ctx.sitl.send_signal(signal.SIGCONT)
    ctx.mark("thaw")
    await obs.sleep(8.0)
    ctx.mark("engage")
    d.proc.send_signal(signal.SIGUSR1)
    await wait_event(ctx, d, "plan step", 120, name="land", hold_after=ctx.marks["engage"])
    ctx.mark("land")
    await obs.until(lambda: not obs.armed, 60.0, "disarmed after landing")
    ctx.mark("disarmed")


async def scenario_disarm(ctx: Context) -> None:
    """A forced disarm by the autopilot while ACTIVE: the daemon must notice and never re-arm."""
    obs = ctx.obs
    d = await start_daemon(ctx, (HOLD_PLAN,))
    await wait_event(ctx, d, "plan step", 120, name="hold 600s", hold_after=0.0)
    await obs.sleep(2.0)
    ctx.mark("disarm")
    obs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC)
    await obs.until(lambda: not obs.armed, 5.0, "forced disarm")
    ctx.mark("disarmed")
    await obs.sleep(10.0)
    ctx.mark("end")


async def scenario_servo(ctx: Context) -> None:
    """The tilt servo on output 9 (accepted), then on a motor output (refused): on the ground."""
    obs = ctx.obs
    d = await start_daemon(
        ctx, ("control.auto_engage=false", "servo.initial_angle_deg=45.0", "servo.servo_instance=9")
    )
    await wait_event(ctx, d, "autopilot connected", 300)
    ctx.mark("connected")
    await obs.until(lambda: bool(obs.servo) and obs.servo[-1][1].get(9) == 1750, 20.0, "servo 9 at 1750 us")
    ctx.mark("servo_seen")
    await obs.sleep(3.0)
    await d.stop(signal.SIGTERM)
    ctx.mark("second")
    d = await start_daemon(
        ctx, ("control.auto_engage=false", "servo.initial_angle_deg=45.0", "servo.servo_instance=1")
    )
    await wait_event(ctx, d, "autopilot connected", 300)
    await obs.sleep(5.0)
    ctx.mark("end")


def _set_mode(obs: Observer, mode: int) -> None:
    obs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mode)


async def _mode(obs: Observer, mode: int, name: str) -> None:
    for _ in range(3):
        _set_mode(obs, mode)
        with contextlib.suppress(ScenarioError):
            await obs.until(lambda: obs.mode == name, 2.0, f"mode {name}")
            return
    raise ScenarioError(f"mode {name} not entered (still {obs.mode})")


async def scenario_dialect(ctx: Context) -> None:
    """What the daemon relies on of ArduCopter, probed with no daemon at all: run against the real
    SITL and against `flightd sim --flavour ardupilot`, the two must agree (a cross-check of the
    simulator's ArduCopter rules). Results go to ctx.marks."""
    obs, m = ctx.obs, ctx.marks
    # It never streams ODOMETRY: asking for it is refused (after the observer's own stream
    # requests are answered: COMMAND_ACK does not say which message an interval was for)
    await obs.sleep(2.0)
    n0 = len(obs.acks)
    obs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 331, 5000.0)
    await obs.until(lambda: any(c == 511 for _, c, _ in obs.acks[n0:]), 5.0, "ACK of the ODOMETRY interval")
    m["odometry_interval_result"] = next(r for _, c, r in obs.acks[n0:] if c == 511)
    # GUIDED, armed, on the ground: a climbing velocity setpoint (type_mask 3527) lifts nothing
    await _mode(obs, 4, "GUIDED")
    for _ in range(5):
        obs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        with contextlib.suppress(ScenarioError):
            await obs.until(lambda: obs.armed, 2.0, "armed")
            break
    if not obs.armed:
        raise ScenarioError("not armed in GUIDED")
    z0 = obs.z()
    for _ in range(40):
        obs.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 3527, 0, 0, 0, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0
            )
        )
        await obs.sleep(0.05)
    m["guided_setpoint_on_ground_climb_m"] = round(z0 - obs.z(), 3)
    # NAV_TAKEOFF (param7 = altitude) takes it up
    t0 = obs.t_s
    obs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
    await obs.until(lambda: obs.z() < -1.5, 30.0, "NAV_TAKEOFF to 1.5 m")
    m["takeoff_to_1m5_s"] = round(obs.t_s - t0, 2)
    await obs.sleep(4.0)
    # BRAKE holds whatever the throttle stick says (at minimum here)
    await _mode(obs, 17, "BRAKE")
    await obs.sleep(1.0)
    z1 = obs.z()
    await obs.sleep(3.0)
    m["brake_altitude_change_3s_m"] = round(abs(obs.z() - z1), 3)
    # LOITER follows the stick: at minimum it descends (timed from the mode command, as the
    # heartbeat that confirms the mode comes up to a second later)
    t_cmd, z2 = obs.t_s, obs.z()
    _set_mode(obs, 5)
    await obs.sleep(1.5)
    m["loiter_confirmed"] = obs.mode == "LOITER"
    for k in (1, 2, 3):
        at = [sm.p[2] for sm in obs.samples if sm.t_s <= t_cmd + 0.5 * k]
        m[f"loiter_descent_{k * 0.5:g}s_m"] = round(at[-1] - z2, 3)
    # LAND lands and disarms
    await _mode(obs, 9, "LAND")
    await obs.until(lambda: not obs.armed, 40.0, "disarm after LAND")
    m["land_disarmed"] = True


SCENARIOS: dict[str, Callable[[Context], Awaitable[None]]] = {
    "dialect": scenario_dialect,
    "servo": scenario_servo,
    "plan": scenario_plan,
    "sigterm": scenario_sigterm,
    "freeze": scenario_freeze,
    "disarm": scenario_disarm,
}


async def start_flightd_sim(workdir: Path, speedup: float) -> asyncio.subprocess.Process:
    """`flightd sim` as ArduCopter on the SITL's ports: serial0 to the daemon, serial1 to the
    observer, RC on RC_PORT; its EKF settles in 5 s instead of ~45 (the boot is not under test)."""
    scenario = workdir / "ardupilot_sim.yaml"
    scenario.write_text("autopilot:\n  flavour: ardupilot\n  ardupilot:\n    ekf_ready_s: 5.0\n")
    args = [
        sys.executable, "-m", "flightd", "sim", "--scenario", str(scenario), "--speed", f"{speedup:g}",
        "--offboard-port", str(DAEMON_PORT), "--gcs-port", str(OBSERVER_PORT), "--rc-port", str(RC_PORT),
        "--offboard-bind-port", "0", "--gcs-bind-port", "0",
    ]  # fmt: skip
    return await asyncio.create_subprocess_exec(
        *args,
        cwd=str(REPO_ROOT),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )


async def run(
    names: list[str], speedup: float, boot_speedup: float, autopilot: str = "arducopter"
) -> dict[str, Any]:
    loopback_up()
    out: dict[str, Any] = {"speedup": speedup, "autopilot": autopilot, "scenarios": {}}
    with tempfile.TemporaryDirectory(prefix="flightd-ardupilot-") as tmp:
        obs = Observer()
        await obs.start()
        if autopilot == "flightd-sim":
            sitl = await start_flightd_sim(Path(tmp), speedup)
            boot_speedup = speedup  # it has no SIM_SPEEDUP parameter
        else:
            sitl = await start_sitl(Path(tmp), boot_speedup)
        try:
            wall0 = time.monotonic()
            await wait_ready(obs)
            out["ready_t_s"] = obs.t_s
            out["ready_wall_s"] = round(time.monotonic() - wall0, 2)
            if boot_speedup != speedup:
                set_param(obs, "SIM_SPEEDUP", speedup)
            for name in names:
                ctx = Context(obs, sitl)
                t0 = obs.t_s
                wall0 = time.monotonic()
                res: dict[str, Any] = {"t0": t0, "error": ""}
                try:
                    if not obs.landed_disarmed():
                        raise ScenarioError(
                            f"vehicle not landed and disarmed before the scenario (z={obs.z():.2f})"
                        )
                    await SCENARIOS[name](ctx)
                except (ScenarioError, TimeoutError) as e:
                    res["error"] = str(e)
                finally:
                    res["events"] = []
                    for i, d in enumerate(ctx.daemons):
                        rc = await d.stop(signal.SIGTERM)
                        ctx.marks.setdefault("daemon_rc", rc)
                        res["events"] += [{**e, "daemon": i} for e in d.events]
                        res["daemon_tail"] = d.lines[-40:]
                    if res["error"]:
                        with contextlib.suppress(ScenarioError, TimeoutError):
                            await land_and_disarm(ctx)
                res["marks"] = ctx.marks
                res["wall_s"] = round(time.monotonic() - wall0, 2)
                res.update(obs.snapshot(t0))
                out["scenarios"][name] = res
        finally:
            if sitl.returncode is None:
                sitl.send_signal(signal.SIGCONT)
                sitl.terminate()
                try:
                    async with asyncio.timeout(5.0):
                        await sitl.wait()
                except TimeoutError:
                    sitl.kill()
                    await sitl.wait()
            await obs.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenarios", nargs="+", choices=sorted(SCENARIOS))
    ap.add_argument("--out", required=True, help="JSON result file")
    ap.add_argument("--speedup", type=float, default=1.0, help="SITL speed-up while flying")
    ap.add_argument("--boot-speedup", type=float, default=20.0, help="SITL speed-up until the EKF is ready")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="profile override")
    ap.add_argument(
        "--autopilot",
        choices=("arducopter", "flightd-sim"),
        default="arducopter",
        help="the real SITL binary, or flightd sim's ArduCopter personality (for cross-checks)",
    )
    args = ap.parse_args(argv)
    EXTRA_OVERRIDES.extend(args.set)
    if args.autopilot == "arducopter" and not ardupilot_bin().exists():
        print(f"no ArduCopter SITL binary at {ardupilot_bin()}", file=sys.stderr)
        return 4
    result = asyncio.run(run(args.scenarios, args.speedup, args.boot_speedup, args.autopilot))
    Path(args.out).write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


# --- figures from a scenario's result (pure: the tests and the report use them) ------------------


def samples_between(res: dict[str, Any], t0: float, t1: float) -> list[list[float]]:
    """Rows [t_s, x, y, z, vx, vy, vz, wall_s] of the SITL's LOCAL_POSITION_NED with t0 <= t_s <= t1."""
    return [r for r in res["samples"] if t0 <= r[0] <= t1]


def events(res: dict[str, Any], name: str, **match: Any) -> list[dict[str, Any]]:
    return [
        e
        for e in res.get("events", [])
        if e.get("event") == name and all(e.get(k) == v for k, v in match.items())
    ]


def step_times(res: dict[str, Any]) -> dict[str, tuple[float, list[float]]]:
    """Plan step name -> (SITL time it began, its reference point then); the first of each name."""
    out: dict[str, tuple[float, list[float]]] = {}
    for e in events(res, "plan step"):
        out.setdefault(e["name"], (float(e["t_s"]), list(e["ref_p_ned_m"])))
    return out


def max_deviation(rows: list[list[float]], point: list[float]) -> float:
    return max((math.dist(r[1:4], point) for r in rows), default=math.nan)


def altitude_change(res: dict[str, Any], t0: float, t1: float) -> float:
    """Largest |z - z(t0)| over [t0, t1] of the SITL's own position."""
    rows = samples_between(res, t0, t1)
    if not rows:
        return math.nan
    return max(abs(r[3] - rows[0][3]) for r in rows)


def mode_at(res: dict[str, Any], t_s: float) -> tuple[str, bool]:
    """(mode, armed) of the last HEARTBEAT at or before t_s."""
    last = ("", False)
    for t, mode, armed in res["heartbeats"]:
        if t > t_s:
            break
        last = (mode, armed)
    return last
