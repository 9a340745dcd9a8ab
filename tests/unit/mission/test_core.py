"""Mission core: the nominal flight card, aborts from every state, the approach gate, manual
distance mode, operator commands, config checks, and property tests of the transition table."""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.mission import (
    POLICY_WEIGHTS,
    TRANSITIONS,
    AbortReason,
    DistanceMode,
    MissionCommand,
    MissionCommandKind,
    MissionConfig,
    MissionCore,
    MissionInputs,
    MissionOutput,
    MissionState,
)
from flightd.mission.core import MONITORED_STATES, RETRY_STATES, RETRYABLE, TARGET_STATES
from flightd.schema import ConfigError, load
from flightd.tracking import TargetState

S = MissionState
K = MissionCommandKind
DT_S = 0.02  # 50 Hz mission tick
CFG = MissionConfig()
NOMINAL = [S.IDLE, S.ACQUIRE, S.ALIGN, S.APPROACH, S.CONTACT, S.HOLD, S.RETREAT, S.DONE]


def cmd(kind: MissionCommandKind, **kw: Any) -> MissionCommand:
    return MissionCommand(kind, **kw)


class Sim:
    """A synthetic vehicle: the tip's wall distance follows the reference with a first-order lag,
    the alignment error decays while the visual servo is on, contact when the tip reaches the wall."""

    TAU_DISTANCE_S = 0.3
    TAU_ALIGN_S = 0.4

    def __init__(self, cfg: MissionConfig = CFG, wall_m: float = 2.5, align_error_m: float = 0.2) -> None:
        self.cfg = cfg
        self.core = MissionCore(cfg)
        self.t_s = 0.0
        self.wall_m = wall_m
        self.align_error_m = align_error_m
        self.square_deg = 0.0  # tip axis to wall normal (normal keeping has squared it)
        self.target_from_s = 0.5  # the tracker confirms the target after this long
        self.out: MissionOutput | None = None
        self.log: list[MissionOutput] = []

    def inputs(self, **override: Any) -> MissionInputs:
        found = self.t_s >= self.target_from_s
        base = MissionInputs(
            t_s=self.t_s,
            target_valid=found,
            target_state=TargetState.FOUND if found else TargetState.NEVER_SEEN,
            wall_distance_m=self.wall_m,
            align_error_m=self.align_error_m if found else math.nan,
            link_ok=True,
            odometry_fresh=True,
            limits_ok=True,
            contact=self.wall_m <= self.cfg.contact_distance_m + 0.005,
            normal_error_deg=self.square_deg,
        )
        return dataclasses.replace(base, **override)

    def tick(self, *, freeze_plant: bool = False, **override: Any) -> MissionOutput:
        out = self.core.step(self.inputs(**override))
        self.out = out
        self.log.append(out)
        if not freeze_plant:
            if out.weights.distance > 0.0:
                self.wall_m += (out.distance_ref_m - self.wall_m) * min(1.0, DT_S / self.TAU_DISTANCE_S)
            if out.weights.visual_servo > 0.0:
                self.align_error_m *= math.exp(-DT_S / self.TAU_ALIGN_S)
        self.t_s += DT_S
        return out

    def run_until(self, state: MissionState, timeout_s: float = 120.0, **override: Any) -> MissionOutput:
        end_s = self.t_s + timeout_s
        while self.t_s < end_s:
            out = self.tick(**override)
            if out.state is state:
                return out
        raise AssertionError(f"{state} not reached within {timeout_s} s; stuck in {self.core.state}")

    def drive_to(self, state: MissionState) -> MissionOutput:
        """Fly the nominal card up to the first tick in `state` (ABORT: operator abort in ALIGN)."""
        self.tick(commands=(cmd(K.ENGAGE),))
        if state is S.IDLE:
            self.core = MissionCore(self.cfg)
            return self.tick()
        if state is S.ABORT:
            self.run_until(S.ALIGN)
            return self.tick(commands=(cmd(K.ABORT),))
        if state is S.RECOVER:
            # lost well inside the standoff, so that the back-off takes seconds
            self.run_until(S.APPROACH)
            while self.wall_m > 0.5:
                self.tick()
            return self.run_until(S.RECOVER, target_valid=False, target_state=TargetState.RECENTLY_LOST)
        if state is S.ACQUIRE:
            assert self.out is not None
            return self.out
        return self.run_until(state)


