"""Control core: entry sequence, plan execution, holds and their reasons (no asyncio, no sockets)."""

from __future__ import annotations

import itertools
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.control.core import ControlCore, CoreConfig, Request
from flightd.control.limits import Limits, within_limits
from flightd.control.plan import PlanStep
from flightd.msgs import (
    Autopilot,
    ControlMode,
    Odometry,
    OperatorCommand,
    OperatorCommandKind,
    SetpointKind,
    VehicleStatus,
)

LIMITS = Limits(3.0, 1.0, math.radians(30), 20.0)


def cfg(**kw) -> CoreConfig:
    base = dict(
        setpoint_kind=SetpointKind.ACCELERATION,
        kp_pos=2.0,
        kd_vel=2.5,
        kp_vel_mode=1.0,
        limits=LIMITS,
        odometry_timeout_s=0.2,
        offboard_entry_s=0.5,
        request_retry_s=1.0,
        auto_engage=True,
        max_offset_m=10.0,
    )
    base.update(kw)
    return CoreConfig(**base)


def odom(t: float, p=(0.0, 0.0, -1.0), v=(0.0, 0.0, 0.0)) -> Odometry:
    return Odometry(t, p, v, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def vehicle(t: float, mode: str = "POSCTL", armed: bool = False) -> VehicleStatus:
    return VehicleStatus(t, Autopilot.PX4, armed, mode, 0, 0, 4)


class FakeAutopilot:
    """Grants arm and offboard requests immediately, like a healthy PX4."""

    def __init__(self) -> None:
        self.mode, self.armed = "POSCTL", False

    def apply(self, reqs) -> None:
        for r in reqs:
            if r is Request.ARM:
                self.armed = True
            elif r is Request.OFFBOARD:
                self.mode = "OFFBOARD"
            elif r is Request.HOLD_MODE:
                self.mode = "AUTO.LOITER"


def drive(
    core: ControlCore,
    ap: FakeAutopilot,
    t0: float,
    t1: float,
    dt: float = 0.005,
    link_ok=True,
    odom_fn=odom,
    commands=None,
):
    t = t0
    results = []
    commands = dict(commands or {})
    while t < t1:
        cmd = None
        for tc in list(commands):
            if t >= tc:
                cmd = commands.pop(tc)
                break
        r = core.step(t, odom_fn(t), vehicle(t, ap.mode, ap.armed), link_ok, cmd)
        ap.apply(r.requests)
        results.append(r)
        t += dt
    return results


def test_streams_before_asking_for_offboard_then_runs_plan():
    # Given a hold plan and an autopilot that grants requests
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=1.0)]), FakeAutopilot()
    # When the loop runs for 3 s
    res = drive(core, ap, 0.0, 3.0)
    # Then setpoints streamed from the first step, offboard was asked only after offboard_entry_s
    assert res[0].setpoint is not None
    t_offboard = next(r.state.t_s for r in res if Request.OFFBOARD in r.requests)
    assert t_offboard >= 0.5
    assert any(Request.ARM in r.requests for r in res)
    # and the plan ran to completion
    assert core.mode is ControlMode.DONE


def test_requests_are_retried_at_the_retry_period():
    # Given an autopilot that never grants anything
    core = ControlCore(cfg(), [PlanStep("hold", duration_s=1.0)])
    res = [core.step(t * 0.005, odom(t * 0.005), vehicle(t * 0.005), True) for t in range(int(3.2 / 0.005))]
    arm_times = [r.state.t_s for r in res if Request.ARM in r.requests]
    # Then arming is asked once a second, not at every step
    assert len(arm_times) == 4
    assert all(b - a >= 0.999 for a, b in itertools.pairwise(arm_times))


def test_stale_odometry_commands_blind_hold_and_without_auto_resume_stays_until_engage():
    core = ControlCore(cfg(resume_after_loss_s=0.0), [PlanStep("hold", duration_s=100.0)])
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    assert core.mode is ControlMode.ACTIVE
    # When odometry stops arriving
    res = drive(core, ap, 2.0, 2.5, odom_fn=lambda t: None)
    # Then after odometry_timeout_s the core holds, streaming zero-velocity setpoints
    assert core.mode is ControlMode.HOLD and core.reason == "odometry stale"
    assert res[-1].setpoint.kind is SetpointKind.VELOCITY and res[-1].setpoint.v_ned_mps == (0, 0, 0)
    # When odometry comes back it keeps holding (position hold), not resuming by itself
    drive(core, ap, 2.5, 4.0)
    assert core.mode is ControlMode.HOLD
    # Until the operator engages
    drive(core, ap, 4.0, 6.0, commands={4.0: OperatorCommand(4.0, OperatorCommandKind.ENGAGE)})
    assert core.mode is ControlMode.ACTIVE


