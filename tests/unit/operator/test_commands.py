"""commands.interpret: COMMAND_LONG ids and params -> OperatorCommand and MAV_RESULT."""

from __future__ import annotations

import enum
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightd.msgs import OperatorCommandKind
from flightd.operator.commands import (
    COMMAND_IDS,
    COMMANDS,
    FLIGHTD_CMD_ABORT,
    FLIGHTD_CMD_ENGAGE,
    FLIGHTD_CMD_MANUAL,
    FLIGHTD_CMD_RECORD,
    FLIGHTD_CMD_SELECT_TARGET,
    FLIGHTD_CMD_SET_STANDOFF,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    interpret,
)


class AllKinds(enum.StrEnum):
    """A bus that knows every kind this module produces (msgs grows these as consumers appear)."""

    ENGAGE = "engage"
    HOLD = "hold"
    SELECT_TARGET = "select_target"
    SET_STANDOFF = "set_standoff"
    MANUAL_DISTANCE = "manual_distance"
    RECORD = "record"


def test_ids_are_the_mavlink_user_block_and_one_after_it() -> None:
    assert sorted(COMMANDS) == list(range(31010, 31016))
    assert COMMAND_IDS["engage"] == FLIGHTD_CMD_ENGAGE == 31010
    assert len(set(COMMAND_IDS.values())) == len(COMMAND_IDS)


def test_engage_and_abort_map_to_the_control_loops_kinds() -> None:
    d = interpret(FLIGHTD_CMD_ENGAGE, [0.0] * 7, 12.5, source="mavlink:255")
    assert d.result == MAV_RESULT_ACCEPTED and d.accepted
    assert d.command is not None
    assert (d.command.kind, d.command.t_s, d.command.source) == (
        OperatorCommandKind.ENGAGE,
        12.5,
        "mavlink:255",
    )
    a = interpret(FLIGHTD_CMD_ABORT, [], 1.0)
    assert a.command is not None and a.command.kind is OperatorCommandKind.HOLD


@pytest.mark.parametrize(
    ("cmd_id", "params", "kind", "extra"),
    [
        (FLIGHTD_CMD_SELECT_TARGET, [3.0], "select_target", {"target_index": 3.0}),
        (FLIGHTD_CMD_SET_STANDOFF, [0.5], "set_standoff", {"standoff_m": 0.5}),
        (FLIGHTD_CMD_MANUAL, [1.0, -0.05], "manual_distance", {"manual": 1.0, "distance_rate_mps": -0.05}),
        (FLIGHTD_CMD_MANUAL, [0.0, 0.3], "manual_distance", {"manual": 0.0, "distance_rate_mps": 0.0}),
        (FLIGHTD_CMD_RECORD, [1.0], "record", {"record": 1.0}),
        (FLIGHTD_CMD_RECORD, [0.0], "record", {"record": 0.0}),
    ],
)
def test_parameterised_commands_carry_their_values(
    cmd_id: int, params: list[float], kind: str, extra: dict[str, float]
) -> None:
    d = interpret(cmd_id, params, 0.0, kinds=AllKinds)
    assert d.result == MAV_RESULT_ACCEPTED, d.text
    assert d.command is not None
    assert d.command.kind == kind
    assert d.command.extra == extra


def test_a_kind_the_bus_does_not_define_is_unsupported_with_a_reason() -> None:
    # The shipped msgs.OperatorCommandKind has no select_target yet: nobody would act on it.
    d = interpret(FLIGHTD_CMD_SELECT_TARGET, [1.0], 0.0)
    if "select_target" in {k.value for k in OperatorCommandKind}:
        assert d.result == MAV_RESULT_ACCEPTED
    else:
        assert d.result == MAV_RESULT_UNSUPPORTED
        assert "not available" in d.text and d.command is None


@pytest.mark.parametrize(
    ("cmd_id", "params", "why"),
    [
        (FLIGHTD_CMD_SELECT_TARGET, [-1.0], "target index"),
        (FLIGHTD_CMD_SELECT_TARGET, [1.5], "target index"),
        (FLIGHTD_CMD_SELECT_TARGET, [math.nan], "target index"),
        (FLIGHTD_CMD_SET_STANDOFF, [0.0], "standoff"),
        (FLIGHTD_CMD_SET_STANDOFF, [50.0], "standoff"),
        (FLIGHTD_CMD_SET_STANDOFF, [math.inf], "standoff"),
        (FLIGHTD_CMD_MANUAL, [2.0, 0.0], "param1"),
        (FLIGHTD_CMD_MANUAL, [1.0, 5.0], "distance rate"),
        (FLIGHTD_CMD_RECORD, [0.5], "param1"),
    ],
)
def test_bad_parameters_are_denied_with_a_reason(cmd_id: int, params: list[float], why: str) -> None:
    d = interpret(cmd_id, params, 0.0, kinds=AllKinds)
    assert d.result == MAV_RESULT_DENIED
    assert d.command is None
    assert why in d.text


@given(st.integers(min_value=0, max_value=65535).filter(lambda c: c not in COMMANDS))
def test_every_other_command_is_unsupported(cmd_id: int) -> None:
    d = interpret(cmd_id, [0.0] * 7, 0.0, kinds=AllKinds)
    assert d.result == MAV_RESULT_UNSUPPORTED
    assert d.command is None
    assert str(cmd_id) in d.text


def test_a_locally_handled_command_is_accepted_without_a_queued_command() -> None:
    d = interpret(FLIGHTD_CMD_RECORD, [1.0], 0.0, local={"record"})
    assert (d.result, d.command, d.name, d.extra) == (MAV_RESULT_ACCEPTED, None, "record", {"record": 1.0})
    bad = interpret(FLIGHTD_CMD_RECORD, [3.0], 0.0, local={"record"})
    assert bad.result == MAV_RESULT_DENIED  # parameters are checked before any handler runs
