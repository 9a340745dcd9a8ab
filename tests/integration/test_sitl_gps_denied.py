"""GPS-denied SITL: the simulated autopilot has no GPS; its position comes only from the daemon's
vision odometry (the sim renders RGBD of a textured room from the true pose, the daemon's
vision_odometry task fuses it with the autopilot's IMU and sends ODOMETRY back). The daemon takes
off and flies a 1 m leg on that estimate; the TRUE position must end at the goal."""

from __future__ import annotations

import asyncio
import math

import pytest

from flightd.harness import SitlPorts, read_truth, start_daemon, start_sim

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]

PLAN = (
    "control.plan=[{action: hold, duration_s: 1.0},"
    " {action: takeoff, altitude_m: 1.0, speed_mps: 0.5, tolerance_m: 0.03}, {action: hold, duration_s: 3.0},"
    " {action: move, offset_ned_m: [1.0, 0.0, 0.0], speed_mps: 0.4, tolerance_m: 0.02},"
    " {action: hold, duration_s: 30.0}]"
)
GOAL_FROM_START_M = (1.0, 0.0, -1.0)
SETTLE_S = 3.0  # wall seconds of hold at the goal before the true position is read
VISION_TIMEOUT_S = 1.0  # profiles/scenarios/gps_denied.yaml odometry.vision_timeout_s


async def test_takeoff_and_a_1m_leg_on_vision_odometry_only(tmp_path):
    ports = SitlPorts.pick()
    truth_path = str(tmp_path / "truth.jsonl")
    sim = await start_sim(
        ports,
        scenario="profiles/scenarios/gps_denied.yaml",
        seed=3,
        truth_log=truth_path,
        extra=("--vo-port", "0"),
    )
    vo_port = sim.find("sim ready")[0]["vo_port"]
    daemon = await start_daemon(
        ports,
        profile="profiles/sitl_gps_denied.yaml",
        overrides=(f"vision_odometry.sim_port={vo_port}", PLAN),
    )
    try:
        await daemon.wait_event("plan step", 45, name="hold 30s")
        await asyncio.sleep(SETTLE_S)
        at_goal = read_truth(truth_path)[-1]
        # Vision stops (the daemon goes away): the autopilot dead-reckons, then has no position.
        await daemon.stop()
        await asyncio.sleep(VISION_TIMEOUT_S + 1.0)
    finally:
        await daemon.stop()
        await sim.stop()
    truth = read_truth(truth_path)
    stale = [e for e in daemon.find("control state") if e.get("reason") == "odometry stale"]
    assert not stale, daemon.lines[-20:]
    start = truth[0]["p_ned_m"]
    goal = [s + g for s, g in zip(start, GOAL_FROM_START_M, strict=True)]
    err = math.dist(at_goal["p_ned_m"], goal)
    assert err < 0.04, (at_goal["p_ned_m"], goal)
    # The autopilot's estimate was vision's: no position before the first vision message, fused
    # at camera rate while flying, and gone again after vision stopped.
    assert truth[0]["pos_valid"] is False and truth[0]["vision_fused"] == 0
    assert at_goal["pos_valid"] is True and at_goal["vision_fused"] > 20 * at_goal["t_s"] * 0.5
    assert truth[-1]["pos_valid"] is False
    status = sim.find("sim stopped")[0]["status"]
    assert status["vision"]["fused"] > 200 and status["rx"]["ODOMETRY"] >= status["vision"]["fused"]
    vo = daemon.find("vision odometry")
    assert vo and vo[-1]["vo_ok"] > 0.9 * vo[-1]["frames"] - 30 and vo[-1]["nonfinite"] == 0
