"""Plan runner: the reference ramps toward each goal and steps finish in order."""

from __future__ import annotations

import itertools
import math

from flightd.control.plan import TAKEOFF_HORIZONTAL_TOLERANCE_M, PlanRunner, PlanStep

ZERO = (0.0, 0.0, 0.0)


def run_until(runner: PlanRunner, t_end: float, dt: float = 0.005, follow: bool = True):
    t, p = 0.0, runner.ref_p
    refs = []
    while t < t_end:
        ref = runner.update(t, p, dt)
        refs.append((t, ref))
        if follow:
            p = ref.p_ned_m  # a perfect vehicle
        if ref.finished or ref.failed:
            break
        t += dt
    return refs


def test_takeoff_hold_move_land_sequence():
    # Given a plan from the ground
    steps = [
        PlanStep("takeoff", altitude_m=1.5, speed_mps=0.5),
        PlanStep("hold", duration_s=2.0),
        PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0), speed_mps=0.5),
        PlanStep("land"),
    ]
    runner = PlanRunner(steps, (0.0, 0.0, 0.0))
    # When a perfect vehicle follows it
    refs = run_until(runner, 30.0)
    t_end, last = refs[-1]
    # Then it ends asking to land, at 1 m north and 1.5 m up
    assert last.land and last.finished
    assert math.dist(last.p_ned_m, (1.0, 0.0, -1.5)) < 1e-9
    # and took the trapezoid's time: (1.5 m climb: 3.625 s) + 2 s hold + (1 m move: 2.625 s) at 0.8 m/s^2
    assert 8.1 < t_end < 8.4
    # and the reference never moved faster than the step speed
    for (ta, ra), (tb, rb) in itertools.pairwise(refs):
        assert math.dist(ra.p_ned_m, rb.p_ned_m) <= 0.5 * (tb - ta) + 1e-9


def test_step_times_out_when_vehicle_does_not_follow():
    runner = PlanRunner(
        [PlanStep("move", offset_ned_m=(5.0, 0.0, 0.0), speed_mps=1.0, timeout_s=8.0)], (0.0, 0.0, 0.0)
    )
    refs = run_until(runner, 20.0, follow=False)
    assert refs[-1][1].failed and "not reached" in refs[-1][1].failed


def test_shift_moves_reference_and_goal():
    runner = PlanRunner([PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0))], (0.0, 0.0, 0.0))
    runner.update(0.0, (0.0, 0.0, 0.0), 0.0)
    runner.shift((0.0, 2.0, 0.0))
    refs = run_until(runner, 10.0)
    assert math.dist(refs[-1][1].p_ned_m, (1.0, 2.0, 0.0)) < 1e-9


def test_reference_respects_speed_and_acceleration_and_arrives_at_rest():
    runner = PlanRunner(
        [PlanStep("move", offset_ned_m=(2.0, 1.0, -0.5), speed_mps=0.7)], (0.0, 0.0, 0.0), accel_mps2=0.5
    )
    refs = run_until(runner, 30.0, dt=0.01)
    speeds = [math.sqrt(sum(c * c for c in r.v_ned_mps)) for _, r in refs]
    assert max(speeds) <= 0.7 + 1e-9
    assert all(abs(b - a) <= 0.5 * 0.01 + 1e-9 for a, b in itertools.pairwise(speeds))
    assert refs[-1][1].finished and speeds[-2] < 0.05  # braked before the goal


def _hover_at(runner: PlanRunner, p_ned_m: tuple[float, float, float], t_end_s: float) -> list:
    """The plan's references while the vehicle hovers at p (it does not follow the reference)."""
    refs, t = [], 0.0
    while t < t_end_s:
        ref = runner.update(t, p_ned_m, 0.02)
        refs.append(ref)
        if ref.step_index > 0 or ref.failed:
            break
        t += 0.02
    return refs


def test_a_takeoff_in_wind_is_reached_at_its_altitude_though_blown_aside():
    # Given a takeoff to 1.5 m (tolerance 0.1 m) whose vehicle the wind holds 0.3 m off its goal
    runner = PlanRunner([PlanStep("takeoff", altitude_m=1.5, tolerance_m=0.1), PlanStep("hold", 5.0)], ZERO)
    # When it hovers at the step's altitude (within tolerance) but not over its start point
    refs = _hover_at(runner, (0.25, -0.17, -1.46), 70.0)
    # Then the takeoff is reached (the mission's position holding takes the residual), not failed
    assert not refs[-1].failed
    assert refs[-1].step_index == 1


def test_a_takeoff_is_not_reached_short_of_its_altitude_or_far_off_to_the_side():
    for p in ((0.0, 0.0, -1.3), (TAKEOFF_HORIZONTAL_TOLERANCE_M + 0.2, 0.0, -1.5)):
        runner = PlanRunner([PlanStep("takeoff", altitude_m=1.5, tolerance_m=0.1, timeout_s=20.0)], ZERO)
        refs = _hover_at(runner, p, 30.0)
        assert refs[-1].failed, p


def test_a_move_still_needs_the_vehicle_within_its_tolerance_in_3d():
    runner = PlanRunner([PlanStep("move", offset_ned_m=(1.0, 0.0, 0.0), timeout_s=20.0)], ZERO)
    refs = _hover_at(runner, (1.0, 0.25, 0.0), 30.0)
    assert refs[-1].failed