def states_in_order(log: list[MissionOutput]) -> list[MissionState]:
    seq: list[MissionState] = []
    for out in log:
        if not seq or seq[-1] is not out.state:
            seq.append(out.state)
    return seq


# --- the flight card -------------------------------------------------------------------------------------


def test_flight_card_nominal_sequence_and_hold_duration() -> None:
    # Given: the vehicle 2.5 m from the wall, 20 cm off the target, the tracker confirming at 0.5 s
    sim = Sim()
    first = sim.tick()
    assert first.state is S.IDLE and first.weights == POLICY_WEIGHTS[S.IDLE]
    # When: the operator engages and the mission flies to DONE
    sim.tick(commands=(cmd(K.ENGAGE),))
    sim.run_until(S.DONE)
    # Then: the states come in the designed order, every event names a reason, and HOLD lasts
    # at least hold_duration_s (and not more than one tick longer)
    assert states_in_order(sim.log) == NOMINAL
    events = [e for out in sim.log for e in out.events]
    assert [(e.from_state, e.to_state) for e in events] == list(itertools.pairwise(NOMINAL))
    assert all(e.reason for e in events)
    t_hold = next(e.t_s for e in events if e.to_state is S.HOLD)
    t_retreat = next(e.t_s for e in events if e.to_state is S.RETREAT)
    assert CFG.hold_duration_s <= t_retreat - t_hold <= CFG.hold_duration_s + DT_S + 1e-9
    assert max(o.hold_elapsed_s for o in sim.log) >= CFG.hold_duration_s - DT_S
    # Then: the distance reference ramps to the standoff, approaches no faster than approach_speed,
    # holds during contact, and ends at standoff + retreat_distance
    approach = [o for o in sim.log if o.state is S.APPROACH]
    refs = [o.distance_ref_m for o in approach]
    assert all(b <= a for a, b in itertools.pairwise(refs))
    assert all(a - b <= CFG.approach_speed_mps * DT_S + 1e-12 for a, b in itertools.pairwise(refs))
    assert all(o.distance_mode is DistanceMode.APPROACH for o in approach)
    align = [o for o in sim.log if o.state is S.ALIGN]
    assert align[-1].distance_ref_m == pytest.approx(CFG.standoff_m)
    assert all(
        o.distance_mode is DistanceMode.CONTACT_HOLD for o in sim.log if o.state in (S.CONTACT, S.HOLD)
    )
    assert sim.log[-1].distance_ref_m == pytest.approx(CFG.standoff_m + CFG.retreat_distance_m)
    assert sim.log[-1].weights.visual_servo == 0.0


def test_approach_waits_until_normal_keeping_has_squared_the_tip_to_the_wall() -> None:
    # Given a vehicle aligned at the standoff whose tip is still 12 deg off an angled wall's normal
    sim = Sim()
    sim.square_deg = 12.0
    sim.tick(commands=(cmd(K.ENGAGE),))
    for _ in range(int(10.0 / DT_S)):
        sim.tick()
    # Then it does not approach, and says what it waits for
    assert sim.out is not None and sim.out.state is S.ALIGN
    assert "square to the wall" in sim.out.waiting_for and "12.0 deg" in sim.out.waiting_for
    # When normal keeping has squared it, the approach starts after the settle time, not before
    sim.square_deg = 2.0
    t_squared = sim.t_s
    out = sim.run_until(S.APPROACH)
    start = next(e for e in out.events if e.to_state is S.APPROACH)
    assert start.t_s >= t_squared + CFG.align_settle_s - 1e-9
    # and an unknown angle (no wall plane) never counts as square
    sim2 = Sim()
    sim2.square_deg = math.nan
    sim2.tick(commands=(cmd(K.ENGAGE),))
    for _ in range(int(10.0 / DT_S)):
        sim2.tick()
    assert sim2.out is not None and sim2.out.state is S.ALIGN


