"""The mission core (pure): the task state machine of the peg-insertion mission, one `step()` per
control tick. It decides *which* policies run, with which weights and which distance reference;
the control loop computes and mixes them. No clock, no asyncio, no bus: every time is `t_s` of
the inputs, so a recorded flight replays to the same transitions.

States (DESIGN.md "Mission state machine", thesis 4.3 and the task state machine of its outlook):

  IDLE ───── the mission commands nothing
    │ operator engage
    ▼
  ACQUIRE ── hover still while the tracker confirms a target; with none after acquire_min_s,
    │         search: sweep the heading +-search_yaw_max_deg about the run's start heading
    │ target found, wall within max_distance_m (the reason says which and why)
    ▼
  ALIGN ──── visual servo on; the distance reference ramps to the standoff
    │ aligned within align_tolerance_m for align_settle_s, at the standoff
    ▼
  APPROACH ◄───────────┐  reference decreases at approach_speed_mps, only while aligned
    │ contact          │
    ▼                  │ contact lost for contact_lost_timeout_s (retry)
  CONTACT ─────────────┤  zero-force contact hold
    │ contact held for contact_confirm_s
    ▼                  │
  HOLD ────────────────┘  zero-force contact hold for hold_duration_s (>= 10 s)
    │ held for hold_duration_s
    ▼
  RETREAT ── reference ramps out to standoff_m + retreat_distance_m at transfer_speed_mps
    │ measured distance there
    ▼
  DONE ───── hover; operator engage → ACQUIRE (another run)

  ACQUIRE..HOLD ──► RECOVER   a transient fault (retried; thesis: the 0.8 cm hole took retries):
                        target lost for target_lost_timeout_s (ALIGN, APPROACH, CONTACT, and HOLD
                        unless the tip is seated), acquire_timeout_s without a target (ACQUIRE),
                        stale odometry
  RECOVER ── backed off to the standoff, every health flag good, a retry left ──► ACQUIRE
  RECOVER ── no retry left (max_retries used), or not backed off within recover_timeout_s (the
             measured wall distance confirms the back-off) ──► ABORT (gave up)

  any state ──► ABORT   operator abort: from every state (never retried);
                        link lost, limits exceeded: from every state but IDLE;
                        any fault in RETREAT or DONE (the insertion is over: nothing to retry)
  ABORT ── operator engage (all health flags good) ──► ACQUIRE

RECOVER backs the reference off along the wall normal to at least the standoff, at
transfer_speed_mps, with the visual servo off (the mission controller's hover brings the vehicle
back parallel to the wall to where the run started looking, its view of the target, and the
retry keeps the tracker's lock on the same target); it waits there while odometry is stale (a retry
never starts on stale odometry), then starts attempt k + 1 in ACQUIRE. Every run (an operator
engage) has at most 1 + max_retries attempts; every event carries its attempt number. After
the last one the mission gives up into ABORT (abort reason retries_exhausted), backed off, and
either asks the control loop to land (`after_retries: land`, `MissionOutput.land`) or hovers
there (`hold`) until an operator engage.

ABORT backs the distance reference off to at least the standoff distance (never towards the
wall) and hovers; only an operator ENGAGE leaves it, to ACQUIRE. Every transition is in
`TRANSITIONS` and is reported as a `MissionEvent` with its reason.

In flightd the control loop holds on a link or odometry loss itself (DESIGN.md: after such a loss
nothing moves until an operator engages) and aborts the mission with an operator-like ABORT, so
there stale odometry is final too; the retry on `odometry_fresh` = False serves a caller whose
odometry gap is shorter than that hold.

Distance axis. `wall_distance_m` is the end-effector tip's distance to the wall along the wall
normal (the thesis outlook: control the end-effector frame, not the body). The reference always
lies in [contact_distance_m, max_distance_m]. An operator may fly the distance axis by hand
(`MANUAL_DISTANCE_ON`, as in the thesis experiments): in ALIGN, APPROACH, CONTACT and HOLD the
operator's rate, clamped to ±manual_rate_limit_mps, integrates the reference instead of the
automatic policy, within [contact_distance_m, standoff_m + manual_margin_m]. RETREAT, RECOVER and
ABORT stay automatic: the back-off must not depend on the operator's stick, whose link may be what failed.
Leaving manual mode resumes the automatic policy from the current reference.

Inputs: `MissionInputs` (time, target estimate summary, wall distance, alignment error, health
flags, contact flag, operator stick rate and commands). Output: `MissionOutput` (state, reason,
policy weights, distance mode, reference and its rate, state-change events, refused commands).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from flightd.schema import ConfigError, check_fields, param
from flightd.tracking.core import TargetState

# --- states, reasons, commands -----------------------------------------------------------------------


class MissionState(enum.StrEnum):
    IDLE = "idle"  # the mission commands nothing; the control core flies its own plan / hold
    ACQUIRE = "acquire"  # hover still while the tracker collects detections (KDE initialisation)
    ALIGN = "align"  # visual servoing at the standoff distance
    APPROACH = "approach"  # slow decrease of the distance reference, only while aligned
    CONTACT = "contact"  # the tip touches; zero-force contact hold while contact confirms
    HOLD = "hold"  # contact held for hold_duration_s (thesis: > 10 s)
    RETREAT = "retreat"  # back off to standoff + retreat_distance_m
    DONE = "done"  # hover at the retreat distance
    ABORT = "abort"  # back off to the standoff distance and hover; operator engage restarts
    # last: the operator link's telemetry sends states by their index here
    RECOVER = "recover"  # a transient fault: back off to the standoff, then retry from ACQUIRE


class AbortReason(enum.StrEnum):
    TARGET_LOST = "target_lost"
    LINK_LOST = "link_lost"
    ODOMETRY_STALE = "odometry_stale"
    LIMITS = "limits_exceeded"
    OPERATOR = "operator"
    ACQUIRE_TIMEOUT = "acquire_timeout"
    RETRIES_EXHAUSTED = "retries_exhausted"  # the last retry failed too: gave up


# Faults that a retry may cure (the target comes back into view, odometry resumes); the others
# (operator, link, limits) end the run.
RETRYABLE = frozenset({AbortReason.TARGET_LOST, AbortReason.ACQUIRE_TIMEOUT, AbortReason.ODOMETRY_STALE})
AFTER_RETRIES = ("land", "hold")


S = MissionState

# Every allowed (from, to) pair. The core only changes state through `_go`, which checks it.
TRANSITIONS: frozenset[tuple[MissionState, MissionState]] = frozenset(
    {
        (S.IDLE, S.ACQUIRE),
        (S.ACQUIRE, S.ALIGN),
        (S.ALIGN, S.APPROACH),
        (S.APPROACH, S.CONTACT),
        (S.CONTACT, S.HOLD),
        (S.CONTACT, S.APPROACH),  # contact lost before it confirmed: keep approaching
        (S.HOLD, S.APPROACH),  # contact lost while holding: retry (thesis: multiple attempts)
        (S.HOLD, S.RETREAT),
        (S.RETREAT, S.DONE),
        (S.DONE, S.ACQUIRE),  # engage again: another run
        (S.ABORT, S.ACQUIRE),
        (S.RECOVER, S.ACQUIRE),  # the retry
    }
    | {(s, S.RECOVER) for s in (S.ACQUIRE, S.ALIGN, S.APPROACH, S.CONTACT, S.HOLD)}
    | {(s, S.ABORT) for s in MissionState if s is not S.ABORT}
)

# Health flags are watched wherever the mission commands something: everywhere but IDLE (the link
# may not be up yet at boot, and nothing is commanded) and ABORT (already safe).
MONITORED_STATES = frozenset(s for s in MissionState if s not in (S.IDLE, S.ABORT))
# An attempt at the insertion: a transient fault here backs off and retries.
RETRY_STATES = frozenset({S.ACQUIRE, S.ALIGN, S.APPROACH, S.CONTACT, S.HOLD})
# The target is needed only where the visual servo steers on it; RETREAT and DONE back off along
# the wall normal and hover, which needs no target.
TARGET_STATES = frozenset({S.ALIGN, S.APPROACH, S.CONTACT, S.HOLD})
# Where the operator's stick may own the distance axis.
MANUAL_STATES = frozenset({S.ALIGN, S.APPROACH, S.CONTACT, S.HOLD})
# Where the operator may pick another target: the tip is at standoff or farther. Switching targets
# closer in would drag the tip across the wall.
SELECT_STATES = frozenset({S.IDLE, S.ACQUIRE, S.ALIGN, S.DONE, S.ABORT})


class MissionCommandKind(enum.StrEnum):
    ENGAGE = "engage"
    ABORT = "abort"
    SELECT_TARGET = "select_target"
    SET_STANDOFF = "set_standoff"
    MANUAL_DISTANCE_ON = "manual_distance_on"
    MANUAL_DISTANCE_OFF = "manual_distance_off"


@dataclass(frozen=True, slots=True)
class MissionCommand:
    """One operator command; every one is seen (the task queues them)."""

    kind: MissionCommandKind
    track_id: int = -1  # SELECT_TARGET
    standoff_m: float = math.nan  # SET_STANDOFF
    source: str = "operator"


class DistanceMode(enum.StrEnum):
    OFF = "off"  # distance policy inactive (weight 0)
    TO_STANDOFF = "to_standoff"  # ramp to and keep the standoff distance
    APPROACH = "approach"  # slowly decreasing reference
    CONTACT_HOLD = "contact_hold"  # zero-force contact: regulate contact force to zero at the wall
    BACK_OFF = "back_off"  # ramp away from the wall (RETREAT, ABORT)
    KEEP = "keep"  # keep the current reference (DONE)
    MANUAL = "manual"  # the operator's rate integrates the reference


@dataclass(frozen=True, slots=True)
class PolicyWeights:
    """Weight of each motion policy in the resolve, each in [0, 1]; 0 switches it off."""

    visual_servo: float
    normal_keeping: float
    distance: float
    damping: float


_W_OFF = PolicyWeights(0.0, 0.0, 0.0, 0.0)
_W_HOVER = PolicyWeights(0.0, 0.0, 0.0, 1.0)
_W_FULL = PolicyWeights(1.0, 1.0, 1.0, 1.0)
_W_BACK_OFF = PolicyWeights(0.0, 1.0, 1.0, 1.0)  # backing off along the normal needs the normal

POLICY_WEIGHTS: dict[MissionState, PolicyWeights] = {
    S.IDLE: _W_OFF,  # the control core owns the vehicle
    S.ACQUIRE: _W_HOVER,  # a still camera gives the KDE initialisation a tight cluster
    S.ALIGN: _W_FULL,
    S.APPROACH: _W_FULL,
    S.CONTACT: _W_FULL,  # the tracker still sees the target in contact (thesis 4.3)
    S.HOLD: _W_FULL,
    S.RETREAT: _W_FULL,  # the servo keeps the peg centred while it slides out of the hole
    S.DONE: _W_BACK_OFF,
    S.RECOVER: _W_BACK_OFF,  # along the wall normal only; the hover holds the rest
    S.ABORT: _W_BACK_OFF,  # no servo: a lost or wrong target may be why we abort
}


# --- configuration -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionConfig:
    """Mission state machine parameters (profile section `mission`)."""

    acquire_min_s: float = param(
        0.0, "s", 0.0, 60.0, "ACQUIRE hovers at least this long, so every target in view gets confirmed first"
    )
    acquire_timeout_s: float = param(
        20.0, "s", 1.0, 600.0, "ACQUIRE aborts when no confirmed target appears within this time"
    )
    search_yaw_max_deg: float = param(
        0.0,
        "deg",
        0.0,
        90.0,
        "ACQUIRE without a target after acquire_min_s sweeps the heading this far either side of "
        "where it started (the camera sees +-34 deg; 0: no search, hover only)",
    )
    search_yaw_rate_dps: float = param(
        6.0, "deg/s", 0.5, 60.0, "heading rate of that sweep (slow: the tracker confirms what it passes)"
    )
    target_lost_timeout_s: float = param(
        1.0,
        "s",
        0.05,
        10.0,
        "ALIGN..HOLD abort when the target estimate is unusable this long (short gaps only pause)",
    )
    align_tolerance_m: float = param(
        0.015,
        "m",
        0.001,
        0.5,
        "tip-to-target error parallel to the wall counted as aligned (thesis: 2-3 cm system precision)",
    )
    square_tolerance_deg: float = param(
        5.0,
        "deg",
        0.0,
        45.0,
        "APPROACH waits until the tip axis is within this angle of the wall normal: normal keeping "
        "squares the tip to an angled wall first (0: not checked)",
    )
    align_settle_s: float = param(
        1.0, "s", 0.0, 30.0, "aligned this long before APPROACH starts (thesis: oscillations settle first)"
    )
    approach_speed_mps: float = param(
        0.05, "m/s", 0.005, 0.5, "speed of the distance reference towards the wall in APPROACH"
    )
    approach_max_lead_m: float = param(
        0.10, "m", 0.01, 1.0, "APPROACH pauses while the reference leads the measured distance by more"
    )
    transfer_speed_mps: float = param(
        0.2,
        "m/s",
        0.01,
        1.0,
        "speed of the distance reference to the standoff (ALIGN) and away (RETREAT, ABORT)",
    )
    standoff_m: float = param(
        1.0, "m", 0.1, 5.0, "tip-to-wall distance kept while aligning and after an abort"
    )
    standoff_min_m: float = param(0.3, "m", 0.05, 5.0, "smallest standoff the operator may set")
    standoff_max_m: float = param(2.0, "m", 0.1, 8.0, "largest standoff the operator may set")
    contact_distance_m: float = param(
        0.02, "m", 0.0, 0.5, "tip-to-wall distance at which the compliant tip touches; lowest reference"
    )
    distance_tolerance_m: float = param(
        0.03,
        "m",
        0.001,
        0.5,
        "measured distance within this of a reference counts as arrived (and as contact)",
    )
    touch_tolerance_m: float = param(
        0.03,
        "m",
        0.0,
        0.5,
        "a tip within contact_distance_m + this counts as touching without the contact switch; "
        "with require_seated, as seated (peg in the hole)",
    )
    require_seated: bool = param(
        False,
        doc="CONTACT -> HOLD needs the tip seated by distance (in the hole), not only the contact "
        "switch (which also fires on the block face around the hole)",
    )
    final_approach_distance_m: float = param(
        0.0, "m", 0.0, 1.0, "below this tip-to-wall distance the final approach rules apply (0: off)"
    )
    final_approach_speed_mps: float = param(
        0.01, "m/s", 0.001, 0.5, "reference speed of the final approach (settle before insertion)"
    )
    final_align_tolerance_m: float = param(
        0.003, "m", 0.0005, 0.5, "alignment needed to move on during the final approach"
    )
    contact_confirm_s: float = param(0.5, "s", 0.0, 10.0, "contact held this long before HOLD starts")
    contact_lost_timeout_s: float = param(
        0.3,
        "s",
        0.0,
        10.0,
        "contact gone this long in CONTACT / HOLD goes back to APPROACH (compliant pin flicker)",
    )
    hold_duration_s: float = param(
        10.0, "s", 10.0, 3600.0, "contact held in HOLD before RETREAT (thesis 4.3: about 10 s, at least 10)"
    )
    retreat_distance_m: float = param(0.5, "m", 0.0, 3.0, "RETREAT ends this far beyond the standoff")
    manual_rate_limit_mps: float = param(
        0.1, "m/s", 0.005, 1.0, "largest operator rate of the distance reference in manual mode"
    )
    manual_margin_m: float = param(
        0.3, "m", 0.0, 2.0, "manual mode may move the reference this far beyond the standoff"
    )
    max_distance_m: float = param(
        3.5,
        "m",
        0.5,
        10.0,
        "farthest reference; ACQUIRE waits until the wall is this close (tracker: 20 cm at 3 m)",
    )
    max_retries: int = param(
        3,
        "attempts",
        0,
        20,
        "transient faults (target lost, acquire timeout, stale odometry) retried per run from "
        "ACQUIRE after backing off to the standoff; 0: the first one aborts",
    )
    after_retries: str = param(
        "land",
        doc="when the last retry fails too: land (after backing off) or hold at the standoff",
        choices=AFTER_RETRIES,
    )
    recover_timeout_s: float = param(
        20.0,
        "s",
        1.0,
        600.0,
        "RECOVER gives up when the tip is not back at the standoff with good health this long",
    )
    max_step_s: float = param(
        0.1,
        "s",
        0.001,
        1.0,
        "the reference integrates at most this much time per step, so a stall cannot jump it",
    )

    def validate(self) -> None:
        """Field ranges (as the profile loader checks them, for direct construction), then cross checks."""
        check_fields(self, "mission")
        if not self.standoff_min_m <= self.standoff_m <= self.standoff_max_m:
            raise ConfigError(
                f"mission.standoff_m must be in [standoff_min_m, standoff_max_m] = "
                f"[{self.standoff_min_m:g}, {self.standoff_max_m:g}] m, is {self.standoff_m!r}"
            )
        touching_m = self.contact_distance_m + self.distance_tolerance_m
        if touching_m >= self.standoff_min_m:
            raise ConfigError(
                f"mission.standoff_min_m must exceed contact_distance_m + distance_tolerance_m = "
                f"{touching_m:g} m (else the standoff counts as contact), is {self.standoff_min_m!r}"
            )
        farthest_m = self.standoff_max_m + max(self.retreat_distance_m, self.manual_margin_m)
        if farthest_m > self.max_distance_m:
            raise ConfigError(
                f"mission.max_distance_m must be at least standoff_max_m + max(retreat_distance_m, "
                f"manual_margin_m) = {farthest_m:g} m, is {self.max_distance_m!r}"
            )


# --- inputs and outputs ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MissionInputs:
    """One tick's view of the world. Health flags have no defaults: a caller must say each one."""

    t_s: float
    target_valid: bool  # TrackEstimate.valid of the selected target
    target_state: TargetState
    wall_distance_m: float  # tip to wall along the wall normal; NaN: unknown
    align_error_m: float  # |tip - target| parallel to the wall (image error mapped to metres); NaN: unknown
    link_ok: bool
    odometry_fresh: bool
    limits_ok: bool  # the control loop's limit gate and attitude / speed envelope
    contact: bool = False  # contact switch or force above threshold
    manual_rate_mps: float = 0.0  # operator stick on the distance axis, + away from the wall
    commands: tuple[MissionCommand, ...] = ()
    target_why: str = ""  # why the tracker follows the target it does (goes into the ALIGN reason)
    normal_error_deg: float = math.nan  # angle of the tip axis to the wall normal; NaN: unknown


