"""SITL: MAVProxy, with no option but --master, lists, shows and sets the daemon's parameters.

MAVProxy files the parameters it hears under the (system, component) of its target, which it takes
from the first heartbeat that names an autopilot. flightd's operator heartbeat says
MAV_AUTOPILOT_GENERIC (operator.heartbeat_autopilot), so MAVProxy targets 1:191 by itself; with
MAV_AUTOPILOT_INVALID it downloaded all parameters but `param show` printed none unless started
with --target-system 1 --target-component 191.

With signing (operator.signing.key_file holding a one-word passphrase, unsigned input rejected),
MAVProxy needs only `--cmd "signing key PASSPHRASE"`; an unsigned console gets no answer.

MAVProxy runs as an operator runs it, one process, its commands on stdin; each command is written
once MAVProxy has printed what the previous one waits for. A refused value's reason (longer than
one STATUSTEXT) reaches MAVProxy in full.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import sys
from pathlib import Path

import pytest

from flightd.config import load_profile
from flightd.harness import REPO_ROOT, Proc, SitlPorts, start_daemon, start_sim
from flightd.operator.params import ParamTable

from .test_sitl_operator import HOLD_PLAN, flightctl

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(300)]

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"  # the dev extra installs it next to python
STEP_TIMEOUT_S = 60.0  # each wait on MAVProxy's output; generous: the machine may be busy


SIGNING_PASSPHRASE = "flightd-sitl-key"  # MAVProxy's `signing key` takes one word


async def start_signed_operator_link(tmp_path: Path) -> tuple[SitlPorts, Proc, Proc]:
    """A sim and a daemon whose operator link signs and rejects unsigned input (key: the passphrase)."""
    key = tmp_path / "operator.key"
    key.write_text(SIGNING_PASSPHRASE)
    key.chmod(0o600)
    ports = SitlPorts.pick()
    sim = await start_sim(ports, speed=1.0, seed=7)
    daemon = await start_daemon(
        ports,
        overrides=(
            HOLD_PLAN,
            "control.auto_engage=false",
            f"operator.signing.key_file={key}",
            "operator.signing.unsigned=reject",
        ),
    )
    return ports, sim, daemon


class MavProxy:
    """mavproxy.py in its own process; every output line is kept, commands go to its stdin."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._changed = asyncio.Event()
        self._reader = asyncio.create_task(self._read())

    @classmethod
    async def start(cls, master: str, state_dir: Path, *extra: str) -> MavProxy:
        assert MAVPROXY.exists(), f"{MAVPROXY} missing: pip install the dev extra (MAVProxy)"
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            str(MAVPROXY),
            "--master",
            master,
            "--state-basedir",
            str(state_dir),
            *extra,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            cwd=str(state_dir),
        )
        return cls(proc)

    async def _read(self) -> None:
        assert self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            self.lines.append(line.decode(errors="replace").rstrip("\n"))
            self._changed.set()
        self._changed.set()

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command.encode() + b"\n")

    async def wait_for(self, pattern: str, *, after: int = 0) -> re.Match[str]:
        """The first line from `after` on that matches `pattern` (a regex searched in the line)."""
        rx = re.compile(pattern)
        try:
            async with asyncio.timeout(STEP_TIMEOUT_S):
                while True:
                    for line in self.lines[after:]:
                        if found := rx.search(line):
                            return found
                    if self._reader.done():
                        raise AssertionError("MAVProxy exited")
                    self._changed.clear()
                    await self._changed.wait()
        except TimeoutError:
            raise AssertionError(
                f"MAVProxy never printed {pattern!r}; output:\n" + "\n".join(self.lines)
            ) from None

    def mark(self) -> int:
        return len(self.lines)

    async def shown_value(self, name: str, want: float) -> float:
        """What `param show NAME` prints, asked again until it is `want` or the step times out:
        MAVProxy takes in the daemon's echo of a set on its own thread, a moment after the daemon
        has logged it."""
        async with asyncio.timeout(STEP_TIMEOUT_S):
            while True:
                mark = self.mark()
                self.send(f"param show {name}")
                value = float((await self.wait_for(rf"\b{name}\s+(\S+)", after=mark)).group(1))
                if value == pytest.approx(want):
                    return value
                await asyncio.sleep(0.5)

    async def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.send("exit")
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        try:
            async with asyncio.timeout(30):
                await self.proc.wait()
        except TimeoutError:
            self.proc.kill()
            await self.proc.wait()
        self._reader.cancel()


