"""Depth configuration: every parameter declared with unit, range and reason; profiles validated."""

from __future__ import annotations

import pytest

from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import DepthConfig, DepthFusion, FusionConfig
from flightd.schema import ConfigError, describe, load


def test_every_parameter_has_a_reason_and_numbers_have_ranges() -> None:
    rows = describe(DepthConfig)
    assert {r["key"].split(".")[0] for r in rows} == {"method", "plane", "fusion", "lookup"}
    for r in rows:
        assert r["doc"], r["key"]
        if r["type"] in ("int", "float"):
            assert r["min"] is not None and r["max"] is not None, r["key"]
    units = {r["key"]: r["unit"] for r in rows}
    assert units["fusion.max_depth_m"] == "m" and units["lookup.tolerance_s"] == "s"


def test_profile_overrides_load_and_bad_values_are_refused() -> None:
    cfg = load(DepthConfig, {"method": "plane", "fusion": {"width_px": 59, "height_px": 45}}, source="p.yaml")
    assert cfg.method == "plane" and cfg.fusion.width_px == 59 and cfg.plane.hypotheses == 128
    with pytest.raises(ConfigError, match=r"p.yaml: fusion.smooth_sigma_px = 50 is outside \[0.3, 10\]"):
        load(DepthConfig, {"fusion": {"smooth_sigma_px": 50}}, source="p.yaml")
    with pytest.raises(ConfigError, match=r"fusion.fill = 'telea' is not one of"):
        load(DepthConfig, {"fusion": {"fill": "telea"}}, source="p.yaml")
    with pytest.raises(ConfigError, match=r"max_depth_m .* must exceed min_depth_m"):
        load(DepthConfig, {"plane": {"min_depth_m": 5.0, "max_depth_m": 1.0}}, source="p.yaml")
    with pytest.raises(ConfigError, match="unknown key"):
        load(DepthConfig, {"fusion": {"stride_px": 2}}, source="p.yaml")


def test_constructors_validate_configs_built_in_code() -> None:
    with pytest.raises(ConfigError, match="must exceed"):
        DepthFusion(FusionConfig(min_depth_m=3.0, max_depth_m=2.0), KannalaBrandtCamera.thesis())
    with pytest.raises(ValueError, match="tof_exclude"):
        DepthFusion(FusionConfig(), KannalaBrandtCamera.thesis(), tof_exclude=[True, False])
