"""Mission recovery: a transient fault backs off to the standoff and retries from ACQUIRE, at most
max_retries times a run; then the mission gives up into land or hold. Operator abort stays final."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from flightd.mission import AbortReason, DistanceMode, MissionConfig, MissionOutput, MissionState
from flightd.schema import ConfigError, load
from flightd.tracking import TargetState

from .test_core import DT_S, K, Sim, cmd

S = MissionState
LOST = {"target_valid": False, "target_state": TargetState.RECENTLY_LOST}


def sim_near_the_wall(cfg: MissionConfig, wall_m: float = 0.4) -> Sim:
    """A run in APPROACH with the tip well inside the standoff."""
    sim = Sim(cfg)
    sim.tick(commands=(cmd(K.ENGAGE),))
    sim.run_until(S.APPROACH)
    while sim.wall_m > wall_m:
        sim.tick()
    return sim


def events(log: list[MissionOutput]) -> list[Any]:
    return [e for o in log for e in o.events]


def test_a_lost_target_backs_off_along_the_normal_then_retries_from_acquire() -> None:
    cfg = MissionConfig()
    sim = sim_near_the_wall(cfg)
    start = len(sim.log)
    # When: the target is lost for longer than the timeout, and comes back later
    sim.run_until(S.RECOVER, **LOST)
    sim.run_until(S.ACQUIRE, **LOST)
    out = sim.run_until(S.ALIGN)
    log = sim.log[start:]
    recovering = [o for o in log if o.state is S.RECOVER]
    # Then: RECOVER ramps the reference out to the standoff at the transfer speed at most, never
    # towards the wall, with the servo off (only the wall normal is flown)
    refs = [o.distance_ref_m for o in recovering]
    assert refs[-1] == pytest.approx(cfg.standoff_m)
    assert all(0.0 <= b - a <= cfg.transfer_speed_mps * DT_S + 1e-12 for a, b in itertools.pairwise(refs))
    assert all(o.weights.visual_servo == 0.0 and o.distance_mode is DistanceMode.BACK_OFF for o in recovering)
    assert all(o.abort_reason is None for o in recovering)
    # and the retry starts only once the tip is back at the standoff
    retry = next(e for e in events(log) if e.from_state is S.RECOVER)
    assert retry.to_state is S.ACQUIRE and retry.reason.startswith("retry 1/3 (attempt 2)")
    assert sim.log[sim.log.index(next(o for o in log if retry in o.events)) - 1].distance_ref_m >= (
        cfg.standoff_m - 1e-9
    )
    # and every event says which attempt it belongs to
    assert [(e.to_state, e.attempt) for e in events(log)] == [
        (S.RECOVER, 1),
        (S.ACQUIRE, 2),
        (S.ALIGN, 2),
    ]
    assert out.attempt == 2 and out.retries == 1


def test_a_retry_never_starts_while_odometry_is_stale() -> None:
    sim = sim_near_the_wall(MissionConfig())
    # When: odometry goes stale near the wall, and stays stale well past the back-off
    sim.tick(odometry_fresh=False)
    assert sim.core.state is S.RECOVER
    for _ in range(int(8.0 / DT_S)):
        out = sim.tick(odometry_fresh=False)
        # Then: it backs off and waits in RECOVER, saying for what
        assert out.state is S.RECOVER and not out.events
    assert out.distance_ref_m == pytest.approx(1.0) and "odometry stale" in out.waiting_for
    # When: odometry is back, it retries
    out = sim.tick()
    assert [(e.from_state, e.to_state) for e in out.events][:1] == [(S.RECOVER, S.ACQUIRE)]


def test_link_loss_and_limits_in_recover_abort_and_stay_aborted() -> None:
    for fault in ({"link_ok": False}, {"limits_ok": False}):
        sim = sim_near_the_wall(MissionConfig())
        sim.run_until(S.RECOVER, **LOST)
        out = sim.tick(**fault)
        assert out.state is S.ABORT and out.abort_reason in (AbortReason.LINK_LOST, AbortReason.LIMITS)
        for _ in range(int(5.0 / DT_S)):
            out = sim.tick()
        assert out.state is S.ABORT  # not a retry: an operator engage decides


@pytest.mark.parametrize("after", ["land", "hold"])
def test_after_the_last_retry_the_mission_backs_off_then_lands_or_holds(after: str) -> None:
    cfg = MissionConfig(max_retries=1, after_retries=after)
    sim = sim_near_the_wall(cfg)
    # When: the target is lost on every attempt
    out = sim.run_until(S.ABORT, timeout_s=120.0, **LOST)
    # Then: two attempts, one retry, and the give-up once backed off to the standoff
    assert out.abort_reason is AbortReason.RETRIES_EXHAUSTED and out.gave_up
    assert out.attempt == 2 and out.retries == 1
    assert sim.wall_m >= cfg.standoff_m - cfg.distance_tolerance_m
    assert out.land is (after == "land")
    assert ("landing" if after == "land" else "holding at the standoff") in out.reason
    assert all(not o.land for o in sim.log[:-1])  # no land asked before the give-up
    # and an operator engage starts a new run with its own attempts
    again = sim.tick(commands=(cmd(K.ENGAGE),))
    assert again.attempt == 1 and again.retries == 0 and not again.gave_up and not again.land


def test_no_retries_means_the_first_transient_fault_gives_up() -> None:
    sim = sim_near_the_wall(MissionConfig(max_retries=0))
    out = sim.run_until(S.ABORT, **LOST)
    assert out.abort_reason is AbortReason.RETRIES_EXHAUSTED and out.attempt == 1
    assert [e.to_state for e in events(sim.log)][-2:] == [S.RECOVER, S.ABORT]


def test_after_retries_must_be_land_or_hold() -> None:
    with pytest.raises(ConfigError, match=r"after_retries = 'crash' is not one of \['land', 'hold'\]"):
        load(MissionConfig, {"after_retries": "crash"}, path="mission")
    with pytest.raises(ConfigError, match=r"max_retries"):
        load(MissionConfig, {"max_retries": 1.5}, path="mission")


# --- properties: any sequence of faults and recoveries -----------------------------------------------------

_EPISODE = st.fixed_dictionaries(
    {
        "seconds": st.sampled_from([0.1, 0.5, 1.0, 2.0, 5.0]),
        "fault": st.sampled_from(["none", "none", "none", "target", "target", "odom", "link", "limits"]),
        "command": st.sampled_from([None, None, None, None, "engage", "abort"]),
    }
)
_FAULT_INPUTS: dict[str, dict[str, Any]] = {
    "none": {},
    "target": LOST,
    "odom": {"odometry_fresh": False},
    "link": {"link_ok": False},
    "limits": {"limits_ok": False},
}


@settings(max_examples=150, deadline=None)
@given(
    max_retries=st.integers(0, 3),
    after=st.sampled_from(["land", "hold"]),
    episodes=st.lists(_EPISODE, min_size=1, max_size=30),
)
def test_any_fault_sequence_keeps_retries_bounded_aborts_final_and_give_ups_land_or_hold(
    max_retries: int, after: str, episodes: list[dict[str, Any]]
) -> None:
    cfg = MissionConfig(
        max_retries=max_retries,
        after_retries=after,
        acquire_timeout_s=2.0,
        target_lost_timeout_s=0.2,
        recover_timeout_s=3.0,
        align_settle_s=0.2,
    )
    sim = Sim(cfg, wall_m=1.5, align_error_m=0.02)
    sim.target_from_s = 0.0
    sim.tick(commands=(cmd(K.ENGAGE),))
    operator_aborted = False
    retries_this_run = 0
    for ep in episodes:
        for i in range(max(1, round(ep["seconds"] / DT_S))):
            commands = ()
            if i == 0 and ep["command"] is not None:
                commands = (cmd(K.ENGAGE if ep["command"] == "engage" else K.ABORT, source="test"),)
            engaged = any(c.kind is K.ENGAGE for c in commands)
            out = sim.tick(commands=commands, **_FAULT_INPUTS[ep["fault"]])
            for e in out.events:
                if e.to_state is S.ACQUIRE and e.from_state is not S.RECOVER:
                    assert engaged  # a new run only by an engage ...
                    operator_aborted, retries_this_run = False, 0
                if e.from_state is S.RECOVER and e.to_state is S.ACQUIRE:
                    assert not operator_aborted  # ... never a retry after an operator abort
                    retries_this_run += 1
                    event("retried")
                if e.to_state is S.ABORT and e.reason.startswith("operator"):
                    operator_aborted = True
                if e.to_state is S.ABORT and e.reason.startswith(AbortReason.RETRIES_EXHAUSTED.value):
                    assert e.from_state is S.RECOVER  # gave up backed off (or timed out there)
                    event("gave up")
                assert 0 <= e.attempt <= 1 + max_retries
            # Then: at most max_retries retries a run, counted as the output says
            assert retries_this_run <= max_retries
            assert out.retries == retries_this_run and out.attempt == 1 + retries_this_run
            # an operator abort holds until the next engage
            if operator_aborted:
                assert out.state is S.ABORT and out.abort_reason is AbortReason.OPERATOR
            # a give-up ends in ABORT, landing or holding per the profile, and only a give-up lands
            if out.gave_up and out.state is S.ABORT:
                assert out.abort_reason is AbortReason.RETRIES_EXHAUSTED
                assert out.land is (after == "land")
            else:
                assert not out.land
            assert (out.abort_reason is not None) == (out.state is S.ABORT)


def test_recover_has_a_wall_distance_bound_to_give_up_on() -> None:
    # Without a wall distance the back-off cannot be confirmed: after recover_timeout_s it gives up.
    cfg = MissionConfig(recover_timeout_s=2.0)
    sim = sim_near_the_wall(cfg)
    sim.run_until(S.RECOVER, **LOST)
    t0 = sim.t_s
    out = sim.run_until(S.ABORT, wall_distance_m=math.nan)
    assert out.abort_reason is AbortReason.RETRIES_EXHAUSTED
    assert out.t_s - t0 >= cfg.recover_timeout_s - DT_S
    assert out.land  # default after_retries: land


def test_an_interrupt_by_the_control_loop_is_reported_with_the_next_step() -> None:
    # Given a run in APPROACH, interrupted between two steps (the control loop held on stale odometry)
    sim = sim_near_the_wall(MissionConfig())
    sim.core.interrupt(sim.t_s, "odometry stale")
    assert sim.core.state is S.RECOVER
    # Then the next step's output carries the transition, once, with its attempt
    first, second = sim.tick(), sim.tick()
    assert [(e.from_state, e.to_state, e.attempt) for e in first.events] == [(S.APPROACH, S.RECOVER, 1)]
    assert first.events[0].reason.startswith("odometry_stale: odometry stale; backing off")
    assert not second.events
    # and an interrupt while recovering changes nothing
    sim.core.interrupt(sim.t_s, "odometry stale")
    assert sim.core.state is S.RECOVER and not sim.tick().events
