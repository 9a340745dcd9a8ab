"""Reproduce the thesis's detector evaluation (Tables 4.1 and 4.2) in the simulated scene.

    .venv/bin/python tools/evaluate_detectors.py                                   # blob, 60 frames each
    .venv/bin/python tools/evaluate_detectors.py --detector both --frames 100 --plot out/eval.png
    .venv/bin/python tools/evaluate_detectors.py --masked --json                    # Table 4.2 dataset
    .venv/bin/python tools/evaluate_detectors.py --scene profiles/scenarios/thesis_eval.yaml

Thesis 4.1: a hand-held video per scenario, ~60 frames extracted at regular intervals, the hole
annotated by hand. Here every frame is an independent draw (deterministic from --seed) of a
hand-held pose, velocity and angular rate around the scenario's nominal view:

    close    ~1 m, perpendicular          far      ~3 m, perpendicular
    medium   ~2 m, perpendicular          angled   ~2 m, horizontal viewing angle swept +-ANGLED_AZIMUTH_DEG
    rotated  ~2 m, perpendicular, camera rolled anywhere in +-180 deg while rolling (more blur)

The hole is placed anywhere in the central HOLE_FIELD_FRACTION of the image (the operator keeps the
target roughly in view, not centred). Only frames whose truth says the hole is visible count (the
thesis annotated frames with the target in them).

Metrics (thesis 4.1): true-positive rate = share of frames with a detection within
max(HIT_RADIUS_MIN_PX, hole diameter) of the true hole centre; "# detections" = mean number of
detections in true-positive frames (the thesis's Table 4.1 row); outliers per true detection = the
detections of those frames that are not on the hole (thesis: ~8.5 for the blob detector, ~0.15 for
YOLO); localisation error = mean distance of the nearest hit to the truth (px).

Calibration (profiles/scenarios/thesis_eval.yaml, blob detector with Table A.1 parameters, seed 1,
100 frames per scenario): close / medium / far / angled / rotated 92 / 77 / 49 / 36 / 48 % true
positives (thesis 89.7 / 81.8 / 46.2 / 20.9 / 52.8 %), 9.2 outliers per true detection on average
(thesis 8.5). The scene file says what had to be modelled for that.

--scene takes a SceneConfig YAML, or a flightd sim scenario YAML whose `scene:` section is used
(profiles/scenarios/thesis_eval.yaml is the calibrated one: `flightd sim` can fly in it too).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.msgs import Detection2D
from flightd.perception.blob import BlobConfig, BlobDetector
from flightd.schema import load, read_yaml
from flightd.sim.scene import FrameTruth, Scene, SceneConfig

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "flightd" / "models" / "hole_yolo.onnx"
DEFAULT_SCENE = REPO / "profiles" / "scenarios" / "thesis_eval.yaml"

HIT_RADIUS_MIN_PX = 4.0  # a hit lies within max(this, hole diameter) of the true hole centre
HOLE_FIELD_FRACTION = 0.8  # the hole lands anywhere in this central fraction of the image (each axis)
FRAME_INTERVAL_S = 0.5  # frames extracted at regular intervals from the video (sets t_s: drift, flicker)
MAX_DRAWS_PER_FRAME = 5  # redraws allowed per wanted frame when a drawn view does not show the hole

SCENARIOS = ("close", "medium", "far", "angled", "rotated")

# Thesis Tables 4.1 (standard target) and 4.2 (masked target): (detect rate %, # detections per TP frame)
THESIS_TABLE_4_1: dict[str, dict[str, tuple[float, float]]] = {
    "blob": {
        "close": (89.66, 3.66),
        "medium": (81.82, 14.18),
        "far": (46.15, 10.13),
        "angled": (20.90, 11.57),
        "rotated": (52.77, 7.88),
    },
    "onnx": {
        "close": (100.00, 1.12),
        "medium": (92.73, 1.14),
        "far": (26.15, 1.00),
        "angled": (26.87, 1.17),
        "rotated": (39.36, 1.19),
    },
}
THESIS_TABLE_4_2: dict[str, dict[str, tuple[float, float]]] = {
    "blob": {
        "close": (72.92, 2.66),
        "medium": (44.39, 7.60),
        "far": (26.19, 10.64),
        "angled": (20.55, 9.13),
        "rotated": (38.12, 4.85),
    },
    "onnx": {
        "close": (4.17, 1.00),
        "medium": (0.0, math.nan),
        "far": (0.0, math.nan),
        "angled": (0.0, math.nan),
        "rotated": (0.0, math.nan),
    },
}


# --- metric (pure) --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FrameScore:
    """One frame's outcome for one detector."""

    hit: bool  # a detection lies within the hit radius of the true hole
    detections: int  # all detections of the frame
    outliers: int  # detections not within the hit radius of the hole
    error_px: float  # distance of the nearest detection to the truth; NaN without detections