@dataclass(frozen=True, slots=True)
class MissionEvent:
    """One state change, for the log and the operator."""

    t_s: float
    from_state: MissionState
    to_state: MissionState
    reason: str
    attempt: int = 0  # the run's attempt this event belongs to (1, 2, ...); 0 before any engage


@dataclass(frozen=True, slots=True)
class MissionOutput:
    """What the mission asks of the control loop this tick; every float is finite."""

    t_s: float
    state: MissionState
    reason: str  # why the mission is in `state` (the last transition's reason)
    waiting_for: str  # what the current state waits for before it moves on; "" when nothing
    abort_reason: AbortReason | None
    weights: PolicyWeights
    distance_mode: DistanceMode
    distance_ref_m: float  # tip-to-wall reference, always in [contact_distance_m, max_distance_m]
    distance_ref_rate_mps: float  # feed-forward rate of the reference, + away from the wall
    approach_paused: bool  # APPROACH holds its reference (misaligned, unknown distance, lead)
    manual_distance: bool  # the operator asked for the distance axis by hand
    standoff_m: float
    hold_elapsed_s: float  # time in HOLD so far (0 outside HOLD)
    select_track_id: int | None  # ask the tracker to select this track (this tick only)
    events: tuple[MissionEvent, ...]
    notes: tuple[str, ...]  # refused commands and why
    attempt: int = 0  # this run's attempt (1 + retries so far); 0 before any engage
    retries: int = 0  # retries started in this run (RECOVER -> ACQUIRE)
    gave_up: bool = False  # this run ended with retries_exhausted
    land: bool = False  # gave up with after_retries = land, backed off: the control loop lands
    search_yaw_rad: float = 0.0  # ACQUIRE's search: heading offset from where ACQUIRE started, + clockwise
    search_yaw_rate_radps: float = 0.0  # and its rate (feed-forward)

    @property
    def approach_speed_mps(self) -> float:
        """Speed of the reference towards the wall (>= 0)."""
        return max(0.0, -self.distance_ref_rate_mps)


