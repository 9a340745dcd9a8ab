"""Fixtures of the simulator's unit tests (helpers live in sim_helpers.py)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from flightd.sim.autopilot import Autopilot
from flightd.sim.scenario import Scenario, scenario_from_dict


@pytest.fixture
def make_ap() -> Callable[..., Autopilot]:
    def make(overrides: dict[str, Any] | None = None, seed: int = 7) -> Autopilot:
        scenario = scenario_from_dict(overrides or {}) if overrides else Scenario()
        return Autopilot(scenario, seed=seed)

    return make
