"""Control core safety invariants: where a hold holds, what odometry is believed, the speed
governor, the divergence monitor and the autopilot's own disarm (pure core, no sockets)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.control.core import ControlCore, Request
from flightd.control.limits import within_limits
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
from tests.unit.control.test_core import LIMITS, FakeAutopilot, cfg, drive, odom, vehicle

GROUND = (0.0, 0.0, 0.0)
HOVER = (0.0, 0.0, -1.5)


def hover_core(plan: list[PlanStep] | None = None, **kw) -> tuple[ControlCore, FakeAutopilot]:
    """A core engaged on the ground that took off to 1.5 m (a vehicle that follows its reference
    exactly) and is ACTIVE there at t = 3 s, running `plan`."""
    takeoff = PlanStep("takeoff", altitude_m=1.5, speed_mps=1.0)
    core = ControlCore(
        cfg(ref_accel_mps2=3.0, **kw), [takeoff, *(plan or [PlanStep("hold", duration_s=1e3)])]
    )
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 3.0, odom_fn=lambda t: odom(t, p=core.runner.ref_p if core.runner else GROUND))
    assert core.mode is ControlMode.ACTIVE and core.runner.index >= 1
    assert core.runner.ref_p[2] == HOVER[2]
    return core, ap


def test_stale_odometry_holds_at_the_last_fresh_pose_not_the_engage_pose():
    # Given a vehicle engaged on the ground and now hovering at 1.5 m
    core, ap = hover_core(resume_after_loss_s=0.0)  # hold until engage: no auto-resume
    # When odometry stops for 2 s (the autopilot froze)
    drive(core, ap, 3.0, 5.0, odom_fn=lambda t: None)
    assert core.mode is ControlMode.HOLD
    # Then the hold point is where the vehicle last was, not the engage point on the ground
    assert core.hold_p == HOVER
    # and when odometry comes back the hold commands no descent
    res = drive(core, ap, 5.0, 7.0, odom_fn=lambda t: odom(t, p=HOVER))
    assert core.mode is ControlMode.HOLD
    assert all(r.setpoint is not None and r.setpoint.a_ned_mps2[2] <= 1e-9 for r in res)


def test_after_a_loss_the_hold_re_anchors_where_the_vehicle_is_when_odometry_returns():
    core, ap = hover_core(resume_after_loss_s=0.0)  # hold until engage: no auto-resume
    drive(core, ap, 3.0, 4.0, odom_fn=lambda t: None)
    # When odometry returns 0.4 m higher (the vehicle drifted while nothing was heard)
    back = (0.1, 0.0, -1.9)
    res = drive(core, ap, 4.0, 6.0, odom_fn=lambda t: odom(t, p=back))
    # Then nothing moves it back: the hold is where the vehicle is
    assert core.hold_p == back
    assert all(math.dist(r.setpoint.a_ned_mps2, (0.0, 0.0, 0.0)) < 1e-9 for r in res[5:])
    # and it stays holding until an engage
    assert core.mode is ControlMode.HOLD


def test_an_automatic_resume_after_a_loss_starts_from_where_the_vehicle_is():
    plan = [PlanStep("hold", duration_s=2.0), PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0))]
    core, ap = hover_core(plan)
    drive(core, ap, 3.0, 3.5, odom_fn=lambda t: None)
    # When odometry returns 0.4 m higher and stays fresh past the resume delay
    back = (0.1, 0.0, -1.9)

    def follows(t):  # the vehicle stays where it came back until the plan flies it
        active = core.mode is ControlMode.ACTIVE and core.runner is not None
        return odom(t, p=core.runner.ref_p if active else back)

    res = drive(core, ap, 3.5, 7.0, odom_fn=follows)
    assert core.mode is ControlMode.ACTIVE and "plan resumes" in core.reason, core.reason
    # Then the plan flies on from there: the move's reference keeps the vehicle's altitude
    assert core.runner is not None
    assert math.isclose(core.runner.ref_p[2], back[2], abs_tol=1e-9)
    # and no setpoint before or after the resume pulls it back towards the old hover point
    assert all(r.setpoint is not None and r.setpoint.a_ned_mps2[2] <= 1e-9 for r in res)


def test_re_engage_after_a_loss_resumes_the_plan_from_where_the_vehicle_is():
    plan = [PlanStep("hold", duration_s=2.0), PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0))]
    core, ap = hover_core(plan)
    drive(core, ap, 3.0, 3.5, odom_fn=lambda t: None)
    drive(core, ap, 3.5, 4.0, odom_fn=lambda t: odom(t, p=HOVER))
    engage = {4.0: OperatorCommand(4.0, OperatorCommandKind.ENGAGE)}
    drive(core, ap, 4.0, 8.0, odom_fn=lambda t: odom(t, p=HOVER), commands=engage)
    # Then the plan's reference runs at the vehicle's altitude, never at the engage altitude
    assert core.runner is not None
    assert math.isclose(core.runner.ref_p[2], HOVER[2], abs_tol=1e-9)


def test_a_takeoff_interrupted_and_resumed_keeps_its_goal():
    # Given a takeoff to 1.5 m from the ground, interrupted at 1.0 m by a loss
    core = ControlCore(cfg(), [PlanStep("takeoff", altitude_m=1.5), PlanStep("hold", duration_s=100.0)])
    ap = FakeAutopilot()
    drive(core, ap, 0.0, 1.5, odom_fn=lambda t: odom(t, p=GROUND))
    drive(core, ap, 1.5, 2.0, odom_fn=lambda t: odom(t, p=(0.0, 0.0, -1.0)))
    drive(core, ap, 2.0, 2.5, odom_fn=lambda t: None)
    engage = {3.0: OperatorCommand(3.0, OperatorCommandKind.ENGAGE)}
    drive(core, ap, 2.5, 12.0, odom_fn=lambda t: odom(t, p=(0.0, 0.0, -1.0)), commands=engage)
    # Then the resumed takeoff still goes to 1.5 m above the ground, not 1.5 m above the resume point
    assert core.runner is not None
    assert math.isclose(core.runner.ref_p[2], -1.5, abs_tol=1e-6)


def test_a_position_jump_is_rejected_and_never_flown():
    core, ap = hover_core()
    rejected0 = core.rejected_odometry
    # When the estimate jumps 100 m and stays there for 2 s
    far = (100.0, 0.0, -1.5)
    res = drive(core, ap, 3.0, 5.0, odom_fn=lambda t: odom(t, p=far))
    # Then the jump is counted, the vehicle holds and no setpoint pushes toward either pose
    assert core.rejected_odometry > rejected0
    assert core.mode is ControlMode.HOLD and "jump" in core.reason
    assert all(math.dist(r.setpoint.a_ned_mps2, (0.0, 0.0, 0.0)) < 0.05 for r in res)
    # and, once the new pose has proved consistent, the hold re-anchors there (not back 100 m)
    assert core.hold_p == far


def test_a_velocity_jump_is_rejected():
    core, _ap = hover_core()
    r = core.step(3.0, odom(3.0, p=HOVER, v=(30.0, 0.0, 0.0)), vehicle(3.0, "OFFBOARD", True), True)
    assert core.rejected_odometry >= 1
    assert r.setpoint is not None and abs(r.setpoint.a_ned_mps2[0]) < 0.05


def test_a_reset_counter_change_re_anchors_the_hold_and_the_plan():
    plan = [PlanStep("hold", duration_s=3.0), PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0))]
    core, ap = hover_core(plan)
    ref_before = core.runner.ref_p
    # When the autopilot's estimator resets: the pose steps 5 m east, reset_counter goes up
    shifted = (0.0, 5.0, -1.5)

    def reset_odom(t: float) -> Odometry:
        return Odometry(t, shifted, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), reset_counter=1)

    res = drive(core, ap, 3.0, 3.5, odom_fn=reset_odom)
    # Then the plan keeps running, shifted with the estimate, and nothing is flown toward the old frame
    assert core.mode is ControlMode.ACTIVE
    assert math.isclose(core.runner.ref_p[1], ref_before[1] + 5.0, abs_tol=1e-9)
    assert all(abs(r.setpoint.a_ned_mps2[1]) < 0.05 for r in res)


def test_the_speed_governor_never_accelerates_past_the_speed_limit():
    core, _ap = hover_core([PlanStep("move", offset_ned_m=(10.0, 0.0, 0.0), speed_mps=1.0)])
    # Given the vehicle already faster than max_velocity toward its goal
    fast = odom(3.0, p=HOVER, v=(1.3, 0.0, 0.0))
    core.step(3.0, fast, vehicle(3.0, "OFFBOARD", True), True)
    for i in range(1, 40):
        t = 3.0 + 0.005 * i
        p = (1.3 * 0.005 * i, 0.0, -1.5)
        r = core.step(t, odom(t, p=p, v=(1.3, 0.0, 0.0)), vehicle(t, "OFFBOARD", True), True)
        # Then no setpoint accelerates it further along its velocity
        assert r.setpoint.a_ned_mps2[0] <= 1e-9


def test_velocity_setpoints_are_governed_too():
    core, _ap = hover_core(setpoint_kind=SetpointKind.VELOCITY)
    r = core.step(3.0, odom(3.0, p=(-30.0, 0.0, -1.5)), vehicle(3.0, "OFFBOARD", True), True)
    assert r.setpoint is not None
    assert math.dist(r.setpoint.v_ned_mps, (0.0, 0.0, 0.0)) <= LIMITS.max_velocity_mps + 1e-9


def test_a_diverging_controller_is_a_fault_that_holds():
    core, _ap = hover_core()
    # When the vehicle oscillates about its hold point with a growing amplitude
    res = []
    t = 3.0
    while t < 12.0 and core.mode is ControlMode.ACTIVE:
        amp = 0.05 * math.exp(0.6 * (t - 3.0))
        w = 2 * math.pi * 0.8
        p = (amp * math.sin(w * (t - 3.0)), 0.0, -1.5)
        v = (amp * w * math.cos(w * (t - 3.0)) + 0.6 * amp * math.sin(w * (t - 3.0)), 0.0, 0.0)
        res.append(core.step(t, odom(t, p=p, v=v), vehicle(t, "OFFBOARD", True), True))
        t += 0.005
    # Then the monitor holds, with a reason, before the speed passes twice the limit
    assert core.mode is ControlMode.HOLD and "diverg" in core.reason
    assert abs(v[0]) < 2 * LIMITS.max_velocity_mps
    # and the hold is left to the autopilot's own damping (zero velocity), not to the diverging loop
    r = core.step(t, odom(t, p=p, v=v), vehicle(t, "OFFBOARD", True), True)
    assert r.setpoint.kind is SetpointKind.VELOCITY and r.setpoint.v_ned_mps == (0.0, 0.0, 0.0)


def test_a_steady_hover_with_noise_is_not_divergence():
    core, _ap = hover_core()
    import random

    rng = random.Random(4)
    for i in range(20000):  # 100 s at 200 Hz
        t = 3.0 + 0.005 * i
        p = (rng.gauss(0, 0.03), rng.gauss(0, 0.03), -1.5 + rng.gauss(0, 0.03))
        v = (rng.gauss(0, 0.1), rng.gauss(0, 0.1), rng.gauss(0, 0.1))
        core.step(t, odom(t, p=p, v=v), vehicle(t, "OFFBOARD", True), True)
    assert core.mode is ControlMode.ACTIVE


def test_a_disarm_by_the_autopilot_leaves_active_and_is_not_undone():
    core, ap = hover_core()
    # When the autopilot disarms (a pilot's kill switch, a forced disarm from a ground station)
    ap.armed = False
    r = core.step(3.0, odom(3.0, p=HOVER), vehicle(3.0, "OFFBOARD", False), True)
    # Then the core leaves ACTIVE at once, with the reason
    assert core.mode is not ControlMode.ACTIVE and "disarm" in core.reason
    # and never asks to arm again by itself, nor streams setpoints to a disarmed vehicle
    res = [r, *drive(core, ap, 3.005, 8.0, odom_fn=lambda t: odom(t, p=GROUND))]
    assert not any(Request.ARM in x.requests for x in res)
    assert not ap.armed
    # until the operator engages
    drive(core, ap, 8.0, 10.0, commands={8.0: OperatorCommand(8.0, OperatorCommandKind.ENGAGE)})
    assert ap.armed


# --- the property: a hold point is always a pose the vehicle really had -----------------------

LOSS_HOLDS = ("odometry stale", "autopilot link lost")
EVENTS = st.lists(
    st.tuples(
        st.sampled_from(["fly", "stale", "link_loss", "engage", "hold"]),
        st.floats(0.05, 1.5),  # duration of the segment
        st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-4, -0.5)),  # where it flies to
    ),
    min_size=2,
    max_size=12,
)


@settings(max_examples=150, deadline=None)
@given(events=EVENTS)
def test_the_hold_point_is_always_a_pose_the_vehicle_had(events):
    core = ControlCore(cfg(), [PlanStep("hold", duration_s=2.0), PlanStep("move", offset_ned_m=(1.0, 0, 0))])
    ap = FakeAutopilot()
    p = GROUND
    seen: set[tuple[float, float, float]] = {p}
    t = 0.0
    loss_p = recovered_p = None  # the pose when the last loss began, the first one after it
    before: tuple = ()  # what the hold may still be until the core has noticed a new loss
    noticed_by = 0.0
    for kind, dur, goal in events:
        t_end = t + dur
        cmd = None
        if kind in ("stale", "link_loss"):
            before, noticed_by = (loss_p, recovered_p), t + cfg().odometry_timeout_s + 0.01
            loss_p, recovered_p = p, None
        elif kind == "engage":
            cmd = OperatorCommand(t, OperatorCommandKind.ENGAGE)
            loss_p = recovered_p = None
        elif kind == "hold":
            cmd = OperatorCommand(t, OperatorCommandKind.HOLD)
        while t < t_end:
            if kind == "fly":  # moves at 0.5 m/s toward goal: plausible motion
                d = math.dist(p, goal)
                s = min(1.0, 0.0025 / d) if d > 0 else 0.0
                p = tuple(p[i] + (goal[i] - p[i]) * s for i in range(3))
            o = None if kind == "stale" else odom(t, p=p)
            if o is not None:
                seen.add(p)
                if loss_p is not None and recovered_p is None and kind not in ("stale", "link_loss"):
                    recovered_p = p
            r = core.step(t, o, vehicle(t, ap.mode, ap.armed), kind != "link_loss", cmd)
            cmd = None
            ap.apply(r.requests)
            if r.setpoint is not None:
                assert within_limits(r.setpoint, LIMITS)
            if core.mode is ControlMode.HOLD:
                assert core.hold_p in seen, (core.hold_p, core.reason)
                if core.reason in LOSS_HOLDS and ap.mode == "OFFBOARD":
                    # after a loss the hold is the last pose before it, or the first one after it;
                    # never an older one (the engage point), never anywhere else (out of offboard
                    # the autopilot flies and the hold follows the vehicle: any pose it had)
                    allowed = (loss_p, recovered_p, *(before if t < noticed_by else ()))
                    assert core.hold_p in allowed, (core.hold_p, loss_p, recovered_p)
            t += 0.005


def test_a_hold_on_the_ground_stays_on_the_ground():
    # Given a hold at 1.5 m, then the autopilot lands the vehicle itself (its own failsafe)
    core, _ap = hover_core()
    core.step(
        3.0,
        odom(3.0, p=HOVER),
        vehicle(3.0, "OFFBOARD", True),
        True,
        OperatorCommand(3.0, OperatorCommandKind.HOLD),
    )
    t, z = 3.005, HOVER[2]
    while z < 0.0:
        z = min(0.0, z + 0.5 * 0.005)
        core.step(t, odom(t, p=(0.0, 0.0, z), v=(0.0, 0.0, 0.5)), vehicle(t, "AUTO.LAND", True), True)
        t += 0.005
    # When it is back in offboard while still on the ground (landed_state ON_GROUND)
    landed = VehicleStatus(t, Autopilot.PX4, True, "OFFBOARD", 0, 0, 4, landed_state=1)
    r = core.step(t, odom(t, p=(0.0, 0.0, 0.0)), landed, True)
    # Then the hold is where it stands: nothing lifts it back to the old hold point
    assert core.mode is ControlMode.HOLD
    assert core.hold_p == (0.0, 0.0, 0.0)
    assert r.setpoint.a_ned_mps2[2] >= -1e-9


def test_after_the_plan_lands_nothing_steers_the_vehicle_back_to_the_hover_point():
    # Given a plan that ends with a land, flown to 1.5 m (stiff gains: a 1.5 m error saturates)
    takeoff = PlanStep("takeoff", altitude_m=1.5, speed_mps=1.0)
    core = ControlCore(cfg(ref_accel_mps2=3.0, kp_pos=4.0), [takeoff, PlanStep("land")])
    ap = FakeAutopilot()  # grants arm and offboard; the land is taken below
    drive(core, ap, 0.0, 3.0, odom_fn=lambda t: odom(t, p=core.runner.ref_p if core.runner else GROUND))
    assert core.mode is ControlMode.DONE and core.reason == "plan finished with land"
    assert core.hold_p == HOVER
    # When the autopilot takes the land: it descends in its own mode, touches down, stays armed a
    # while on the ground (PX4 COM_DISARM_LAND, ArduCopter DISARM_DELAY), then disarms
    res, t, z = [], 3.0, HOVER[2]
    while t < 20.0:
        z = min(0.0, z + 0.5 * 0.005)
        v_z = 0.5 if z < 0.0 else 0.0
        landed_state = 1 if z >= 0.0 else 3  # MAV_LANDED_STATE ON_GROUND, LANDING
        armed = t < 15.0
        st = VehicleStatus(t, Autopilot.PX4, armed, "AUTO.LAND", 0, 0, 4, landed_state=landed_state)
        res.append((t, z, core.step(t, odom(t, p=(0.0, 0.0, z), v=(0.0, 0.0, v_z)), st, True)))
        t += 0.005
    # Then the autopilot's landing is not fought: no setpoint pulls the vehicle up to the old
    # hover point, on the way down or on the ground, and the limit gate has nothing to note
    assert not [(t, r.setpoint) for t, _, r in res if r.setpoint is not None]
    assert not [(t, r.note) for t, _, r in res if r.note]
    # and once disarmed the core is idle, saying why
    assert core.mode is ControlMode.IDLE and core.reason == "landed and disarmed"
