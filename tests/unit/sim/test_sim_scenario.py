"""Scenario loading: the documented default file, unknown keys, ranges, cross-field checks, servo maps."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from flightd.schema import ConfigError
from flightd.sim.scenario import (
    Scenario,
    ServoConfig,
    load_scenario,
    servo_angle_from_pwm_rad,
    servo_pwm_from_actuator_us,
    servo_pwm_from_angle_us,
)

REPO = Path(__file__).resolve().parents[3]
DEFAULT_YAML = REPO / "profiles" / "scenarios" / "default.yaml"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "scn.yaml"
    p.write_text(text)
    return p


def test_default_file_documents_exactly_the_defaults() -> None:
    assert load_scenario(DEFAULT_YAML) == Scenario()


def test_every_scenario_file_loads() -> None:
    files = sorted((REPO / "profiles" / "scenarios").glob("*.yaml"))
    assert files
    for f in files:
        load_scenario(f)


def test_overrides_only_what_is_given(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, "seed: 42\nwind:\n  mean_ned_mps: [0, 2, 0]\n  gust_std_mps: 0.5\n"))
    assert s.seed == 42
    assert s.wind.mean_ned_mps == (0.0, 2.0, 0.0)
    assert s.vehicle == Scenario().vehicle


def test_unknown_key_names_file_and_key_path(tmp_path: Path) -> None:
    p = write(tmp_path, "vehicle:\n  mas_kg: 3\n")
    with pytest.raises(
        ConfigError, match=r"scn\.yaml: vehicle\.mas_kg: unknown key; allowed keys here: .*mass_kg"
    ):
        load_scenario(p)


def test_out_of_range_names_key_and_range(tmp_path: Path) -> None:
    p = write(tmp_path, "wind:\n  gust_std_mps: 50\n")
    with pytest.raises(
        ConfigError, match=r"scn\.yaml: wind\.gust_std_mps = 50(\.0)? is outside \[0, 10\] \(m/s\)"
    ):
        load_scenario(p)


def test_wrong_type_and_choices(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"autopilot\.boot_mode = 'OFFBOARD' is not one of"):
        load_scenario(write(tmp_path, "autopilot:\n  boot_mode: OFFBOARD\n"))
    with pytest.raises(ConfigError, match=r"vehicle\.physics_rate_hz = 200.5 must be an integer"):
        load_scenario(write(tmp_path, "vehicle:\n  physics_rate_hz: 200.5\n"))


def test_cross_field_checks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"servo: pwm_max_us = 1000 must exceed pwm_min_us = 1500"):
        load_scenario(write(tmp_path, "servo:\n  pwm_min_us: 1500\n  pwm_max_us: 1000\n"))
    with pytest.raises(ConfigError, match=r"vehicle: physics_rate_hz = 300 must divide 1000000"):
        load_scenario(write(tmp_path, "vehicle:\n  physics_rate_hz: 300\n"))
    with pytest.raises(ConfigError, match=r"vehicle: initial_p_ned_m\[2\] = 1 is below the ground"):
        load_scenario(write(tmp_path, "vehicle:\n  initial_p_ned_m: [0, 0, 1]\n"))


def test_servo_maps_are_inverse_and_clamped() -> None:
    cfg = ServoConfig()  # 1000..2000 us <-> -30..90 deg
    assert math.degrees(servo_angle_from_pwm_rad(cfg, 1000)) == pytest.approx(-30.0)
    assert math.degrees(servo_angle_from_pwm_rad(cfg, 2000)) == pytest.approx(90.0)
    assert math.degrees(servo_angle_from_pwm_rad(cfg, 5000)) == pytest.approx(90.0)
    for pwm in (1000.0, 1234.0, 1777.0, 2000.0):
        assert servo_pwm_from_angle_us(cfg, servo_angle_from_pwm_rad(cfg, pwm)) == pytest.approx(pwm)
    assert servo_pwm_from_actuator_us(cfg, -1.0) == 1000.0
    assert servo_pwm_from_actuator_us(cfg, 0.0) == 1500.0
    assert servo_pwm_from_actuator_us(cfg, 3.0) == 2000.0