@dataclass(frozen=True, slots=True)
class ScenarioMetrics:
    """Thesis Table 4.1 metrics over the frames of one scenario."""

    frames: int
    true_positives: int
    tp_rate_pct: float  # NaN without frames
    detections_per_tp: float  # the thesis's "# detections"; NaN without true positives
    outliers_per_tp: float  # NaN without true positives
    mean_error_px: float  # over true positives; NaN without true positives


def hit_radius_px(hole_diameter_px: float) -> float:
    """Largest distance (px) from the true hole centre that still counts as a hit."""
    if not math.isfinite(hole_diameter_px):
        return HIT_RADIUS_MIN_PX
    return max(HIT_RADIUS_MIN_PX, hole_diameter_px)


def score_frame(
    detections_uv_px: NDArray[np.floating] | Sequence[tuple[float, float]],
    truth_uv_px: tuple[float, float],
    hole_diameter_px: float,
) -> FrameScore:
    """Score the detections (N, 2) of one frame against the true hole centre (raw pixels)."""
    uv = np.asarray(detections_uv_px, dtype=np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return FrameScore(hit=False, detections=0, outliers=0, error_px=math.nan)
    dist = np.hypot(uv[:, 0] - truth_uv_px[0], uv[:, 1] - truth_uv_px[1])
    on_hole = dist <= hit_radius_px(hole_diameter_px)
    return FrameScore(
        hit=bool(on_hole.any()),
        detections=len(uv),
        outliers=int((~on_hole).sum()),
        error_px=float(dist.min()),
    )


def aggregate(scores: Sequence[FrameScore]) -> ScenarioMetrics:
    """True-positive rate and, over the true-positive frames, detections, outliers and error."""
    tps = [s for s in scores if s.hit]
    n, k = len(scores), len(tps)
    return ScenarioMetrics(
        frames=n,
        true_positives=k,
        tp_rate_pct=100.0 * k / n if n else math.nan,
        detections_per_tp=float(np.mean([s.detections for s in tps])) if k else math.nan,
        outliers_per_tp=float(np.mean([s.outliers for s in tps])) if k else math.nan,
        mean_error_px=float(np.mean([s.error_px for s in tps])) if k else math.nan,
    )


# --- scenarios ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioSpec:
    """The nominal view of a scenario and the hand-held motion around it (per-frame draws)."""

    name: str
    distance_m: float  # nominal camera-hole distance
    distance_spread: float = 0.15  # distance drawn uniformly in distance_m (1 +- this)
    azimuth_sweep_deg: float = 0.0  # azimuth swept sinusoidally over +- this (angled) ...
    azimuth_std_deg: float = 6.0  # ... plus hand-held scatter
    elevation_std_deg: float = 5.0
    roll_sweep_deg: float = 0.0  # roll swept sinusoidally over +- this (rotated) ...
    roll_std_deg: float = 3.0  # ... plus hand-held scatter
    sweep_period_s: float = 6.0  # period of the back-and-forth roll sweep: sets its roll rate
    speed_std_mps: float = 0.12  # camera velocity, per world axis
    rate_std_radps: float = 0.15  # angular rate while holding the view (sway + tremor), per camera axis
    pan_fraction: float = 0.2  # share of frames taken while the operator pans (re-aims) the camera ...
    pan_rate_std_radps: float = 0.8  # ... at this extra rate about the camera's x and y axes
    exposure_spread: float = 0.25  # exposure = reference x exp(N(0, this)): auto-exposure hunting


# Motion of a hand-held drone camera filming the wall: while holding a view, ~0.15 rad/s of sway and
# tremor per axis and ~0.12 m/s of drift; in a fifth of the frames the operator re-aims, adding ~0.8
# rad/s of pan / tilt (a 10-20 px streak at 8 ms). The rotated video rolls back and forth over +-180 deg
# every ~6 s (up to ~3 rad/s about the optical axis: the thesis's "significant amount of motion").
ANGLED_AZIMUTH_DEG = 120.0  # thesis: "continuously varied between +-120 deg" (visible frames kept)
SPECS: dict[str, ScenarioSpec] = {
    "close": ScenarioSpec("close", 1.0),
    "medium": ScenarioSpec("medium", 2.0),
    "far": ScenarioSpec("far", 3.0),
    "angled": ScenarioSpec("angled", 2.0, azimuth_sweep_deg=ANGLED_AZIMUTH_DEG),
    "rotated": ScenarioSpec("rotated", 2.0, roll_sweep_deg=180.0),
}
MASKED_MOTION_SCALE = 1.3  # thesis 4.1: the masked dataset "was subject to more motion blur" ...
MASKED_EXPOSURE_SCALE = 1.2  # ... "and the exposure being set slightly different"


@dataclass(frozen=True, slots=True)
class ViewSample:
    """One drawn camera state: pose, motion at mid-exposure, exposure and time."""

    T_world_cam: NDArray[np.float64]
    v_cam_world_mps: NDArray[np.float64]
    w_cam_radps: NDArray[np.float64]
    exposure_s: float
    t_s: float


def draw_view(
    scene: Scene, spec: ScenarioSpec, rng: np.random.Generator, t_s: float, motion_scale: float = 1.0
) -> ViewSample:
    """A hand-held view of the scenario: pose scatter, hole anywhere in the central image, motion."""
    cam = scene.camera
    d = spec.distance_m * rng.uniform(1.0 - spec.distance_spread, 1.0 + spec.distance_spread)
    # sweeps: frames at regular intervals of a sinusoidal sweep, so a uniform phase (angles bunch at the
    # turning points); the roll sweep's rate follows from its phase, amplitude and period
    az_phase, roll_phase = rng.uniform(0.0, 2.0 * math.pi, 2)
    az = spec.azimuth_sweep_deg * math.sin(az_phase) + rng.normal(0.0, spec.azimuth_std_deg)
    el = rng.normal(0.0, spec.elevation_std_deg)
    roll = spec.roll_sweep_deg * math.sin(roll_phase) + rng.normal(0.0, spec.roll_std_deg)
    roll_rate_radps = (
        math.radians(spec.roll_sweep_deg) * 2.0 * math.pi / spec.sweep_period_s * math.cos(roll_phase)
    )
    # offset parallel to the wall, in the camera's rolled image axes: the hole lands at (du, dv) px
    du = rng.uniform(-0.5, 0.5) * HOLE_FIELD_FRACTION * cam.width
    dv = rng.uniform(-0.5, 0.5) * HOLE_FIELD_FRACTION * cam.height
    T0 = scene.view_of_target(d, azimuth_deg=az, elevation_deg=el, roll_deg=roll)
    R_wall_cam = (scene.T_wall_world @ T0)[:3, :3]
    shift_cam = np.array([-du / cam.fx * d, -dv / cam.fy * d, 0.0])
    shift_wall = R_wall_cam @ shift_cam
    shift_wall[2] = 0.0  # stay at the same distance from the wall
    T = T0.copy()
    T[:3, 3] += scene.T_world_wall[:3, :3] @ shift_wall
    v = rng.normal(0.0, spec.speed_std_mps * motion_scale, 3)
    w = rng.normal(0.0, spec.rate_std_radps * motion_scale, 3)
    if rng.random() < spec.pan_fraction:
        w[:2] += rng.normal(0.0, spec.pan_rate_std_radps * motion_scale, 2)
    w[2] += roll_rate_radps * motion_scale
    exposure = scene.config.camera.exposure_ref_s * math.exp(rng.normal(0.0, spec.exposure_spread))
    return ViewSample(T, v, w, exposure, t_s)


# --- evaluation -----------------------------------------------------------------------------------


def load_scene_config(path: Path | None) -> SceneConfig:
    """SceneConfig from a SceneConfig YAML or a sim scenario YAML (its `scene:` section); None: defaults."""
    if path is None:
        return SceneConfig()
    data = read_yaml(path)
    if isinstance(data, dict) and "scene" in data:
        return load(SceneConfig, data["scene"], source=str(path), path="scene")
    return load(SceneConfig, data, source=str(path))


def masked_config(cfg: SceneConfig) -> SceneConfig:
    """The thesis Table 4.2 dataset: every target's square outline hidden by a paper cut-out."""
    return dataclasses.replace(cfg, targets=tuple(dataclasses.replace(t, masked=True) for t in cfg.targets))


def make_detectors(which: str, model: Path | None, onnx_conf: float | None = None) -> dict[str, Any]:
    """name -> DetectorCore (find(image) -> Detection2D tuple); onnx_conf overrides the score threshold."""
    out: dict[str, Any] = {}
    if which in ("blob", "both"):
        out["blob"] = BlobDetector(BlobConfig())
    if which in ("onnx", "both"):
        if model is None or not model.exists():
            raise SystemExit(f"--detector {which}: ONNX model {model} not found (give --model PATH)")
        from flightd.perception.yolo import YoloConfig, YoloDetector

        cfg = YoloConfig(model_path=str(model))
        if onnx_conf is not None:
            cfg = dataclasses.replace(cfg, conf_threshold=onnx_conf)
        out["onnx"] = YoloDetector(cfg)
    return out


def evaluate(
    scene: Scene,
    detectors: dict[str, Any],
    frames: int,
    seed: int,
    scenarios: Sequence[str] = SCENARIOS,
    masked: bool = False,
    progress: bool = True,
) -> dict[str, dict[str, ScenarioMetrics]]:
    """detector -> scenario -> metrics, `frames` frames with the hole visible per scenario."""
    scores: dict[str, dict[str, list[FrameScore]]] = {d: {s: [] for s in scenarios} for d in detectors}
    motion = MASKED_MOTION_SCALE if masked else 1.0
    bar = tqdm(total=frames * len(scenarios), disable=not progress, desc="frames", unit="frame")
    for k, name in enumerate(scenarios):
        spec = SPECS[name]
        rng = np.random.default_rng([seed, k])
        got = 0
        for draw in range(frames * MAX_DRAWS_PER_FRAME):
            if got >= frames:
                break
            view = draw_view(scene, spec, rng, t_s=draw * FRAME_INTERVAL_S, motion_scale=motion)
            exposure = view.exposure_s * (MASKED_EXPOSURE_SCALE if masked else 1.0)
            image, truth = scene.render_rgb(
                view.T_world_cam, view.v_cam_world_mps, view.w_cam_radps, exposure, view.t_s
            )
            target = _visible_target(truth)
            if target is None:
                continue
            got += 1
            bar.update(1)
            for det_name, det in detectors.items():
                hits: tuple[Detection2D, ...] = det.find(image)
                uv = [(h.u_px, h.v_px) for h in hits]
                scores[det_name][name].append(score_frame(uv, target.uv_px, target.hole_diameter_px))
    bar.close()
    return {d: {s: aggregate(v) for s, v in per.items()} for d, per in scores.items()}


def _visible_target(truth: FrameTruth) -> Any:
    for t in truth.targets:
        if t.visible:
            return t
    return None


# --- output ---------------------------------------------------------------------------------------


def thesis_table(masked: bool) -> dict[str, dict[str, tuple[float, float]]]:
    return THESIS_TABLE_4_2 if masked else THESIS_TABLE_4_1


def format_table(results: dict[str, dict[str, ScenarioMetrics]], masked: bool) -> str:
    """Fixed-width table: per detector, rate / # detections / outliers / error, thesis values beside."""
    ref = thesis_table(masked)
    names = list(next(iter(results.values())).keys()) if results else []
    lines = [
        f"thesis Table {'4.2 (masked target)' if masked else '4.1'} in brackets",
        f"{'':14s}" + "".join(f"{n:>18s}" for n in names),
    ]
    for det, per in results.items():
        r = ref.get(det, {})
        rows = [
            ("detect rate %", lambda m: m.tp_rate_pct, 0),
            ("# detections", lambda m: m.detections_per_tp, 1),
            ("outliers / TP", lambda m: m.outliers_per_tp, None),
            ("error px", lambda m: m.mean_error_px, None),
            ("frames", lambda m: float(m.frames), None),
        ]
        lines.append(det.upper())
        for label, get, ref_col in rows:
            cells = []
            for n in names:
                val = get(per[n])
                cell = f"{val:7.2f}" if label != "frames" else f"{int(val):7d}"
                if ref_col is not None and n in r:
                    cell += f" ({r[n][ref_col]:6.2f})"
                else:
                    cell += " " * 9
                cells.append(f"{cell:>18s}")
            lines.append(f"  {label:12s}" + "".join(cells))
        mean_out = np.nanmean([per[n].outliers_per_tp for n in names]) if names else math.nan
        ref_out = np.nanmean([r[n][1] - 1.0 for n in names if n in r]) if r else math.nan
        lines.append(f"  mean outliers per true detection {mean_out:.2f} (thesis {ref_out:.2f})")
    return "\n".join(lines)


def to_json(
    results: dict[str, dict[str, ScenarioMetrics]], masked: bool, meta: dict[str, Any]
) -> dict[str, Any]:
    """One JSON-able object: metrics per detector and scenario, the thesis's values and the run's settings."""
    ref = thesis_table(masked)

    def clean(x: float) -> float | None:
        return None if not math.isfinite(x) else round(x, 4)

    out: dict[str, Any] = {"meta": meta, "detectors": {}}
    for det, per in results.items():
        out["detectors"][det] = {
            n: {
                **{k: clean(v) if isinstance(v, float) else v for k, v in dataclasses.asdict(m).items()},
                "thesis_tp_rate_pct": clean(ref[det][n][0]) if det in ref else None,
                "thesis_detections_per_tp": clean(ref[det][n][1]) if det in ref else None,
            }
            for n, m in per.items()
        }
    return out


def plot(results: dict[str, dict[str, ScenarioMetrics]], masked: bool, path: Path) -> None:
    """Bar chart: simulated rate and # detections per scenario, the thesis's bars beside (hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = thesis_table(masked)
    names = list(next(iter(results.values())).keys())
    x = np.arange(len(names))
    n_bars = 2 * len(results)
    width = 0.8 / n_bars
    colours = {"blob": "tab:blue", "onnx": "tab:orange"}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, metric, ylabel, col in (
        (axes[0], "tp_rate_pct", "true-positive rate (%)", 0),
        (axes[1], "detections_per_tp", "detections per true-positive frame", 1),
    ):
        i = 0
        for det, per in results.items():
            c = colours.get(det, "tab:green")
            sim = [getattr(per[n], metric) for n in names]
            thesis = [ref.get(det, {}).get(n, (math.nan, math.nan))[col] for n in names]
            ax.bar(x - 0.4 + (i + 0.5) * width, sim, width, color=c, label=f"{det} (sim)")
            ax.bar(
                x - 0.4 + (i + 1.5) * width,
                thesis,
                width,
                color="white",
                edgecolor=c,
                hatch="//",
                label=f"{det} (thesis)",
            )
            i += 2
        ax.set_xticks(x, names)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 105)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(
        f"Detector evaluation in the simulator vs thesis Table {'4.2 (masked target)' if masked else '4.1'}"
    )
    fig.tight_layout(rect=(0.0, 0.06, 1.0, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--detector", choices=("blob", "onnx", "both"), default="blob")
    ap.add_argument(
        "--model",
        type=Path,
        default=DEFAULT_MODEL if DEFAULT_MODEL.exists() else None,
        help=f"ONNX model for --detector onnx/both (default {DEFAULT_MODEL.relative_to(REPO)} if present)",
    )
    ap.add_argument(
        "--onnx-conf",
        type=float,
        default=None,
        metavar="SCORE",
        help="ONNX class-score threshold (default: YoloConfig's)",
    )
    ap.add_argument("--frames", type=int, default=60, help="frames with the hole visible per scenario")
    ap.add_argument("--seed", type=int, default=1, help="scene layout and view draws")
    ap.add_argument("--masked", action="store_true", help="masked-target dataset (thesis Table 4.2)")
    ap.add_argument(
        "--scene",
        type=Path,
        default=DEFAULT_SCENE if DEFAULT_SCENE.exists() else None,
        help="SceneConfig YAML, or a sim scenario YAML with a scene: section (default: the calibrated "
        "profiles/scenarios/thesis_eval.yaml)",
    )
    ap.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="bar chart beside the thesis")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error("--frames must be at least 1")

    cfg = load_scene_config(args.scene)
    if args.masked:
        cfg = masked_config(cfg)
    scene = Scene(cfg, seed=args.seed)
    # With JSON on stdout, what the modules print on the way (a detector's log line) goes to stderr.
    with contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext():
        detectors = make_detectors(args.detector, args.model, args.onnx_conf)
        results = evaluate(
            scene,
            detectors,
            args.frames,
            args.seed,
            args.scenarios,
            args.masked,
            progress=not args.no_progress,
        )
    meta = {
        "frames_per_scenario": args.frames,
        "seed": args.seed,
        "masked": args.masked,
        "scene": str(args.scene) if args.scene else None,
        "model": str(args.model) if "onnx" in detectors else None,
        "onnx_conf": args.onnx_conf,
    }
    if args.json:
        print(json.dumps(to_json(results, args.masked, meta), indent=2))
    else:
        print(format_table(results, args.masked))
    if args.plot is not None:
        plot(results, args.masked, args.plot)
        if not args.json:
            print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
