"""Policy gains are operator parameters and reach the running mission controller."""

from __future__ import annotations

import dataclasses

import pytest

from flightd.config import load_profile
from flightd.control.policies import PoliciesConfig, VisualServoConfig
from flightd.mission.controller import MissionControlConfig, MissionController
from flightd.mission.core import MissionConfig
from flightd.operator.params import ParamTable
from flightd.perception.extrinsics import RigExtrinsics
from flightd.schema import ConfigError

from ..control.test_core import LIMITS


def test_policy_gains_have_short_parameter_names_with_ranges() -> None:
    t = ParamTable(load_profile("profiles/sitl_mission.yaml"))
    for name in ("VS_KP", "VS_KD", "DK_KV", "INT_KI", "HOV_KP", "NK_WEIGHT"):
        info = t.info(name)
        assert info.key.startswith("control.policies.") and info.min is not None and len(name) <= 16
    assert t.get("VS_KP") == 10.0  # the profile's value


def test_retune_swaps_the_policies_and_a_bad_config_changes_nothing() -> None:
    m = MissionController(MissionConfig(), PoliciesConfig(), RigExtrinsics(), LIMITS)
    before = m.policies
    new = dataclasses.replace(PoliciesConfig(), visual_servo=VisualServoConfig(kp_1ps2=3.0))
    m.retune(new, MissionControlConfig())
    assert m.policies is not before and m.policies_cfg.visual_servo.kp_1ps2 == 3.0
    bad = dataclasses.replace(PoliciesConfig(), enabled=("visual_servo", "visual_servo"))
    with pytest.raises(ConfigError):
        m.retune(bad, MissionControlConfig())
    assert m.policies_cfg.visual_servo.kp_1ps2 == 3.0
