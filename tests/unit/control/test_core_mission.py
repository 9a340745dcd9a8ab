"""The control core flying a `mission` plan step through the mission controller: engage by the
plan, operator commands reaching the mission, and the mission aborted when the core holds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.control.core import ControlCore, Request
from flightd.control.plan import PlanStep
from flightd.control.policies import PoliciesConfig
from flightd.mission.controller import MissionControlConfig, MissionController, PlaneBody
from flightd.mission.core import MissionConfig, MissionState
from flightd.msgs import ControlMode, OperatorCommand, OperatorCommandKind
from flightd.perception.extrinsics import RigExtrinsics

from .test_core import LIMITS, FakeAutopilot, cfg, drive, odom

K = OperatorCommandKind


def core_with_mission(**mission_kw) -> ControlCore:
    mission = MissionController(MissionConfig(**mission_kw), PoliciesConfig(), RigExtrinsics(), LIMITS)
    return ControlCore(cfg(), [PlanStep("mission"), PlanStep("land")], mission)


def test_the_plan_engages_the_mission_and_its_setpoints_fly():
    core = core_with_mission()
    res = drive(core, FakeAutopilot(), 0.0, 1.5)
    outs = [r.mission for r in res if r.mission is not None]
    assert outs, "the mission never stepped"
    assert outs[0].mission.state is MissionState.ACQUIRE  # the plan step is the engage
    assert all(r.setpoint is not None for r in res if r.state.mode is ControlMode.ACTIVE)
    # solved at mission_control.rate_hz (50), not on every 200 Hz odometry sample
    assert 45 <= len(outs) <= 55  # 1 s of mission (it starts after the 0.5 s offboard entry)


def test_operator_commands_reach_the_mission_and_abort_backs_off_instead_of_holding():
    core = core_with_mission()
    cmds = {
        1.0: OperatorCommand(1.0, K.SET_STANDOFF, extra={"standoff_m": 0.8}),
        1.2: OperatorCommand(1.2, K.MANUAL_DISTANCE, extra={"manual": 1.0, "distance_rate_mps": 0.05}),
        1.5: OperatorCommand(1.5, K.HOLD, source="console"),
    }
    res = drive(core, FakeAutopilot(), 0.0, 2.0, commands=cmds)
    last = next(r.mission for r in reversed(res) if r.mission is not None)
    assert last.mission.standoff_m == 0.8
    assert last.mission.manual_distance and core.manual_rate_mps == 0.05
    assert last.mission.state is MissionState.ABORT  # the mission backs off ...
    assert res[-1].state.mode is ControlMode.ACTIVE  # ... and the core keeps flying it


def test_the_core_holding_aborts_the_mission_so_a_resume_starts_from_acquire():
    core = core_with_mission()
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    assert core.mission is not None and core.mission.core.state is MissionState.ACQUIRE
    drive(core, ap, 1.0, 1.2, link_ok=False)
    assert core.mode is ControlMode.HOLD
    assert core.mission.core.state is MissionState.ABORT
    res = drive(core, ap, 1.2, 3.0, commands={1.3: OperatorCommand(1.3, K.ENGAGE)})
    states = [r.mission.mission.state for r in res if r.mission is not None]
    assert states and states[-1] is MissionState.ACQUIRE


def test_mission_commands_without_a_mission_controller_are_refused_with_a_reason():
    core = ControlCore(cfg(), [PlanStep("hold", duration_s=5.0)])
    res = drive(core, FakeAutopilot(), 0.0, 0.5, commands={0.2: OperatorCommand(0.2, K.SELECT_TARGET)})
    assert any("refused: no mission controller" in r.state.reason for r in res)


def test_a_mission_that_gives_up_after_its_retries_lands_or_holds_per_profile():
    for after in ("land", "hold"):
        # Given a mission with one retry that never finds a target, the wall seen 1.2 m from the tip
        mission = MissionController(
            MissionConfig(acquire_timeout_s=1.0, max_retries=1, after_retries=after),
            PoliciesConfig(),
            RigExtrinsics(),
            LIMITS,
            MissionControlConfig(plane_timeout_s=10.0),
        )
        assert np.allclose(mission.rig.p_tip_body(0.0), (1.0, 0.0, 0.0))
        mission.plane = PlaneBody(0.0, np.array([-1.0, 0.0, 0.0]), 2.2)
        core = ControlCore(cfg(), [PlanStep("mission"), PlanStep("land")], mission)
        res = drive(core, FakeAutopilot(), 0.0, 5.0)
        states = [r.mission.mission for r in res if r.mission is not None]
        events = [e for m in states for e in m.events]
        # Then both attempts ran, and the give-up came after the second one
        assert [(e.to_state, e.attempt) for e in events] == [
            (MissionState.ACQUIRE, 1),
            (MissionState.RECOVER, 1),
            (MissionState.ACQUIRE, 2),
            (MissionState.RECOVER, 2),
            (MissionState.ABORT, 2),
        ]
        lands = [r for r in res if Request.LAND_MODE in r.requests]
        if after == "land":
            # the core asks the autopilot to land, once, and leaves the mission
            assert len(lands) == 1 and core.mode is ControlMode.DONE
            assert core.reason.startswith("mission gave up: retries_exhausted")
        else:
            # the mission hovers backed off, flown by the core, until an operator engages
            assert not lands and core.mode is ControlMode.ACTIVE
            assert core.mission is not None and core.mission.core.state is MissionState.ABORT


def no_odometry(t):
    return None


def test_stale_odometry_mid_mission_backs_off_and_resumes_once_odometry_is_back():
    # Given a mission flying its attempt
    core = core_with_mission()
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    assert core.mission is not None and core.mission.core.state is MissionState.ACQUIRE
    # When odometry stops for 0.5 s (a starved machine), the core holds and the mission backs off
    drive(core, ap, 1.0, 1.5, odom_fn=no_odometry)
    assert core.mode is ControlMode.HOLD and core.reason == "odometry stale"
    assert core.mission.core.state is MissionState.RECOVER
    # Then with odometry back for resume_after_loss_s, the core flies the mission's recovery itself
    res = drive(core, ap, 1.5, 3.5)
    resumed = next(r for r in res if r.state.mode is ControlMode.ACTIVE)
    assert resumed.state.t_s >= 1.5 + core.cfg.resume_after_loss_s - 1e-9
    assert "mission resumes" in resumed.state.reason
    outs = [r.mission.mission for r in res if r.mission is not None]
    assert outs and outs[0].state is MissionState.RECOVER and outs[0].attempt == 1
    assert all(r.setpoint is not None for r in res)


def test_an_operator_hold_during_an_odometry_loss_makes_the_hold_final():
    core = core_with_mission()
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    drive(core, ap, 1.0, 1.5, odom_fn=no_odometry)
    res = drive(core, ap, 1.5, 4.0, commands={1.6: OperatorCommand(1.6, K.HOLD, source="console")})
    assert all(r.state.mode is ControlMode.HOLD for r in res)
    assert core.mission is not None and core.mission.core.state is MissionState.ABORT


def test_without_auto_resume_an_odometry_loss_hold_stays_final():
    mission = MissionController(MissionConfig(), PoliciesConfig(), RigExtrinsics(), LIMITS)
    core = ControlCore(
        replace(cfg(), resume_after_loss_s=0.0), [PlanStep("mission"), PlanStep("land")], mission
    )
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    drive(core, ap, 1.0, 1.5, odom_fn=no_odometry)
    res = drive(core, ap, 1.5, 4.0)
    assert all(r.state.mode is ControlMode.HOLD for r in res)
    assert mission.core.state is MissionState.ABORT


def test_a_resume_needs_the_vehicle_still_offboard_and_armed():
    core = core_with_mission()
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    drive(core, ap, 1.0, 1.5, odom_fn=no_odometry)
    ap.mode = "POSCTL"  # the pilot took over during the loss
    res = drive(core, ap, 1.5, 4.0)
    assert all(r.state.mode is ControlMode.HOLD for r in res)


SEGMENTS = st.lists(
    st.tuples(st.sampled_from(["fly", "stale", "link_loss", "operator_hold"]), st.floats(0.05, 1.5)),
    min_size=1,
    max_size=8,
)


@settings(max_examples=40, deadline=None)
@given(segments=SEGMENTS, retries=st.integers(0, 2))
def test_only_stale_odometry_resumes_by_itself_and_retries_stay_bounded(segments, retries):
    # Given a mission flying its first attempt
    core = core_with_mission(max_retries=retries)
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.0)
    t, final = 1.0, False
    for kind, dur in segments:
        cmds = {t: OperatorCommand(t, K.HOLD, source="console")} if kind == "operator_hold" else None
        res = drive(
            core,
            ap,
            t,
            t + dur,
            link_ok=kind != "link_loss",
            odom_fn=no_odometry if kind == "stale" else odom,
            commands=cmds,
        )
        t += dur
        if kind in ("link_loss", "operator_hold") and any(r.state.mode is ControlMode.HOLD for r in res):
            final = True
        # Then a hold for the operator or the link is final: nothing resumes the mission but an engage
        if final:
            assert all(r.state.mode is not ControlMode.ACTIVE for r in res[-1:])
            assert core.mission is not None and core.mission.core.state is MissionState.ABORT
        # every setpoint sent is finite, and the retries never pass the profile's limit
        for r in res:
            if r.setpoint is not None:
                assert all(math.isfinite(v) for v in (*r.setpoint.p_ned_m, *r.setpoint.v_ned_mps))
            if r.mission is not None:
                assert r.mission.mission.retries <= retries


def takeoff_mission_core(**cfg_kw) -> tuple[ControlCore, FakeAutopilot]:
    """The demo's plan (takeoff, mission, land) climbing from the ground: at t = 1.5 s the vehicle
    (following its reference exactly) is half-way up the takeoff step."""
    mission = MissionController(MissionConfig(), PoliciesConfig(), RigExtrinsics(), LIMITS)
    plan = [PlanStep("takeoff", altitude_m=1.5, speed_mps=1.0), PlanStep("mission"), PlanStep("land")]
    core = ControlCore(cfg(ref_accel_mps2=3.0, **cfg_kw), plan, mission)
    ap = FakeAutopilot()
    ground = (0.0, 0.0, 0.0)
    drive(core, ap, 0.0, 1.5, odom_fn=lambda t: odom(t, p=core.runner.ref_p if core.runner else ground))
    assert core.mode is ControlMode.ACTIVE and core.runner is not None and core.runner.index == 0
    assert -1.5 < core.runner.ref_p[2] < -0.2
    return core, ap


def test_stale_odometry_in_a_takeoff_step_resumes_the_takeoff_once_odometry_is_back():
    # Given the plan climbing through its takeoff step
    core, ap = takeoff_mission_core()
    assert core.runner is not None
    where = core.runner.ref_p
    # When odometry stops for 0.5 s (a starved machine), the core holds where the vehicle was
    drive(core, ap, 1.5, 2.0, odom_fn=no_odometry)
    assert core.mode is ControlMode.HOLD and core.reason == "odometry stale"
    # Then with odometry back for resume_after_loss_s, the plan resumes from where the vehicle is
    res = drive(
        core,
        ap,
        2.0,
        6.0,
        odom_fn=lambda t: odom(t, p=core.runner.ref_p if core.mode is ControlMode.ACTIVE else where),
    )
    resumed = next(r for r in res if r.state.mode is ControlMode.ACTIVE)
    assert resumed.state.t_s >= 2.0 + core.cfg.resume_after_loss_s - 1e-9
    assert "plan resumes (takeoff 1.5m)" in resumed.state.reason
    # and the takeoff ends at its own goal, 1.5 m above the ground, and hands over to the mission
    assert any(r.mission is not None for r in res)
    assert core.runner.index == 1 and math.isclose(core.runner.ref_p[2], -1.5, abs_tol=1e-6)
    # nothing streamed during the wait is a move: the hold is the last fresh pose
    waiting = [r for r in res if r.state.mode is ControlMode.HOLD]
    assert waiting and all(r.setpoint is not None and r.setpoint.p_ned_m == where for r in waiting)


def test_a_plan_step_hold_stays_final_when_the_link_drops_during_the_wait():
    core, ap = takeoff_mission_core()
    drive(core, ap, 1.5, 2.0, odom_fn=no_odometry)
    drive(core, ap, 2.0, 2.3, link_ok=False)
    res = drive(core, ap, 2.3, 5.0)
    assert all(r.state.mode is ControlMode.HOLD for r in res)


def test_without_auto_resume_a_plan_step_hold_stays_final():
    core, ap = takeoff_mission_core(resume_after_loss_s=0.0)
    drive(core, ap, 1.5, 2.0, odom_fn=no_odometry)
    res = drive(core, ap, 2.0, 5.0)
    assert all(r.state.mode is ControlMode.HOLD for r in res)
