"""COMMAND_LONG -> OperatorCommand, with the MAV_RESULT to acknowledge (pure: no asyncio, no sockets).

flightd's operator commands use the MAVLink "user" command block (common.xml MAV_CMD_USER_1..5,
ids 31010..31014, meant for exactly this) and one more flightd-specific id right after it. They are
addressed to flightd's component (191, MAV_COMP_ID_ONBOARD_COMPUTER) on the operator link; unused
params are ignored.

    id     name                      param1                       param2
    31010  FLIGHTD_CMD_ENGAGE        -                            -
    31011  FLIGHTD_CMD_ABORT         -                            -
    31012  FLIGHTD_CMD_SELECT_TARGET target index N (integer >= 0) -
    31013  FLIGHTD_CMD_SET_STANDOFF  standoff distance, m (> 0)   -
    31014  FLIGHTD_CMD_MANUAL        1 = manual distance on, 0 off distance rate, m/s (on only)
    31015  FLIGHTD_CMD_RECORD        1 = start recording, 0 stop  -

Results: MAV_RESULT_ACCEPTED when the command is queued for the control loop (or run by a local
handler, as the recorder runs RECORD); MAV_RESULT_FAILED when a local handler failed; MAV_RESULT_DENIED
for a bad parameter (the text says which); MAV_RESULT_UNSUPPORTED for any other command id, and
for a known command whose OperatorCommandKind this build's msgs does not define (no task consumes
it yet). ENGAGE maps to OperatorCommandKind.ENGAGE and ABORT to HOLD (stop and hold here).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

from flightd.msgs import OperatorCommand, OperatorCommandKind

# MAV_RESULT values (common.xml)
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

RESULT_NAMES = {
    MAV_RESULT_ACCEPTED: "ACCEPTED",
    MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    MAV_RESULT_DENIED: "DENIED",
    MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    MAV_RESULT_FAILED: "FAILED",
}

FLIGHTD_CMD_ENGAGE = 31010  # MAV_CMD_USER_1
FLIGHTD_CMD_ABORT = 31011  # MAV_CMD_USER_2
FLIGHTD_CMD_SELECT_TARGET = 31012  # MAV_CMD_USER_3
FLIGHTD_CMD_SET_STANDOFF = 31013  # MAV_CMD_USER_4
FLIGHTD_CMD_MANUAL = 31014  # MAV_CMD_USER_5
FLIGHTD_CMD_RECORD = 31015  # flightd-specific, next to the user block

MAX_TARGET_INDEX = 255  # select: a larger index is a typo, not a target
MAX_STANDOFF_M = 10.0  # standoff: farther than this is not a manipulation distance
MAX_DISTANCE_RATE_MPS = 1.0  # manual: distance rate limit

# Kind values this module produces; those missing from msgs.OperatorCommandKind are UNSUPPORTED.
KIND_ENGAGE = "engage"
KIND_HOLD = "hold"
KIND_SELECT_TARGET = "select_target"
KIND_SET_STANDOFF = "set_standoff"
KIND_MANUAL_DISTANCE = "manual_distance"
KIND_RECORD = "record"


@dataclass(frozen=True, slots=True)
class CommandSpec:
    cmd_id: int
    name: str  # short operator word, as flightctl spells it
    kind: str  # OperatorCommandKind value


COMMANDS: dict[int, CommandSpec] = {
    s.cmd_id: s
    for s in (
        CommandSpec(FLIGHTD_CMD_ENGAGE, "engage", KIND_ENGAGE),
        CommandSpec(FLIGHTD_CMD_ABORT, "abort", KIND_HOLD),
        CommandSpec(FLIGHTD_CMD_SELECT_TARGET, "select", KIND_SELECT_TARGET),
        CommandSpec(FLIGHTD_CMD_SET_STANDOFF, "distance", KIND_SET_STANDOFF),
        CommandSpec(FLIGHTD_CMD_MANUAL, "manual", KIND_MANUAL_DISTANCE),
        CommandSpec(FLIGHTD_CMD_RECORD, "record", KIND_RECORD),
    )
}
COMMAND_IDS: dict[str, int] = {s.name: s.cmd_id for s in COMMANDS.values()}


@dataclass(frozen=True, slots=True)
class CommandDecision:
    """What to answer a COMMAND_LONG with, and the command to queue when it is accepted."""

    result: int  # MAV_RESULT
    text: str  # why, for STATUSTEXT and the operator; "" when accepted without remark
    command: OperatorCommand | None = None
    name: str = ""  # operator word of the command, "" when unknown
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED


def interpret(
    cmd_id: int,
    params: Sequence[float],
    t_s: float,
    *,
    source: str = "operator",
    kinds: type[enum.Enum] = OperatorCommandKind,
    local: Collection[str] = (),
) -> CommandDecision:
    """Map one COMMAND_LONG (id and its seven params) to a decision. Never raises.

    `kinds` is the enum the command's kind is looked up in (the bus's OperatorCommandKind).
    `local` names commands the caller runs itself (e.g. "record" by the recorder): those are
    ACCEPTED with their parameters in `extra` and no OperatorCommand.
    """
    spec = COMMANDS.get(int(cmd_id))
    if spec is None:
        return CommandDecision(MAV_RESULT_UNSUPPORTED, f"command {int(cmd_id)} unsupported")
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    extra, reason = _parameters(spec, p)
    if reason:
        return CommandDecision(MAV_RESULT_DENIED, f"{spec.name}: {reason}", name=spec.name)
    if spec.name in local:
        return CommandDecision(MAV_RESULT_ACCEPTED, "", None, spec.name, extra)
    try:
        kind = kinds(spec.kind)
    except ValueError:
        return CommandDecision(
            MAV_RESULT_UNSUPPORTED, f"{spec.name}: not available in this build", name=spec.name
        )
    cmd = OperatorCommand(t_s, kind, source=source, extra=extra)  # type: ignore[arg-type]
    return CommandDecision(MAV_RESULT_ACCEPTED, "", cmd, spec.name, extra)


def _parameters(spec: CommandSpec, p: list[float]) -> tuple[dict[str, float], str]:
    """The command's parameters by name, or a reason they are wrong."""
    if spec.cmd_id == FLIGHTD_CMD_SELECT_TARGET:
        n = p[0]
        if not math.isfinite(n) or not n.is_integer() or not 0 <= n <= MAX_TARGET_INDEX:
            return {}, f"target index {n:g} must be an integer in [0, {MAX_TARGET_INDEX}]"
        return {"target_index": n}, ""
    if spec.cmd_id == FLIGHTD_CMD_SET_STANDOFF:
        d = p[0]
        if not math.isfinite(d) or not 0.0 < d <= MAX_STANDOFF_M:
            return {}, f"standoff {d:g} m must be in (0, {MAX_STANDOFF_M:g}]"
        return {"standoff_m": d}, ""
    if spec.cmd_id == FLIGHTD_CMD_MANUAL:
        on, rate = p[0], p[1]
        if on not in (0.0, 1.0):
            return {}, f"param1 {on:g} must be 1 (on) or 0 (off)"
        if not math.isfinite(rate) or abs(rate) > MAX_DISTANCE_RATE_MPS:
            return {}, f"distance rate {rate:g} m/s must be within +-{MAX_DISTANCE_RATE_MPS:g}"
        return {"manual": on, "distance_rate_mps": rate if on else 0.0}, ""
    if spec.cmd_id == FLIGHTD_CMD_RECORD:
        on = p[0]
        if on not in (0.0, 1.0):
            return {}, f"param1 {on:g} must be 1 (start) or 0 (stop)"
        return {"record": on}, ""
    return {}, ""