def test_engage_from_done_starts_another_run() -> None:
    sim = Sim()
    sim.drive_to(S.DONE)
    out = sim.tick(commands=(cmd(K.ENGAGE),))
    # the target is still confirmed, so ACQUIRE passes straight on to ALIGN within the tick
    assert [(e.from_state, e.to_state) for e in out.events] == [(S.DONE, S.ACQUIRE), (S.ACQUIRE, S.ALIGN)]
    assert out.state is S.ALIGN and out.distance_mode is DistanceMode.TO_STANDOFF


# --- aborts: every reason from every state ------------------------------------------------------------------

FAULTS: dict[AbortReason, dict[str, Any]] = {
    AbortReason.TARGET_LOST: {"target_valid": False, "target_state": TargetState.RECENTLY_LOST},
    AbortReason.LINK_LOST: {"link_ok": False},
    AbortReason.ODOMETRY_STALE: {"odometry_fresh": False},
    AbortReason.LIMITS: {"limits_ok": False},
    AbortReason.OPERATOR: {"commands": (cmd(K.ABORT, source="test"),)},
}


def faults_in(state: MissionState, reason: AbortReason) -> bool:
    """Whether `reason` ends what `state` does (into RECOVER or ABORT)."""
    if state is S.ABORT:
        return False
    if reason is AbortReason.OPERATOR:
        return True
    if reason is AbortReason.TARGET_LOST:
        # Seated in HOLD (and in CONTACT, which the synthetic tip confirms into HOLD within the
        # timeout) a lost estimate does not abort: the hole holds the tip.
        return state in TARGET_STATES - {S.CONTACT, S.HOLD}
    if state is S.RECOVER and reason in RETRYABLE:
        return False  # RECOVER waits stale odometry out
    return state in MONITORED_STATES


def fault_goes_to(state: MissionState, reason: AbortReason) -> MissionState:
    """A transient fault during an attempt backs off to retry; everything else aborts."""
    return S.RECOVER if reason in RETRYABLE and state in RETRY_STATES else S.ABORT


@pytest.mark.parametrize("reason", list(FAULTS))
@pytest.mark.parametrize("state", list(MissionState))
def test_abort_reason_from_state(state: MissionState, reason: AbortReason) -> None:
    # Given: the mission in `state`
    sim = Sim()
    sim.drive_to(state)
    assert sim.core.state is state
    before = sim.core.abort_reason
    ref_before_m = sim.core.distance_ref_m
    # When: the fault lasts beyond the target-lost timeout (the other faults act on the first tick)
    fault = FAULTS[reason]
    outs = [sim.tick(**fault)]
    steady = {k: v for k, v in fault.items() if k != "commands"}
    while sim.t_s < outs[0].t_s + CFG.target_lost_timeout_s + 0.1:
        outs.append(sim.tick(**steady))
    last = outs[-1]
    # Then: RECOVER or ABORT with the reason where the table says so, otherwise neither
    if faults_in(state, reason):
        to = fault_goes_to(state, reason)
        entered = [e for o in outs for e in o.events if e.to_state in (S.ABORT, S.RECOVER)]
        assert len(entered) == 1 and entered[0].to_state is to
        assert entered[0].reason.startswith(reason.value)
        if to is S.ABORT:
            assert last.state is S.ABORT and last.abort_reason is reason
        else:
            # backing off, or (from at or beyond the standoff) already retrying in ACQUIRE
            assert last.state in (S.RECOVER, S.ACQUIRE) and last.abort_reason is None
        if reason is AbortReason.TARGET_LOST:
            # the timeout runs a second: CONTACT may confirm into HOLD before the abort
            assert entered[0].from_state in TARGET_STATES
        else:
            assert entered[0].from_state is state
        # the back-off never moves the reference towards the wall and servos no target
        aborting = [o for o in outs if o.state is to]
        # (RECOVER from at or beyond the standoff retries within its first tick)
        assert aborting or to is S.RECOVER
        refs = [o.distance_ref_m for o in aborting]
        assert all(b >= a for a, b in itertools.pairwise(refs))
        assert all(r >= min(ref_before_m, CFG.standoff_m) - 1e-12 for r in refs)
        assert all(
            o.weights.visual_servo == 0.0 and o.distance_mode is DistanceMode.BACK_OFF for o in aborting
        )
    else:
        assert last.state is not S.ABORT or state is S.ABORT
        if state is S.ABORT:
            assert last.abort_reason is before  # the first cause stays on display
        assert not any(e.to_state in (S.ABORT, S.RECOVER) for o in outs for e in o.events)


