"""The scenario generator: pure and seeded, every factor inside its range, and each factor is one the
simulated scene actually renders or flies (wall yaw, target placement, wind, drift, clutter, light)."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from flightd.schema import ConfigError
from flightd.sim import scenegen
from flightd.sim.scenario import load_scenario
from flightd.sim.scene import DISTRACTOR_KINDS, Scene, draw_distractors

PEG = Path(__file__).resolve().parents[3] / "profiles/scenarios/peg_insertion.yaml"


def test_the_same_seed_draws_the_same_scene_and_another_seed_another() -> None:
    a, b, c = scenegen.draw(42), scenegen.draw(42), scenegen.draw(43)
    assert a == b
    assert a.factors != c.factors


def test_every_factor_stays_in_its_range_and_the_ranges_are_covered() -> None:
    r = scenegen.DEFAULT_RANGES
    drawn = [scenegen.draw(s).factors for s in range(300)]
    for f in fields(r):
        lo, hi = getattr(r, f.name)
        xs = [d[f.name] for d in drawn]
        assert min(xs) >= lo - 1e-4 and max(xs) <= hi + 1e-4, f.name
        # 300 draws reach into both outer tenths of every range
        span = hi - lo
        assert min(xs) < lo + 0.1 * span and max(xs) > hi - 0.1 * span, f.name
    light = [d["light_x"] for d in drawn]
    assert sum(x < 1.0 for x in light) > 100 and sum(x > 1.0 for x in light) > 100  # dim and glaring


def test_a_bad_range_is_refused() -> None:
    with pytest.raises(ConfigError, match="wall_yaw_deg"):
        scenegen.draw(1, scenegen.Ranges(wall_yaw_deg=(10.0, -10.0)))
    with pytest.raises(ConfigError, match="light_x"):
        scenegen.draw(1, scenegen.Ranges(light_x=(0.0, 2.0)))


def test_the_written_file_loads_and_places_wall_and_target_as_the_factors_say(tmp_path: Path) -> None:
    path, drawn = scenegen.write_scenario(508, tmp_path, PEG)
    f = drawn.factors
    sc = load_scenario(path)  # what `flightd sim --scenario` does with it
    assert sc.seed == 508 and sc.name == "drawn-508"
    scene = Scene(sc.scene, seed=sc.seed)
    hole = scene.hole_positions_world()[0]
    p0, n_out = scene.wall_plane_world()
    # the wall crosses the take-off heading (north, at hover height) wall_distance_m ahead ...
    t = float(n_out @ p0) / float(n_out @ np.array([1.0, 0.0, 0.0]))
    assert t == pytest.approx(f["wall_distance_m"], abs=1e-3)
    # ... facing wall_yaw_deg
    assert math.degrees(math.atan2(-n_out[1], -n_out[0])) == pytest.approx(f["wall_yaw_deg"], abs=1e-3)
    # the hole: its bearing from take-off and its height above hover (block face 1 cm proud)
    assert math.degrees(math.atan2(hole[1], hole[0])) == pytest.approx(f["target_bearing_deg"], abs=0.3)
    assert -hole[2] - scenegen.HOVER_HEIGHT_M == pytest.approx(f["target_height_m"], abs=1e-3)
    assert f["target_bearing_deg"] > 25.0  # this seed's target lies far off the take-off heading
    # the base scenario's own settings survive (camera rate, the hole's rim)
    assert sc.sensors.camera_rate_hz == 15.0 and sc.scene.targets[0].rim_width_m == 0.001


def test_wind_drift_clutter_and_light_scale_the_base_scenario(tmp_path: Path) -> None:
    base = load_scenario(PEG)
    path, drawn = scenegen.write_scenario(503, tmp_path, PEG)
    f, sc = drawn.factors, load_scenario(path)
    wind = math.hypot(*sc.wind.mean_ned_mps[:2])
    assert wind == pytest.approx(f["wind_mps"], abs=1e-3)
    # blowing from wind_from_deg
    frm = math.degrees(math.atan2(-sc.wind.mean_ned_mps[1], -sc.wind.mean_ned_mps[0]))
    assert frm == pytest.approx(f["wind_from_deg"], abs=0.1)
    assert sc.wind.gust_std_mps == pytest.approx(f["gust_mps"], abs=1e-3)
    assert sc.odometry.pos_drift_m_per_sqrt_s == pytest.approx(
        base.odometry.pos_drift_m_per_sqrt_s * f["drift_x"], rel=1e-3
    )
    for k in DISTRACTOR_KINDS:
        want = getattr(base.scene.distractors, k).density_per_m2 * f["clutter_x"]
        assert getattr(sc.scene.distractors, k).density_per_m2 == pytest.approx(want, rel=1e-3)
    assert sc.scene.lighting.ambient == pytest.approx(base.scene.lighting.ambient * f["light_x"], rel=1e-3)


def test_the_scene_renders_the_clutter_and_the_light_it_is_given(tmp_path: Path) -> None:
    """Clutter factors change how many look-alikes the scene draws; light factors how bright it is."""
    ranges = {
        lx: scenegen.Ranges(light_x=(lx, lx), clutter_x=(cx, cx)) for lx, cx in ((0.3, 0.5), (3.0, 3.0))
    }
    mean, count = {}, {}
    for lx, rg in ranges.items():
        drawn = scenegen.draw(7, rg, load_scenario(PEG))
        sc = load_scenario(None, overrides=scenegen.scenario_data(drawn, PEG))
        scene = Scene(sc.scene, seed=7)
        count[lx] = len(draw_distractors(sc.scene, np.random.default_rng(7)))
        img, _ = scene.render_rgb(scene.view_of_target(1.5))
        mean[lx] = float(img.mean())
    assert count[3.0] > 3 * count[0.3]
    assert mean[3.0] > 2.0 * mean[0.3]