def test_stale_odometry_that_came_back_resumes_the_plan_after_the_resume_delay():
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=100.0)]), FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    drive(core, ap, 2.0, 2.5, odom_fn=lambda t: None)
    assert core.mode is ControlMode.HOLD and core.reason == "odometry stale"
    # When odometry comes back it holds position for resume_after_loss_s, then the plan goes on
    res = drive(core, ap, 2.5, 4.5)
    t_active = next(r.state.t_s for r in res if r.state.mode is ControlMode.ACTIVE)
    assert 2.5 + core.cfg.resume_after_loss_s - 1e-9 <= t_active < 2.5 + core.cfg.resume_after_loss_s + 0.1
    assert all(r.state.mode is ControlMode.HOLD for r in res if r.state.t_s < t_active)


def test_link_loss_holds():
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=100.0)]), FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    drive(core, ap, 2.0, 2.1, link_ok=False)
    assert core.mode is ControlMode.HOLD and "link" in core.reason
    drive(core, ap, 2.1, 4.0, link_ok=True)
    assert core.mode is ControlMode.HOLD


def test_leaving_offboard_holds_with_reason():
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=100.0)]), FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    ap.mode = "AUTO.LOITER"  # the autopilot's offboard-loss failsafe, or the pilot
    drive(core, ap, 2.0, 2.1)
    assert core.mode is ControlMode.HOLD and "AUTO.LOITER" in core.reason


def test_not_engaged_streams_nothing():
    core, ap = ControlCore(cfg(auto_engage=False), [PlanStep("hold", duration_s=1.0)]), FakeAutopilot()
    res = drive(core, ap, 0.0, 1.0)
    assert all(r.setpoint is None and not r.requests for r in res)
    assert core.mode is ControlMode.IDLE


def test_hold_point_is_position_held_with_pd():
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=100.0)]), FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    # When the vehicle is 0.5 m south of its hold point
    r = core.step(2.0, odom(2.0, p=(-0.5, 0.0, -1.0)), vehicle(2.0, "OFFBOARD", True), True)
    # Then the acceleration points north with kp * error
    assert r.setpoint.kind is SetpointKind.ACCELERATION
    assert math.isclose(r.setpoint.a_ned_mps2[0], 1.0, rel_tol=1e-9)


def test_operator_move_refused_beyond_max_offset():
    core, ap = ControlCore(cfg(), [PlanStep("hold", duration_s=100.0)]), FakeAutopilot()
    drive(core, ap, 0.0, 2.0)
    before = core.hold_p
    core.step(
        2.0,
        odom(2.0),
        vehicle(2.0, "OFFBOARD", True),
        True,
        OperatorCommand(2.0, OperatorCommandKind.MOVE, (100.0, 0.0, 0.0)),
    )
    assert core.hold_p == before and "refused" in core.reason


@settings(max_examples=150, deadline=None)
@given(
    ps=st.lists(
        st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
        min_size=5,
        max_size=40,
    ),
    vs=st.floats(allow_nan=True, allow_infinity=True),
    gaps=st.lists(st.booleans(), min_size=5, max_size=40),
)
def test_every_setpoint_is_finite_and_within_limits(ps, vs, gaps):
    # Given garbage odometry, dropouts and a running plan
    core, ap = ControlCore(cfg(), [PlanStep("move", offset_ned_m=(3.0, 0.0, 0.0))]), FakeAutopilot()
    t = 0.0
    for i, p in enumerate(ps):
        o = (
            None
            if gaps[i % len(gaps)]
            else Odometry(t, p, (vs, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        )
        r = core.step(t, o, vehicle(t, ap.mode, ap.armed), True)
        ap.apply(r.requests)
        # Then no setpoint is ever non-finite or outside the limits
        if r.setpoint is not None:
            assert within_limits(r.setpoint, LIMITS), r.setpoint
        t += 0.05