def test_abort_backs_off_to_standoff_and_only_engage_restarts() -> None:
    # Given: an abort in APPROACH, well inside the standoff
    sim = Sim()
    sim.drive_to(S.APPROACH)
    sim.run_until(S.CONTACT)
    sim.tick(link_ok=False)
    assert sim.core.state is S.ABORT
    # When: time passes with every input healthy
    for _ in range(int(10.0 / DT_S)):
        out = sim.tick()
    # Then: the reference has backed off to the standoff and the mission still hovers in ABORT
    assert out.state is S.ABORT
    assert out.distance_ref_m == pytest.approx(CFG.standoff_m)
    assert out.distance_ref_rate_mps == 0.0
    # When: engage arrives while the link is still down, it is refused
    refused = sim.tick(link_ok=False, commands=(cmd(K.ENGAGE),))
    assert refused.state is S.ABORT and any("link" in n for n in refused.notes)
    # When: engage arrives with everything healthy, the mission restarts in ACQUIRE
    restarted = sim.tick(commands=(cmd(K.ENGAGE),))
    assert restarted.events[0].from_state is S.ABORT and restarted.events[0].to_state is S.ACQUIRE
    assert restarted.state is not S.ABORT and restarted.abort_reason is None


def test_acquire_timeout_is_retried_then_the_mission_gives_up() -> None:
    sim = Sim()
    sim.target_from_s = math.inf
    sim.tick(commands=(cmd(K.ENGAGE),))
    attempts = 1 + CFG.max_retries
    out = sim.run_until(S.ABORT, timeout_s=attempts * (CFG.acquire_timeout_s + 1.0))
    # Then: each attempt timed out in ACQUIRE, backed off (already at the wall distance it hovered
    # at) and retried; after the last one the mission gave up
    events = [e for o in sim.log for e in o.events]
    recover = [e for e in events if e.to_state is S.RECOVER]
    assert len(recover) == attempts
    assert all(e.reason.startswith(AbortReason.ACQUIRE_TIMEOUT.value) for e in recover)
    assert [e.attempt for e in recover] == list(range(1, attempts + 1))
    retried = [e for e in events if e.from_state is S.RECOVER and e.to_state is S.ACQUIRE]
    assert [e.attempt for e in retried] == list(range(2, attempts + 1))
    assert out.abort_reason is AbortReason.RETRIES_EXHAUSTED and out.gave_up
    assert out.t_s >= attempts * CFG.acquire_timeout_s
    assert out.attempt == attempts and out.retries == CFG.max_retries


def test_seated_hold_completes_without_a_target_estimate() -> None:
    # Given: the tip seated in HOLD
    sim = Sim()
    sim.drive_to(S.HOLD)
    # When: the detector loses the hole round the tip for the rest of the hold (ONNX at contact)
    out = sim.run_until(
        S.RETREAT,
        timeout_s=CFG.hold_duration_s + 5.0,
        target_valid=False,
        target_state=TargetState.RECENTLY_LOST,
    )
    # Then: the hold runs its full time and the mission retreats, never aborting
    assert out.state is S.RETREAT
    assert S.ABORT not in states_in_order(sim.log)


