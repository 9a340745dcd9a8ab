"""Randomised scenarios of the main job (pure, seeded): one seed draws one scene of the peg-insertion
mission from ranges of the factors that make it hard, as a scenario `flightd sim --scenario` and
`flightd demo --scenario` load.

`draw(seed)` gives the factors and the scenario overrides they mean; `scenario_data(drawn, base)`
merges them onto a base scenario (the demo's, peg_insertion.yaml) and checks the result with the
scenario loader; `write_scenario` writes it as YAML, its factors in a header comment. The same seed
and ranges always give the same file (numpy's PCG64 seeded with the seed alone).

Geometry (local NED, take-off at the origin heading north, hovering at `hover_height_m`):
- the wall plane crosses the take-off heading `wall_distance_m` ahead, at hover height; that point is
  the wall frame's origin (module flightd.sim.scene), the board is centred on it as in the default;
- the wall faces `wall_yaw_deg` (0: square to the take-off heading, + turned clockwise seen from above);
- the target block sits `target_lateral_m` right of (+) or left of that point along the wall and
  `target_height_m` above (+) hover height.
`target_bearing_deg` (derived) is the target's bearing from the take-off point at hover height, off
the take-off heading: what the camera has to turn or slide by to put it on its axis.

Other factors scale the base scenario: mean wind (`wind_mps` from `wind_from_deg`), gusts
(`gust_mps`, horizontal std), odometry drift (`drift_x`, times the random-walk rate), look-alike
density (`clutter_x`, times every distractor kind's density) and lighting (`light_x`, times ambient,
lamp and specular levels: < 1 dim, > 1 glaring; the sensor's exposure stays fixed).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flightd.schema import ConfigError, load, read_yaml
from flightd.sim.scenario import Scenario, _merge
from flightd.sim.scene import DISTRACTOR_KINDS

Range = tuple[float, float]
HOVER_HEIGHT_M = 1.5  # the mission profile's take-off altitude (profiles/sitl_mission.yaml)


@dataclass(frozen=True)
class Ranges:
    """Where each factor is drawn from (uniformly; `light_x` log-uniformly: dim and glaring alike)."""

    wall_yaw_deg: Range = (-30.0, 30.0)
    wall_distance_m: Range = (1.5, 4.0)
    # The camera (~68 x 51 deg) sees about +-1.05 m x +-0.7 m of the wall from the standoff (tip 1 m
    # from the wall, camera 1.55 m): laterally the draw reaches beyond that view.
    target_lateral_m: Range = (-1.3, 1.3)
    target_height_m: Range = (-0.5, 0.5)
    wind_mps: Range = (0.0, 1.5)
    gust_mps: Range = (0.0, 0.5)
    drift_x: Range = (1.0, 3.0)
    clutter_x: Range = (0.5, 3.0)
    light_x: Range = (0.3, 3.0)

    def validate(self) -> None:
        for f in fields(self):
            lo, hi = getattr(self, f.name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"range {f.name} = ({lo}, {hi}) must be finite with min <= max")
        if self.light_x[0] <= 0.0:
            raise ConfigError(f"range light_x must be positive (log-uniform), is {self.light_x}")
        if self.wall_distance_m[0] <= 0.5:
            raise ConfigError(
                f"range wall_distance_m must stay beyond the tip (0.5 m), is {self.wall_distance_m}"
            )


DEFAULT_RANGES = Ranges()
FACTORS = (
    "wall_yaw_deg",
    "wall_distance_m",
    "target_lateral_m",
    "target_height_m",
    "target_bearing_deg",
    "wind_mps",
    "gust_mps",
    "drift_x",
    "clutter_x",
    "light_x",
)


@dataclass(frozen=True)
class Drawn:
    """One drawn scene: its seed, its factors and what they change in a scenario."""

    seed: int
    factors: dict[str, float]
    overrides: dict[str, Any]


def draw(seed: int, ranges: Ranges = DEFAULT_RANGES, base: Scenario | None = None) -> Drawn:
    """The scene of `seed`: factors drawn from `ranges`, overrides relative to `base` (its densities,
    drift and light levels are what the factors multiply)."""
    ranges.validate()
    if not 0 <= seed < 2**32:
        raise ConfigError(f"seed {seed} must lie in [0, 2^32)")
    b = base if base is not None else Scenario()
    rng = np.random.default_rng(seed)

    def u(r: Range) -> float:
        return float(rng.uniform(r[0], r[1]))

    # Draw order is fixed: changing one range must not reshuffle the other factors of a seed.
    yaw = u(ranges.wall_yaw_deg)
    dist = u(ranges.wall_distance_m)
    lat = u(ranges.target_lateral_m)
    height = u(ranges.target_height_m)
    wind = u(ranges.wind_mps)
    wind_from = float(rng.uniform(-180.0, 180.0))
    gust = u(ranges.gust_mps)
    drift = u(ranges.drift_x)
    clutter = u(ranges.clutter_x)
    lo, hi = math.log(ranges.light_x[0]), math.log(ranges.light_x[1])
    light = math.exp(float(rng.uniform(lo, hi)))

    psi = math.radians(yaw)
    h = HOVER_HEIGHT_M
    # wall frame: z_W = (cos psi, sin psi, 0) into the wall, x_W = (-sin psi, cos psi, 0) to the right
    tx, ty = dist - lat * math.sin(psi), lat * math.cos(psi)
    bearing = math.degrees(math.atan2(ty, tx))
    factors = {
        "wall_yaw_deg": yaw,
        "wall_distance_m": dist,
        "target_lateral_m": lat,
        "target_height_m": height,
        "target_bearing_deg": bearing,
        "wind_mps": wind,
        "wind_from_deg": wind_from,
        "gust_mps": gust,
        "drift_x": drift,
        "clutter_x": clutter,
        "light_x": light,
    }
    factors = {k: round(v, 4) for k, v in factors.items()}

    # wind blows from wind_from_deg: its velocity points the opposite way
    wf = math.radians(wind_from)
    sc = b.scene
    lc = sc.lighting
    targets = [_plain(asdict(t)) for t in sc.targets] or [{}]
    targets[0] = {**targets[0], "position_m": [round(lat, 4), round(-height, 4)]}
    distractors: dict[str, Any] = {
        k: {"density_per_m2": round(getattr(sc.distractors, k).density_per_m2 * clutter, 4)}
        for k in DISTRACTOR_KINDS
    }
    overrides: dict[str, Any] = {
        "name": f"drawn-{seed}",
        "seed": seed,
        "wind": {
            "mean_ned_mps": [round(-wind * math.cos(wf), 4), round(-wind * math.sin(wf), 4), 0.0],
            "gust_std_mps": round(gust, 4),
        },
        "odometry": {"pos_drift_m_per_sqrt_s": round(b.odometry.pos_drift_m_per_sqrt_s * drift, 6)},
        "scene": {
            "wall": {"origin_ned_m": [round(dist, 4), 0.0, -h], "facing_yaw_deg": round(yaw, 4)},
            "targets": targets,
            "distractors": distractors,
            "lighting": {
                "ambient": round(lc.ambient * light, 4),
                "lamp_level": round(lc.lamp_level * light, 4),
                "specular_level": round(lc.specular_level * light, 4),
            },
        },
    }
    return Drawn(seed, factors, overrides)


def _plain(v: Any) -> Any:
    """Tuples as lists, recursively (YAML's safe dumper writes no tuples)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def scenario_data(drawn: Drawn, base_path: str | Path | None) -> dict[str, Any]:
    """The base scenario file's data with the drawn overrides, checked by the scenario loader."""
    data = read_yaml(base_path) if base_path is not None else {}
    out = _merge(data, drawn.overrides)
    load(Scenario, out, source=f"drawn scenario {drawn.seed} on {base_path or '<defaults>'}")
    return out


def base_scenario(base_path: str | Path | None) -> Scenario:
    from flightd.sim.scenario import load_scenario

    return load_scenario(base_path)


def render_yaml(drawn: Drawn, data: dict[str, Any], base_path: str | Path | None) -> str:
    head = [
        f"# Drawn scenario, seed {drawn.seed}, on {base_path or 'the built-in defaults'}"
        " (flightd.sim.scenegen).",
        f"# Replay: flightd demo --scenario THIS_FILE --seed {drawn.seed}",
        "# factors: " + ", ".join(f"{k}={v:g}" for k, v in drawn.factors.items()),
    ]
    return "\n".join(head) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def write_scenario(
    seed: int,
    out_dir: str | Path,
    base_path: str | Path | None,
    ranges: Ranges = DEFAULT_RANGES,
) -> tuple[Path, Drawn]:
    """Draw seed's scene on the base scenario and write it to out_dir/scenario_<seed>.yaml."""
    drawn = draw(seed, ranges, base_scenario(base_path))
    data = scenario_data(drawn, base_path)
    path = Path(out_dir) / f"scenario_{seed}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_yaml(drawn, data, base_path))
    return path, drawn


def factor_ranges(ranges: Ranges = DEFAULT_RANGES) -> dict[str, Range]:
    """Each reported factor's range (for binning); the bearing's from the geometry's extremes."""
    out = {f.name: getattr(ranges, f.name) for f in fields(ranges)}
    far = max(abs(ranges.target_lateral_m[0]), abs(ranges.target_lateral_m[1]))
    lim = math.degrees(math.atan2(far, ranges.wall_distance_m[0]))
    out["target_bearing_deg"] = (-lim, lim)
    return out