# --- the core ------------------------------------------------------------------------------------------


class MissionCore:
    """The mission state machine. `step()` once per control tick; never raises for bad inputs."""

    def __init__(self, config: MissionConfig) -> None:
        config.validate()
        self.cfg = config
        self.state = S.IDLE
        self.reason = "waiting for engage"
        self.abort_reason: AbortReason | None = None
        self.standoff_m = config.standoff_m
        self.manual = False
        self.distance_ref_m = config.standoff_m
        self._last_t: float | None = None
        self._entered_t = 0.0
        self._unusable_since: float | None = None
        self._aligned_since: float | None = None
        self._contact_since: float | None = None
        self._no_contact_since: float | None = None
        self._events: list[MissionEvent] = []
        self._carried: list[MissionEvent] = []  # transitions made between steps (interrupt)
        self._notes: list[str] = []
        self.attempt = 0  # of the current run (set to 1 by an engage)
        self.retries = 0
        self.gave_up = False
        self._fault: tuple[AbortReason, str] | None = None  # what RECOVER recovers from

    # --- helpers --------------------------------------------------------------------------------------

    @property
    def ref_min_m(self) -> float:
        return self.cfg.contact_distance_m

    @property
    def ref_max_m(self) -> float:
        return self.cfg.max_distance_m

    def _go(self, t_s: float, to: MissionState, reason: str) -> None:
        if (self.state, to) not in TRANSITIONS:
            # A programming error, not bad data: the table and the code disagree.
            raise AssertionError(f"mission transition {self.state} -> {to} is not in TRANSITIONS")
        self._events.append(MissionEvent(t_s, self.state, to, reason, self.attempt))
        self.state, self.reason = to, reason
        self._entered_t = t_s
        self._aligned_since = None
        self._contact_since = None
        self._no_contact_since = None
        if to is not S.ABORT:
            self.abort_reason = None

    def _abort(self, t_s: float, why: AbortReason, detail: str) -> None:
        self._go(t_s, S.ABORT, f"{why.value}: {detail}")
        self.abort_reason = why

    def _fail(self, t_s: float, why: AbortReason, detail: str) -> None:
        """A fault: retryable ones during an attempt back off into RECOVER, the rest abort."""
        if why in RETRYABLE and self.state in RETRY_STATES:
            self._fault = (why, detail)
            left = self.cfg.max_retries - self.retries
            then = "then retrying" if left > 0 else "no retry left"
            self._go(t_s, S.RECOVER, f"{why.value}: {detail}; backing off ({then})")
        else:
            self._abort(t_s, why, detail)

    def interrupt(self, t_s: float, detail: str) -> None:
        """Odometry went stale under the control loop: an attempt backs off (RECOVER), a
        recovery keeps waiting; any other state aborts."""
        if self.state is S.RECOVER:
            return
        self._events = []
        if self.state in RETRY_STATES:
            self._fail(t_s, AbortReason.ODOMETRY_STALE, detail)
        else:
            self._abort(t_s, AbortReason.ODOMETRY_STALE, detail)
        self._carried.extend(self._events)  # reported with the next step's output

    def _start_run(self, t_s: float, reason: str) -> None:
        self.attempt, self.retries, self.gave_up, self._fault = 1, 0, False, None
        self._go(t_s, S.ACQUIRE, reason)

    def _health_fault(self, inp: MissionInputs) -> tuple[AbortReason, str] | None:
        if not inp.link_ok:
            return AbortReason.LINK_LOST, "autopilot link lost"
        if not inp.odometry_fresh:
            return AbortReason.ODOMETRY_STALE, "odometry stale"
        if not inp.limits_ok:
            return AbortReason.LIMITS, "control limits exceeded"
        return None

    @staticmethod
    def _usable(inp: MissionInputs) -> bool:
        return (
            inp.target_valid
            and inp.target_state is TargetState.FOUND
            and math.isfinite(inp.align_error_m)
            and math.isfinite(inp.wall_distance_m)
        )

    def _aligned(self, inp: MissionInputs) -> bool:
        return self._usable(inp) and abs(inp.align_error_m) <= self.cfg.align_tolerance_m

    def _near(self, inp: MissionInputs) -> bool:
        d = inp.wall_distance_m
        return math.isfinite(d) and d <= self.cfg.contact_distance_m + self.cfg.touch_tolerance_m

    def _touching(self, inp: MissionInputs) -> bool:
        return inp.contact or self._near(inp)

    def _seated(self, inp: MissionInputs) -> bool:
        return self._near(inp) if self.cfg.require_seated else self._touching(inp)

    def _final(self) -> bool:
        """In the final approach: the reference is at or below final_approach_distance_m."""
        return (
            self.distance_ref_m <= self.cfg.final_approach_distance_m
            and self.cfg.final_approach_distance_m > 0
        )

    def _clamp_ref(self, d_m: float) -> float:
        return min(self.ref_max_m, max(self.ref_min_m, d_m))

    # --- the step -------------------------------------------------------------------------------------

    def step(self, inp: MissionInputs) -> MissionOutput:
        """Advance the mission by one tick. Never raises for bad data: NaN means unknown."""
        t = inp.t_s if math.isfinite(inp.t_s) else (self._last_t or 0.0)
        # The reference integrates a clamped dt: a stalled loop or a clock step must not jump it.
        dt = 0.0 if self._last_t is None else max(0.0, min(self.cfg.max_step_s, t - self._last_t))
        self._last_t = t
        self._events, self._carried = self._carried, []
        self._notes = []
        select: int | None = None

        for cmd in inp.commands:
            chosen = self._on_command(t, cmd, inp)
            if chosen is not None:
                select = chosen  # the last accepted selection of the tick wins

        if self.state in MONITORED_STATES:
            fault = self._health_fault(inp)
            if fault is not None and not (self.state is S.RECOVER and fault[0] in RETRYABLE):
                self._fail(t, *fault)  # RECOVER waits out stale odometry; it needs no target

        usable = self._usable(inp)
        # Seated in HOLD, the hole holds the tip sideways and the camera may no longer see the hole
        # round it (the ONNX detector loses it there): a lost estimate is no reason to back off.
        seated_hold = self.state is S.HOLD and self._seated(inp)
        if usable or self.state not in TARGET_STATES or seated_hold:
            self._unusable_since = None
        elif self._unusable_since is None:
            self._unusable_since = t
        if (
            self.state in TARGET_STATES
            and self._unusable_since is not None
            and t - self._unusable_since >= self.cfg.target_lost_timeout_s
        ):
            self._fail(
                t, AbortReason.TARGET_LOST, f"no usable target estimate for {t - self._unusable_since:.2f} s"
            )

        waiting, mode, rate, paused = self._progress(t, dt, inp)
        search, search_rate = self._search(t) if self.state is S.ACQUIRE else (0.0, 0.0)
        hold_elapsed = t - self._entered_t if self.state is S.HOLD else 0.0
        return MissionOutput(
            t_s=t,
            state=self.state,
            reason=self.reason,
            waiting_for=waiting,
            abort_reason=self.abort_reason,
            weights=POLICY_WEIGHTS[self.state],
            distance_mode=mode,
            distance_ref_m=self.distance_ref_m,
            distance_ref_rate_mps=rate,
            approach_paused=paused,
            manual_distance=self.manual,
            standoff_m=self.standoff_m,
            hold_elapsed_s=max(0.0, hold_elapsed),
            select_track_id=select,
            events=tuple(self._events),
            notes=tuple(self._notes),
            attempt=self.attempt,
            retries=self.retries,
            gave_up=self.gave_up,
            land=self.gave_up and self.state is S.ABORT and self.cfg.after_retries == "land",
            search_yaw_rad=search,
            search_yaw_rate_radps=search_rate,
        )

    def _search(self, t: float) -> tuple[float, float]:
        """ACQUIRE's sweep: a triangle wave of the heading offset, 0 -> +A -> -A -> +A ..., from
        acquire_min_s on (before that the view settles so what is in it gets confirmed first)."""
        c = self.cfg
        amp = math.radians(c.search_yaw_max_deg)
        rate = math.radians(c.search_yaw_rate_dps)
        tau = t - self._entered_t - c.acquire_min_s
        if amp <= 0.0 or tau <= 0.0:
            return 0.0, 0.0
        quarter = amp / rate  # 0 -> A takes a quarter period
        ph = (tau / quarter) % 4.0  # 0..1 up to +A, 1..3 down to -A, 3..4 back up to 0
        if ph < 1.0:
            return amp * ph, rate
        if ph < 3.0:
            return amp * (2.0 - ph), -rate
        return amp * (ph - 4.0), rate

    # --- commands -------------------------------------------------------------------------------------

    def _on_command(self, t: float, cmd: MissionCommand, inp: MissionInputs) -> int | None:
        k = MissionCommandKind
        if cmd.kind is k.ABORT:
            if self.state is not S.ABORT:
                self._abort(t, AbortReason.OPERATOR, f"operator abort ({cmd.source})")
        elif cmd.kind is k.ENGAGE:
            if self.state not in (S.IDLE, S.DONE, S.ABORT):
                self._notes.append(f"engage ignored: mission already running ({self.state})")
            elif (fault := self._health_fault(inp)) is not None:
                # Engaging into a known fault would only abort again on the same tick.
                self._notes.append(f"engage refused: {fault[1]}")
            else:
                self._start_run(t, f"operator engage ({cmd.source})")
        elif cmd.kind is k.SELECT_TARGET:
            if cmd.track_id < 0:
                self._notes.append(f"select target refused: track id must be >= 0, is {cmd.track_id}")
            elif self.state not in SELECT_STATES:
                self._notes.append(f"select target refused in {self.state}: the tip is inside the standoff")
            else:
                self._aligned_since = None  # a new target must be aligned on afresh
                return cmd.track_id
        elif cmd.kind is k.SET_STANDOFF:
            lo, hi = self.cfg.standoff_min_m, self.cfg.standoff_max_m
            if not (math.isfinite(cmd.standoff_m) and lo <= cmd.standoff_m <= hi):
                self._notes.append(
                    f"set standoff refused: must be in [{lo:g}, {hi:g}] m, is {cmd.standoff_m!r}"
                )
            else:
                self.standoff_m = cmd.standoff_m
        elif cmd.kind is k.MANUAL_DISTANCE_ON:
            self.manual = True
        elif cmd.kind is k.MANUAL_DISTANCE_OFF:
            self.manual = False
        return None

    # --- per-state progression ------------------------------------------------------------------------

    def _progress(self, t: float, dt: float, inp: MissionInputs) -> tuple[str, DistanceMode, float, bool]:
        """Run the current state's logic; returns (waiting_for, distance mode, reference rate, paused).

        After a transition the new state runs once more with dt = 0 (its reference does not move),
        so the output describes the state it reports. Bounded: one tick's inputs cannot drive the
        mission around a cycle (CONTACT <-> APPROACH need opposite contact inputs).
        """
        state = self.state
        result = self._progress_once(t, dt, inp)
        for _ in range(len(MissionState)):
            if self.state is state:
                break
            state = self.state
            result = self._progress_once(t, 0.0, inp)
        return result

    def _progress_once(
        self, t: float, dt: float, inp: MissionInputs
    ) -> tuple[str, DistanceMode, float, bool]:
        c = self.cfg
        d = inp.wall_distance_m
        st = self.state

        if st is S.IDLE:
            self._follow_measured(d)
            return "operator engage", DistanceMode.OFF, 0.0, False

        if st is S.ACQUIRE:
            self._follow_measured(d)
            if t - self._entered_t < c.acquire_min_s:
                return f"targets settling ({c.acquire_min_s:g} s)", DistanceMode.OFF, 0.0, False
            if self._usable(inp) and d <= c.max_distance_m:
                why = f" ({inp.target_why})" if inp.target_why else ""
                looked = t - self._entered_t - c.acquire_min_s
                after = f" after searching {looked:.1f} s" if c.search_yaw_max_deg > 0 and looked > 0 else ""
                self._go(t, S.ALIGN, f"target found at {d:.2f} m{after}{why}")
                self.distance_ref_m = self._clamp_ref(d)  # start the ramp where the tip is: no jump
                return "", DistanceMode.OFF, 0.0, False
            if t - self._entered_t >= c.acquire_timeout_s:
                self._fail(t, AbortReason.ACQUIRE_TIMEOUT, f"no target within {c.acquire_timeout_s:g} s")
                return "", DistanceMode.OFF, 0.0, False
            if self._usable(inp):
                return f"wall closer than {c.max_distance_m:g} m (is {d:.2f} m)", DistanceMode.OFF, 0.0, False
            if c.search_yaw_max_deg > 0:
                return "a confirmed target (searching)", DistanceMode.OFF, 0.0, False
            return "a confirmed target", DistanceMode.OFF, 0.0, False

        if st in MANUAL_STATES and self.manual:
            rate = self._manual(dt, inp)
            mode = DistanceMode.MANUAL
        elif st is S.ALIGN:
            rate = self._ramp_to(self.standoff_m, c.transfer_speed_mps, dt)
            mode = DistanceMode.TO_STANDOFF
        elif st is S.APPROACH:
            return self._approach(t, dt, inp)
        elif st in (S.CONTACT, S.HOLD):
            rate, mode = 0.0, DistanceMode.CONTACT_HOLD
        elif st is S.RETREAT:
            rate = self._ramp_to(self.standoff_m + c.retreat_distance_m, c.transfer_speed_mps, dt)
            mode = DistanceMode.BACK_OFF
        elif st in (S.ABORT, S.RECOVER):
            # Back off to at least the standoff, never towards the wall.
            rate = self._ramp_to(max(self.distance_ref_m, self.standoff_m), c.transfer_speed_mps, dt)
            mode = DistanceMode.BACK_OFF
        else:  # DONE
            rate, mode = 0.0, DistanceMode.KEEP

        waiting = ""
        if st is S.ALIGN:
            waiting = self._align_progress(t, inp)
        elif st is S.APPROACH:  # only in manual mode: the automatic branch returned above
            waiting = self._approach_progress(t, inp)
        elif st in (S.CONTACT, S.HOLD):
            waiting = self._contact_progress(t, inp)
        elif st is S.RETREAT:
            end_m = self.standoff_m + c.retreat_distance_m
            arrived = math.isfinite(d) and d >= end_m - c.distance_tolerance_m
            if self.distance_ref_m >= end_m and arrived:
                self._go(t, S.DONE, f"retreated to {d:.2f} m")
            else:
                waiting = f"wall distance {end_m:.2f} m (is {d:.2f} m)"
        elif st is S.RECOVER:
            waiting = self._recover_progress(t, inp)
        elif st is S.ABORT:
            waiting = "operator engage"
        elif st is S.DONE:
            waiting = "operator engage (another run)"
        return waiting, mode, rate, False

    def _recover_progress(self, t: float, inp: MissionInputs) -> str:
        """Backed off to the standoff with good health: retry, or give up when none is left."""
        c = self.cfg
        d = inp.wall_distance_m
        goal_m = self._clamp_ref(self.standoff_m)
        backed_off = (
            self.distance_ref_m >= goal_m and math.isfinite(d) and d >= goal_m - c.distance_tolerance_m
        )
        fault = self._health_fault(inp)
        why, detail = self._fault or (AbortReason.TARGET_LOST, "unknown")
        if backed_off and fault is None:
            if self.retries >= c.max_retries:
                self._give_up(t, f"backed off to {d:.2f} m; {why.value} ({detail})")
                return ""
            self.retries += 1
            self.attempt += 1
            self._go(
                t,
                S.ACQUIRE,
                f"retry {self.retries}/{c.max_retries} (attempt {self.attempt}) after {why.value}; "
                f"backed off to {d:.2f} m",
            )
            return ""
        if t - self._entered_t >= c.recover_timeout_s:
            self._give_up(t, f"not backed off with good health within {c.recover_timeout_s:g} s; {why.value}")
            return ""
        if fault is not None:
            return f"{fault[1]} to clear"
        return f"wall distance {goal_m:.2f} m (is {d:.2f} m)"

    def _give_up(self, t: float, detail: str) -> None:
        self.gave_up = True
        then = "landing" if self.cfg.after_retries == "land" else "holding at the standoff"
        self._abort(
            t, AbortReason.RETRIES_EXHAUSTED, f"gave up after {self.attempt} attempts, {detail}; {then}"
        )

    def _follow_measured(self, d_m: float) -> None:
        # Outside the mission the reference tracks the tip, so the first active state starts from it.
        if math.isfinite(d_m):
            self.distance_ref_m = self._clamp_ref(d_m)

    def _ramp_to(self, goal_m: float, speed_mps: float, dt: float) -> float:
        goal_m = self._clamp_ref(goal_m)
        step_m = speed_mps * dt
        err_m = goal_m - self.distance_ref_m
        if abs(err_m) <= step_m:
            self.distance_ref_m = goal_m
            return 0.0 if err_m == 0.0 else math.copysign(speed_mps, err_m)
        self.distance_ref_m += math.copysign(step_m, err_m)
        return math.copysign(speed_mps, err_m)

    def _manual(self, dt: float, inp: MissionInputs) -> float:
        c = self.cfg
        r = inp.manual_rate_mps if math.isfinite(inp.manual_rate_mps) else 0.0
        r = max(-c.manual_rate_limit_mps, min(c.manual_rate_limit_mps, r))
        if self.state is S.APPROACH and r < 0.0 and not self._aligned(inp):
            # The alignment gate holds for the operator too: a peg pushed off the hole hits the wall.
            r = 0.0
        ref = self.distance_ref_m
        new = ref + r * dt
        if r > 0.0:
            # Never clamp towards the wall: if the standoff was lowered below the reference, keep it.
            new = min(new, max(ref, self.standoff_m + c.manual_margin_m))
        else:
            new = max(new, c.contact_distance_m)
        self.distance_ref_m = self._clamp_ref(new)
        return r if self.distance_ref_m != ref else 0.0

    def _align_progress(self, t: float, inp: MissionInputs) -> str:
        c = self.cfg
        d = inp.wall_distance_m
        if not self._aligned(inp):
            self._aligned_since = None
            return f"alignment within {c.align_tolerance_m:g} m (is {inp.align_error_m:.3f} m)"
        if self._aligned_since is None:
            self._aligned_since = t
        if not self.manual:
            at_standoff = self.distance_ref_m == self._clamp_ref(self.standoff_m)
            if not (at_standoff and abs(d - self.standoff_m) <= c.distance_tolerance_m):
                return f"standoff {self.standoff_m:.2f} m (is {d:.2f} m)"
        if c.square_tolerance_deg > 0 and not abs(inp.normal_error_deg) <= c.square_tolerance_deg:
            self._aligned_since = t  # the settle time counts from squared and aligned
            return f"tip square to the wall within {c.square_tolerance_deg:g} deg (is {inp.normal_error_deg:.1f} deg)"
        if t - self._aligned_since < c.align_settle_s:
            return f"aligned for {c.align_settle_s:g} s"
        self._go(
            t, S.APPROACH, f"aligned within {c.align_tolerance_m:g} m for {t - self._aligned_since:.2f} s"
        )
        return ""

    def _approach(self, t: float, dt: float, inp: MissionInputs) -> tuple[str, DistanceMode, float, bool]:
        c = self.cfg
        d = inp.wall_distance_m
        pause = ""
        # The final approach starts once the reference has stopped at final_approach_distance_m and
        # the tip has caught up with it; from there on: slower, and tighter alignment to move.
        final_m = c.final_approach_distance_m
        final = self._final()
        tol = c.final_align_tolerance_m if final else c.align_tolerance_m
        speed = c.final_approach_speed_mps if final else c.approach_speed_mps
        lead = min(c.approach_max_lead_m, final_m) if final else c.approach_max_lead_m
        if not (self._usable(inp) and abs(inp.align_error_m) <= tol):
            pause = f"misaligned ({inp.align_error_m:.3f} m > {tol:g} m)"
        elif d - self.distance_ref_m > lead:
            pause = f"vehicle lags the reference by {d - self.distance_ref_m:.2f} m"
        elif not final and self.distance_ref_m <= final_m and d > final_m + c.distance_tolerance_m:
            pause = f"final approach from {final_m:g} m (tip at {d:.3f} m)"
        rate = 0.0
        if not pause:
            before = self.distance_ref_m
            floor = c.contact_distance_m if final else max(c.contact_distance_m, final_m)
            self.distance_ref_m = max(floor, before - speed * dt)
            rate = -speed if self.distance_ref_m < before else 0.0
        elif final and math.isfinite(d):
            # Close to the hole a paused reference must not keep drawing the tip in: freeze it at the tip.
            self.distance_ref_m = max(self.distance_ref_m, self._clamp_ref(min(d, final_m)))
        waiting = self._approach_progress(t, inp)
        return pause or waiting, DistanceMode.APPROACH, rate, bool(pause)

    def _approach_progress(self, t: float, inp: MissionInputs) -> str:
        if self._touching(inp):
            why = "contact switch" if inp.contact else f"wall distance {inp.wall_distance_m:.3f} m"
            self._go(t, S.CONTACT, f"contact ({why})")
            return "contact confirmation"
        return "contact"

    def _contact_progress(self, t: float, inp: MissionInputs) -> str:
        c = self.cfg
        if self.state is S.CONTACT and self._touching(inp) and not self._seated(inp):
            # On the block face beside the hole: keep servoing under the preload until it drops in.
            self._no_contact_since = None
            self._contact_since = None
            return "seated in the hole (touching, not seated)"
        if self._seated(inp) if self.state is S.HOLD else self._touching(inp):
            self._no_contact_since = None
            if self._contact_since is None:
                self._contact_since = t
        else:
            self._contact_since = None
            if self._no_contact_since is None:
                self._no_contact_since = t
            if t - self._no_contact_since >= c.contact_lost_timeout_s:
                held = t - self._entered_t
                self._go(t, S.APPROACH, f"contact lost in {self.state} after {held:.2f} s; approaching again")
                return "contact"
            return "contact (lost, waiting)"
        if self.state is S.CONTACT:
            if t - self._contact_since >= c.contact_confirm_s:
                self._go(t, S.HOLD, f"contact held for {t - self._contact_since:.2f} s")
                return f"hold for {c.hold_duration_s:g} s"
            return f"contact for {c.contact_confirm_s:g} s"
        held = t - self._entered_t
        if held >= c.hold_duration_s:
            self._go(t, S.RETREAT, f"contact held for {held:.2f} s")
            return "retreat"
        return f"hold for {c.hold_duration_s:g} s"