def test_unseated_hold_still_backs_off_when_the_target_is_lost() -> None:
    # Given: HOLD, then the tip leaves the wall (contact lost) while the estimate is gone too
    sim = Sim()
    sim.drive_to(S.HOLD)
    lost = {"target_valid": False, "target_state": TargetState.RECENTLY_LOST}
    out = sim.run_until(
        S.RECOVER, timeout_s=10.0, freeze_plant=True, wall_distance_m=0.5, contact=False, **lost
    )
    # Then: contact loss sends it back to APPROACH, where the lost target backs off to retry
    assert out.reason.startswith(AbortReason.TARGET_LOST.value)
    assert states_in_order(sim.log)[-3:] == [S.HOLD, S.APPROACH, S.RECOVER]


def test_short_target_gap_pauses_instead_of_aborting() -> None:
    sim = Sim()
    sim.drive_to(S.APPROACH)
    for _ in range(5):
        sim.tick()
    gap = [sim.tick(target_valid=False) for _ in range(int(0.5 * CFG.target_lost_timeout_s / DT_S))]
    assert all(o.state is S.APPROACH and o.approach_paused for o in gap)
    assert len({o.distance_ref_m for o in gap}) == 1
    assert not sim.tick().approach_paused


# --- the approach gate --------------------------------------------------------------------------------------


def test_approach_pauses_while_misaligned_and_resumes() -> None:
    # Given: APPROACH under way
    sim = Sim()
    sim.drive_to(S.APPROACH)
    moving = [sim.tick() for _ in range(10)]
    assert all(o.distance_ref_rate_mps == -CFG.approach_speed_mps for o in moving[1:])
    # When: the tip drifts 5 cm off the target for 2 s (longer than the target-lost timeout)
    paused = [sim.tick(align_error_m=0.05) for _ in range(int(2.0 / DT_S))]
    # Then: the reference stops, the state stays APPROACH, and the output says why
    assert all(o.state is S.APPROACH and o.approach_paused for o in paused)
    assert all(o.distance_ref_rate_mps == 0.0 and o.approach_speed_mps == 0.0 for o in paused)
    assert len({o.distance_ref_m for o in paused}) == 1
    assert "misaligned" in paused[-1].waiting_for
    # When: alignment comes back, the approach resumes from where it stopped
    resumed = sim.tick()
    assert not resumed.approach_paused
    assert resumed.distance_ref_m == pytest.approx(paused[-1].distance_ref_m - CFG.approach_speed_mps * DT_S)


def test_approach_pauses_while_the_vehicle_lags_the_reference() -> None:
    sim = Sim()
    sim.drive_to(S.APPROACH)
    stuck_m = sim.wall_m
    outs = [sim.tick(freeze_plant=True) for _ in range(int(4.0 / DT_S))]
    assert outs[-1].approach_paused and "lags" in outs[-1].waiting_for
    lead_m = stuck_m - outs[-1].distance_ref_m
    assert CFG.approach_max_lead_m < lead_m <= CFG.approach_max_lead_m + CFG.approach_speed_mps * DT_S + 1e-9


def test_align_waits_for_settle_time_at_standoff() -> None:
    sim = Sim(wall_m=CFG.standoff_m, align_error_m=0.0)
    sim.tick(commands=(cmd(K.ENGAGE),))
    out = sim.run_until(S.ALIGN)
    t_align = out.t_s
    out = sim.run_until(S.APPROACH)
    assert out.t_s - t_align >= CFG.align_settle_s


def test_contact_flicker_is_ridden_through_and_real_loss_retries() -> None:
    sim = Sim()
    sim.drive_to(S.HOLD)
    # a gap shorter than contact_lost_timeout_s keeps HOLD
    blips = [
        sim.tick(contact=False, wall_distance_m=0.2)
        for _ in range(int(0.5 * CFG.contact_lost_timeout_s / DT_S))
    ]
    assert all(o.state is S.HOLD for o in blips)
    # a longer one goes back to APPROACH (retry) and the next HOLD starts its timer afresh
    out = sim.run_until(S.APPROACH, timeout_s=1.0, contact=False, wall_distance_m=0.2)
    assert "contact lost" in out.reason
    out = sim.run_until(S.HOLD)
    assert out.hold_elapsed_s == 0.0


