"""`flightd params`: every profile key, and beside each live-tunable one the MAVLink parameter name
a ground station shows for it."""

from __future__ import annotations

import json

import pytest

from flightd.cli import main
from flightd.config import Profile
from flightd.operator.params import ParamTable


def test_the_table_names_the_mavlink_parameter_of_every_tunable_key(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["params"]) == 0
    lines = capsys.readouterr().out.splitlines()
    table = ParamTable(Profile())
    for info in table:
        row = next(line for line in lines if line.split()[0] == info.key)
        assert info.name in row.split(), row
    # A key that is not a parameter has none
    row = next(line for line in lines if line.split()[0] == "autopilot.url")
    assert not any(w in table.names() for w in row.split())


def test_json_rows_carry_the_parameter_name_or_null(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["params", "--json"]) == 0
    rows = {r["key"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["control.gains.kp_pos"]["param"] == "CTL_KP_POS"
    assert rows["control.limits.max_accel_mps2"]["param"] == "LIM_MAX_ACC"
    assert rows["autopilot.url"]["param"] is None
    assert {r["param"] for r in rows.values() if r["param"]} == set(ParamTable(Profile()).names())