async def test_mavproxy_lists_shows_and_sets_parameters_with_only_master(tmp_path: Path) -> None:
    expected = ParamTable(load_profile(REPO_ROOT / "profiles" / "sitl.yaml"))
    ports = SitlPorts.pick()
    sim = await start_sim(ports, speed=1.0, seed=7)
    daemon = await start_daemon(ports, overrides=(HOLD_PLAN, "control.auto_engage=false"))
    url = f"udpout:127.0.0.1:{ports.operator}"
    mavproxy: MavProxy | None = None
    try:
        await daemon.wait_event("operator link open", 30)
        await daemon.wait_event("odometry streaming", 60)
        mavproxy = await MavProxy.start(url, tmp_path)
        # MAVProxy downloads every parameter and takes flightd as its target
        await mavproxy.wait_for(rf"Received {len(expected)} parameters")
        # param show lists them
        mark = mavproxy.mark()
        mavproxy.send("param show CTL_*")
        for p in expected.match("CTL_*"):
            await mavproxy.wait_for(rf"\b{p.name}\s+\S", after=mark)
        shown = await mavproxy.wait_for(r"\bCTL_KP_POS\s+(\S+)", after=mark)
        assert float(shown.group(1)) == pytest.approx(expected.get("CTL_KP_POS"))
        # param set changes the daemon's value, and param show shows the new one
        mavproxy.send("param set CTL_KP_POS 2.6")
        await daemon.wait_event("parameter set", STEP_TIMEOUT_S, name="CTL_KP_POS")
        assert await mavproxy.shown_value("CTL_KP_POS", 2.6) == pytest.approx(2.6)
        # A refused value: MAVProxy prints flightd's whole reason (several STATUSTEXT chunks)
        ok, reason = expected.set("DET_MIN_AREA", 600.0)
        assert not ok and len(reason) > 50
        mark = mavproxy.mark()
        mavproxy.send("param set DET_MIN_AREA 600")
        await mavproxy.wait_for(re.escape(reason), after=mark)
        # The daemon's side, through flightctl
        rc, out, err = await flightctl(url, "param", "get", "CTL_KP_POS", "--json")
        assert rc == 0 and json.loads(out)["value"] == pytest.approx(2.6), err
        rc, out, err = await flightctl(url, "param", "get", "DET_MIN_AREA", "--json")
        assert rc == 0 and json.loads(out)["value"] == pytest.approx(expected.get("DET_MIN_AREA")), err
    finally:
        if mavproxy is not None:
            await mavproxy.stop()
        await daemon.stop()
        await sim.stop()
    changed = [e for e in daemon.find("parameter set") if e.get("name") == "CTL_KP_POS"]
    assert changed and changed[0]["value"] == pytest.approx(2.6)


async def test_mavproxy_with_the_signing_key_sets_parameters_on_a_signed_link(tmp_path: Path) -> None:
    passphrase = SIGNING_PASSPHRASE
    ports, sim, daemon = await start_signed_operator_link(tmp_path)
    url = f"udpout:127.0.0.1:{ports.operator}"
    mavproxy: MavProxy | None = None
    try:
        await daemon.wait_event("operator link open", 30)
        await daemon.wait_event("odometry streaming", 60)
        # An unsigned console is not answered at all
        rc, _, err = await flightctl(url, "param", "get", "CTL_KP_POS", "--json")
        assert rc != 0, err
        mavproxy = await MavProxy.start(url, tmp_path, "--cmd", f"signing key {passphrase}")
        await mavproxy.wait_for(r"Received \d+ parameters")
        mavproxy.send("param set CTL_KD_VEL 2.7")
        await daemon.wait_event("parameter set", STEP_TIMEOUT_S, name="CTL_KD_VEL")
        assert await mavproxy.shown_value("CTL_KD_VEL", 2.7) == pytest.approx(2.7)
    finally:
        if mavproxy is not None:
            await mavproxy.stop()
        await daemon.stop()
        await sim.stop()
    # The daemon kept its signing state beside the key, MAVProxy's stream in it
    state = json.loads((tmp_path / "operator.key.operator_state.json").read_text())
    assert any(row[1] == 255 for row in state["streams"])