# --- manual distance mode ------------------------------------------------------------------------------------


def test_manual_rate_integrates_reference_within_bounds() -> None:
    # Given: APPROACH, the operator takes the distance axis
    sim = Sim()
    sim.drive_to(S.APPROACH)
    start = sim.tick(commands=(cmd(K.MANUAL_DISTANCE_ON),), manual_rate_mps=0.0)
    assert start.manual_distance and start.distance_mode is DistanceMode.MANUAL
    ref0 = start.distance_ref_m
    # When: the stick asks for 0.04 m/s towards the wall, the reference follows it, not the automatic speed
    out = sim.tick(manual_rate_mps=-0.04)
    assert out.distance_ref_m == pytest.approx(ref0 - 0.04 * DT_S)
    assert out.distance_ref_rate_mps == pytest.approx(-0.04)
    # When: the stick asks for more than the limit, the rate is clamped
    before = out.distance_ref_m
    out = sim.tick(manual_rate_mps=-5.0)
    assert out.distance_ref_m == pytest.approx(before - CFG.manual_rate_limit_mps * DT_S)
    # When: the stick pulls away for a long time, the reference stops at standoff + margin
    for _ in range(int(30.0 / DT_S)):
        out = sim.tick(manual_rate_mps=1.0)
    assert out.state is S.APPROACH
    assert out.distance_ref_m == pytest.approx(CFG.standoff_m + CFG.manual_margin_m)
    # When: misaligned, the stick cannot push towards the wall, but may pull back
    held = sim.tick(manual_rate_mps=-0.05, align_error_m=0.05)
    assert held.distance_ref_m == out.distance_ref_m
    back = sim.tick(manual_rate_mps=-0.05)
    assert back.distance_ref_m < held.distance_ref_m
    # When: manual mode ends, the automatic approach resumes from the current reference
    auto = sim.tick(commands=(cmd(K.MANUAL_DISTANCE_OFF),), manual_rate_mps=1.0)
    assert not auto.manual_distance and auto.distance_mode is DistanceMode.APPROACH
    assert auto.distance_ref_m == pytest.approx(back.distance_ref_m - CFG.approach_speed_mps * DT_S)


def test_manual_flight_reaches_contact_by_hand() -> None:
    # The thesis protocol: servo on, the operator slowly decreases the distance until contact.
    sim = Sim()
    sim.tick(commands=(cmd(K.ENGAGE), cmd(K.MANUAL_DISTANCE_ON)))
    sim.run_until(S.APPROACH, manual_rate_mps=0.0)
    out = sim.run_until(S.CONTACT, manual_rate_mps=-0.1)
    assert out.distance_mode is DistanceMode.MANUAL
    assert out.distance_ref_m >= CFG.contact_distance_m


def test_manual_is_ignored_in_abort_and_retreat() -> None:
    sim = Sim()
    sim.drive_to(S.RETREAT)
    out = sim.tick(commands=(cmd(K.MANUAL_DISTANCE_ON),), manual_rate_mps=-1.0)
    assert out.manual_distance and out.distance_mode is DistanceMode.BACK_OFF
    assert out.distance_ref_rate_mps > 0.0
    out = sim.tick(commands=(cmd(K.ABORT),), manual_rate_mps=-1.0)
    assert out.distance_mode is DistanceMode.BACK_OFF and out.distance_ref_rate_mps >= 0.0


# --- operator commands ----------------------------------------------------------------------------------------


def test_set_standoff_moves_the_align_target_and_refuses_out_of_range() -> None:
    sim = Sim()
    sim.drive_to(S.ALIGN)
    bad = sim.tick(commands=(cmd(K.SET_STANDOFF, standoff_m=CFG.standoff_max_m + 1.0),))
    assert bad.standoff_m == CFG.standoff_m and "refused" in bad.notes[0]
    nan = sim.tick(commands=(cmd(K.SET_STANDOFF, standoff_m=math.nan),))
    assert nan.standoff_m == CFG.standoff_m and nan.notes
    ok = sim.tick(commands=(cmd(K.SET_STANDOFF, standoff_m=1.5),))
    assert ok.standoff_m == 1.5 and not ok.notes
    for _ in range(int(10.0 / DT_S)):
        out = sim.tick()
        if out.state is not S.ALIGN:
            break
    assert out.distance_ref_m == pytest.approx(1.5)


