"""Recovery end to end, in lockstep: odometry withheld by the simulator for 0.8 s during ALIGN
(a starved machine, an estimator gap) holds the daemon; once odometry is back it resumes the
mission by itself, backs off and retries from ACQUIRE, without an operator."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import pytest

from flightd.demo import DEFAULT_PROFILE, DEFAULT_SCENARIO
from flightd.harness import SitlPorts, lockstep_port, relay_mission_states, start_daemon, start_sim

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(900)]

SIM_S = 34.0  # take-off, ACQUIRE, ALIGN, the dropout, the recovery and the retry's ACQUIRE
DROPOUT = "faults:\n  odometry_dropout:\n    state: align\n    duration_s: 0.8\n"


async def test_stale_odometry_during_align_holds_then_the_mission_retries_by_itself(tmp_path: Path) -> None:
    faults = tmp_path / "dropout.yaml"
    faults.write_text(DROPOUT)
    ports = SitlPorts.pick()
    sim = await start_sim(
        ports,
        scenario=DEFAULT_SCENARIO,
        speed=0.0,
        seed=6,
        extra=(
            "--sensor-port",
            "0",
            "--control-port",
            "0",
            "--duration",
            str(SIM_S),
            "--faults",
            str(faults),
        ),
        lockstep=True,
    )
    sensor_port = sim.find("sim ready")[0]["sensor_port"]
    daemon = await start_daemon(
        ports,
        profile=DEFAULT_PROFILE,
        overrides=(f"sensors.sim_port={sensor_port}",),
        lockstep_port=lockstep_port(sim),
    )
    # the dropout starts on a mission state: the simulator hears of each from the daemon's log
    relay = asyncio.create_task(relay_mission_states(daemon, sim.find("sim ready")[0]["control_port"]))
    try:
        await asyncio.wait_for(sim.proc.wait(), 800.0)
    finally:
        relay.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await relay
        await daemon.stop()
        await sim.stop()
    control = [(e.get("mode"), str(e.get("reason"))) for e in daemon.find("control state")]
    held = control.index(("hold", "odometry stale"))
    resumed = next(
        i for i, (mode, why) in enumerate(control) if mode == "active" and "mission resumes" in why
    )
    assert held < resumed, control
    assert all(mode != "hold" for mode, _ in control[resumed:]), control
    moves = [(e.get("from_state"), e.get("state"), e.get("attempt")) for e in daemon.find("mission state")]
    # the dropout hit ALIGN: the attempt backed off into RECOVER and the retry began from ACQUIRE
    assert ("align", "recover", 1) in moves, moves
    assert ("recover", "acquire", 2) in moves, moves
    assert moves.index(("align", "recover", 1)) < moves.index(("recover", "acquire", 2))
    report = sim.find("sim stopped")[0]
    assert report["faults"]["injected"]["odometry_dropped"] > 0, report