def test_select_target_accepted_at_standoff_refused_closer() -> None:
    sim = Sim()
    sim.drive_to(S.ALIGN)
    out = sim.tick(commands=(cmd(K.SELECT_TARGET, track_id=3),))
    assert out.select_track_id == 3 and not out.notes
    assert sim.tick().select_track_id is None  # a one-tick request
    assert sim.tick(commands=(cmd(K.SELECT_TARGET, track_id=-1),)).notes
    sim.run_until(S.APPROACH)
    out = sim.tick(commands=(cmd(K.SELECT_TARGET, track_id=2),))
    assert out.select_track_id is None and "refused" in out.notes[0]


def test_engage_while_running_is_ignored_with_a_note() -> None:
    sim = Sim()
    sim.drive_to(S.ALIGN)
    out = sim.tick(commands=(cmd(K.ENGAGE),))
    assert out.state is S.ALIGN and not out.events and "ignored" in out.notes[0]


def test_health_faults_in_idle_do_not_latch_abort() -> None:
    # At boot the link may not be up yet: IDLE must not abort for it.
    core = MissionCore(CFG)
    out = core.step(Sim().inputs(link_ok=False, odometry_fresh=False, limits_ok=False))
    assert out.state is S.IDLE and not out.events


# --- configuration -----------------------------------------------------------------------------------------


def test_hold_duration_below_ten_seconds_is_rejected() -> None:
    with pytest.raises(ConfigError, match=r"mission\.hold_duration_s = 5 is outside \[10, 3600\]"):
        load(MissionConfig, {"hold_duration_s": 5}, path="mission")
    with pytest.raises(ConfigError, match=r"hold_duration_s must be in \[10, 3600\] s, is 9.0"):
        MissionCore(MissionConfig(hold_duration_s=9.0))


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"standoff_m": 2.5}, r"standoff_m must be in \[standoff_min_m, standoff_max_m\]"),
        (
            {"standoff_min_m": 0.05, "contact_distance_m": 0.02, "distance_tolerance_m": 0.03},
            "counts as contact",
        ),
        ({"max_distance_m": 2.2}, r"max_distance_m must be at least .* = 2.5 m"),
    ],
)
def test_inconsistent_config_is_rejected(override: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load(MissionConfig, override, path="mission")


def test_every_parameter_has_unit_range_and_reason() -> None:
    for f in dataclasses.fields(MissionConfig):
        assert f.metadata["doc"], f.name
        if f.type in (bool, "bool") or f.metadata["choices"]:  # switches and choices: no unit or range
            continue
        assert f.metadata["unit"], f.name
        assert f.metadata["min"] is not None and f.metadata["max"] is not None, f.name


# --- properties: any input sequence ------------------------------------------------------------------------

_COMMANDS = st.one_of(
    st.builds(cmd, st.sampled_from([K.ENGAGE, K.ABORT, K.MANUAL_DISTANCE_ON, K.MANUAL_DISTANCE_OFF])),
    st.builds(lambda i: cmd(K.SELECT_TARGET, track_id=i), st.integers(-2, 5)),
    st.builds(
        lambda d: cmd(K.SET_STANDOFF, standoff_m=d),
        st.one_of(st.floats(-1.0, 10.0), st.just(math.nan), st.just(math.inf)),
    ),
)
_ODD = st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 1e9])
_FAULTS = ["link", "odom", "limits"]
# Segments of constant inputs, weighted towards plausible ones, so that sequences reach the deep
# states (a 10 s HOLD needs many ticks) while junk, faults and commands still appear in every run.
_SEGMENT = st.fixed_dictionaries(
    {
        "ticks": st.integers(1, 60),
        "dt_s": st.sampled_from([0.02, 0.02, 0.1, 0.5, 0.5, 2.0, 0.0, -0.3, math.nan]),
        "target": st.sampled_from([TargetState.FOUND] * 6 + list(TargetState)),
        "valid": st.sampled_from([True] * 6 + [False]),
        # the tip's distance relative to the reference (a lagging vehicle), or junk
        "lag_m": st.one_of(st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(-0.2, 0.2), _ODD),
        "align_m": st.one_of(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01), st.floats(-0.05, 0.05), _ODD),
        "square_deg": st.one_of(st.floats(0.0, 3.0), st.floats(0.0, 3.0), st.floats(0.0, 40.0), _ODD),
        "healthy": st.sampled_from(["ok"] * 12 + _FAULTS),
        "contact": st.booleans(),
        "rate": st.one_of(st.just(0.0), st.floats(-2.0, 2.0), _ODD),
        "commands": st.one_of(st.just([]), st.just([]), st.lists(_COMMANDS, max_size=3)),
    }
)


def _inputs(t_s: float, ref_m: float, seg: dict[str, Any], first: bool) -> MissionInputs:
    lag = seg["lag_m"]
    return MissionInputs(
        t_s=t_s,
        target_valid=seg["valid"],
        target_state=seg["target"],
        wall_distance_m=ref_m + lag if abs(lag) <= 0.2 else lag,
        align_error_m=seg["align_m"],
        link_ok=seg["healthy"] != "link",
        odometry_fresh=seg["healthy"] != "odom",
        limits_ok=seg["healthy"] != "limits",
        contact=seg["contact"],
        manual_rate_mps=seg["rate"],
        normal_error_deg=seg["square_deg"],
        commands=tuple(seg["commands"]) if first else (),  # commands arrive once, at the segment start
    )


@settings(max_examples=300, deadline=None)
@given(engage=st.booleans(), segments=st.lists(_SEGMENT, min_size=1, max_size=25))
def test_any_input_sequence_keeps_transitions_and_reference_valid(
    engage: bool, segments: list[dict[str, Any]]
) -> None:
    core = MissionCore(CFG)
    if engage:
        segments = [{**segments[0], "commands": [cmd(K.ENGAGE)], "ticks": 1}, *segments]
    prev = core.state
    t_s = 0.0
    for seg in segments:
        for i in range(seg["ticks"]):
            t_s = t_s + seg["dt_s"] if math.isfinite(seg["dt_s"]) else math.nan
            inp = _inputs(t_s, core.distance_ref_m, seg, first=i == 0)
            out = core.step(inp)
            if not math.isfinite(t_s):
                t_s = out.t_s
            # every event is an allowed transition, and the events chain from the last state to this one
            chain = prev
            for e in out.events:
                assert (e.from_state, e.to_state) in TRANSITIONS
                assert e.from_state is chain and e.reason
                if e.from_state is S.ABORT:
                    assert any(c.kind is K.ENGAGE for c in inp.commands)
                chain = e.to_state
            assert chain is out.state
            # the reference stays in its bounds and every number is finite
            assert CFG.contact_distance_m <= out.distance_ref_m <= CFG.max_distance_m
            assert math.isfinite(out.distance_ref_rate_mps) and math.isfinite(out.hold_elapsed_s)
            assert abs(out.distance_ref_rate_mps) <= max(CFG.transfer_speed_mps, CFG.manual_rate_limit_mps)
            assert out.weights == POLICY_WEIGHTS[out.state]
            assert (out.abort_reason is not None) == (out.state is S.ABORT)
            assert CFG.standoff_min_m <= out.standoff_m <= CFG.standoff_max_m
            if out.state is S.HOLD:
                assert 0.0 <= out.hold_elapsed_s < CFG.hold_duration_s
            prev = out.state


def test_transition_table_reaches_every_state_and_abort_from_all() -> None:
    assert {to for _, to in TRANSITIONS} | {S.IDLE} == set(MissionState)
    assert all((s, S.ABORT) in TRANSITIONS for s in MissionState if s is not S.ABORT)
    assert {to for frm, to in TRANSITIONS if frm is S.ABORT} == {S.ACQUIRE}
