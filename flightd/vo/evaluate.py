"""Evaluation of the frame-to-frame pose estimators, of the integrated attitude over long flights,
and of GPS-denied path following.

Two metrics, reported under separate names:

- ``per_frame_pair``: mean absolute roll / pitch / yaw error, in degrees, of the relative pose
  between consecutive frames. Each relative camera motion T_prev_curr is expressed in the body frame
  (FRD, forward camera: T_bprev_bcurr = T_body_cam T_prev_curr T_body_camᵀ) and the error rotation
  R_trueᵀ R_est is decomposed Z-Y-X (``flightd.vo.poses.angle_errors_deg``). This is NOT the paper's
  metric: the paper's errors are of the attitude along a whole flight, where these add up.
- ``flight_level`` (``flightd.vo.flighteval``): the paper's Fig. 9 metric, mean absolute error of
  the INTEGRATED roll / pitch / yaw over long simulated flights, with and without the IMU, plus evo's
  ATE / RPE. Only these figures carry a beats-the-paper flag, and only for rows whose inputs match
  the paper method's.

Data: held-out rooms of ``flightd.vo.synth`` (room seeds ``EVAL_ROOM_SEED0 + i``, away from the
learned model's training rooms 1000+ and validation rooms 9000+), ``random_trajectory`` flights,
Kinect-like depth noise (1.5 mm at 1 m, 2 % dropouts, as the learned model was trained with).
Frames are rendered once and streamed through every estimator, so all see the same pairs.

Estimators: ``classical`` (GFTT + KLT + PnP, frame to frame), ``classical_kf`` (the same against a
retained keyframe, ``flightd.vo.keyframe``), ``learned`` / ``learned_no_aug`` (the RGB-D VbPET-style
network, when present), ``vbpet_mono`` / ``deepvo_mono`` (monocular RGB networks, ``flightd.vo.mono``,
when present), ``ukf`` (``VisualInertialUkf`` fusing a simulated 200 Hz IMU, noisy and biased, derived
from the true trajectory, with the classical odometry; its relative pose is the fused motion between
the clone and the current state after each update).

Path following: ``flightd.vo.flightsim.fly_path``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightd.vo.classical import ClassicalOdometry
from flightd.vo.dataset import SEVEN_SCENES, Intrinsics, RgbdFrame
from flightd.vo.estimator import RelativePose, RelativePoseEstimator
from flightd.vo.flighteval import PAPER_FLIGHT_DEG, FlightEvalConfig, evaluate_flights
from flightd.vo.flightsim import FlightConfig, FlightResult, fly_path
from flightd.vo.imusim import imu_from_poses
from flightd.vo.keyframe import KeyframeOdometry
from flightd.vo.longflight import LongFlightConfig
from flightd.vo.poses import angle_errors_deg, relative_pose
from flightd.vo.synth import DepthNoise, RoomScene, T_body_cam_forward, random_trajectory
from flightd.vo.ukf import ImuNoise, VisualInertialUkf

__all__ = [
    "ALL_ESTIMATORS",
    "EVAL_ROOM_SEED0",
    "PAPER_FLOORS_DEG",
    "EvalConfig",
    "evaluate_sequences",
    "make_estimator",
    "make_learned",
    "quick_config",
    "run_evaluation",
]

F64 = NDArray[np.float64]

EVAL_ROOM_SEED0 = 20_000  # held-out rooms: the learned model trains on 1000+ and validates on 9000+
ALL_ESTIMATORS = (
    "classical",
    "classical_kf",
    "learned",
    "learned_no_aug",
    "vbpet_mono",
    "deepvo_mono",
    "ukf",
)
# The paper's Fig. 9 mean absolute roll / pitch / yaw errors, degrees, of the attitude along a
# 10-minute flight: comparable with the flight-level figures only, never with the per-pair ones.
PAPER_FLOORS_DEG = PAPER_FLIGHT_DEG
PATH_MAX_DEV_FLOOR_M = 0.05


@dataclass(frozen=True)
class EvalConfig:
    n_sequences: int = 4
    n_frames: int = 200
    fps: float = 30.0
    imu_rate_hz: float = 200.0
    intrinsics: Intrinsics = SEVEN_SCENES
    room_size_m: tuple[float, float, float] = (8.0, 6.0, 3.0)
    seed: int = 0  # trajectories and IMU noise
    depth_sigma_mm_at_1m: float = 1.5
    depth_invalid_fraction: float = 0.02
    estimators: tuple[str, ...] = ALL_ESTIMATORS
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    flight: FlightConfig | None = field(default_factory=FlightConfig)
    flights: FlightEvalConfig | None = field(default_factory=FlightEvalConfig)  # flight-level metric


def quick_config() -> EvalConfig:
    """A few minutes on one core: 2 short sequences, a 1 m square and one 30 s flight."""
    return EvalConfig(
        n_sequences=2,
        n_frames=40,
        flight=FlightConfig(side_m=1.0),
        flights=FlightEvalConfig(n_flights=1, flight=LongFlightConfig(duration_s=30.0)),
    )


def make_estimator(name: str) -> RelativePoseEstimator | str:
    """The estimator ``name`` (any of ALL_ESTIMATORS but ukf), or why it is missing."""
    if name == "classical":
        return ClassicalOdometry()
    if name == "classical_kf":
        return KeyframeOdometry()
    if name in ("learned", "learned_no_aug"):
        return make_learned(name)
    if name in ("vbpet_mono", "deepvo_mono"):
        try:
            from flightd.vo import mono

            est: RelativePoseEstimator = mono.MonoOdometry(mono.model_path(name), name=name)
        except Exception as exc:  # no model file, bad sidecar, onnxruntime refusing the graph
            return f"{type(exc).__name__}: {exc}"
        return est
    raise ValueError(f"unknown estimator {name!r}; known: {ALL_ESTIMATORS}")


def make_learned(name: str) -> RelativePoseEstimator | str:
    """The learned estimator ``name`` ('learned' or 'learned_no_aug'), or why it is missing."""
    try:
        from flightd.vo import learned  # engineer D's module; absent on branches without it
    except ImportError as exc:
        return f"flightd.vo.learned not available ({exc})"
    path = learned.MODEL_AUG_PATH if name == "learned" else learned.MODEL_NOAUG_PATH
    try:
        est: RelativePoseEstimator = learned.LearnedOdometry(path, name=name, intra_op_num_threads=1)
    except Exception as exc:  # missing model file, bad sidecar, onnxruntime refusing the graph
        return f"{type(exc).__name__}: {exc}"
    return est


@dataclass
class _Acc:
    """Per-estimator accumulator of body-frame angle errors, timing and failures."""

    errs_deg: list[tuple[float, float, float]] = field(default_factory=list)
    t_err_m: list[float] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    pairs: int = 0
    failures: int = 0

    def add(self, T_est: F64, T_true: F64, ms: float, ok: bool) -> None:
        self.pairs += 1
        self.ms.append(ms)
        if not ok:
            self.failures += 1
            return
        self.errs_deg.append(angle_errors_deg(_to_body(T_est), _to_body(T_true)))
        self.t_err_m.append(float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])))

    def summary(self) -> dict[str, Any]:
        e = np.array(self.errs_deg) if self.errs_deg else np.full((1, 3), np.nan)
        return {
            "roll_deg": _r(float(np.mean(e[:, 0]))),
            "pitch_deg": _r(float(np.mean(e[:, 1]))),
            "yaw_deg": _r(float(np.mean(e[:, 2]))),
            "max_deg": _r(float(np.max(e))),
            "trans_err_mm": _r(1e3 * float(np.mean(self.t_err_m)) if self.t_err_m else float("nan")),
            "ms_per_frame": _r(float(np.median(self.ms)) if self.ms else float("nan"), 2),
            "pairs": self.pairs,
            "failures": self.failures,
        }


def _r(x: float, nd: int = 5) -> float | None:
    return None if not math.isfinite(x) else round(x, nd)


_T_BC = T_body_cam_forward()
_T_CB = np.linalg.inv(_T_BC)


def _to_body(T_prev_curr_cam: F64) -> F64:
    return _T_BC @ T_prev_curr_cam @ _T_CB


def evaluate_sequences(
    cfg: EvalConfig,
    estimators: dict[str, RelativePoseEstimator],
    progress: Callable[[int], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run every estimator (and the UKF on the classical output) over the held-out sequences."""
    want_ukf = "ukf" in cfg.estimators
    if cfg.n_frames < (4 if want_ukf else 2):
        raise ValueError(
            f"n_frames must be >= {4 if want_ukf else 2} (the IMU spline needs 4), is {cfg.n_frames}"
        )
    accs = {name: _Acc() for name in estimators}
    if want_ukf:
        accs["ukf"] = _Acc()
    classical = estimators.get("classical")
    if want_ukf and classical is None:
        classical = ClassicalOdometry()  # the UKF needs odometry even when the row is not asked for
    noise = DepthNoise(
        seed=cfg.seed, sigma_mm_at_1m=cfg.depth_sigma_mm_at_1m, invalid_fraction=cfg.depth_invalid_fraction
    )
    for s in range(cfg.n_sequences):
        scene = RoomScene(EVAL_ROOM_SEED0 + s, size_m=cfg.room_size_m)
        rng = np.random.default_rng([cfg.seed, s])
        poses = random_trajectory(rng, cfg.n_frames, cfg.fps, scene=scene)
        for est in estimators.values():
            est.reset()
        if classical is not None and "classical" not in estimators:
            classical.reset()
        ukf = None
        if want_ukf:
            T_wb = poses @ _T_CB
            imu = imu_from_poses(
                T_wb,
                cfg.fps,
                cfg.imu_rate_hz,
                rng,
                cfg.imu_noise,
                gyro_bias_radps=rng.normal(0.0, 0.002, 3),
                accel_bias_mps2=rng.normal(0.0, 0.03, 3),
            )
            ukf = VisualInertialUkf(_T_BC, cfg.imu_noise)
            ukf.initialize(T_wb[0], imu.v_world_mps[0])
            t_now = 0.0
        prev: RgbdFrame | None = None
        for k in range(cfg.n_frames):
            color, depth = scene.render(
                poses[k], cfg.intrinsics, depth_noise=noise, noise_key=s * 100_000 + k
            )
            curr = RgbdFrame(k, color, depth, poses[k].copy())
            if prev is not None:
                T_true = relative_pose(prev.T_world_cam, curr.T_world_cam)
                results: dict[str, RelativePose] = {}
                for name, est in estimators.items():
                    t0 = time.perf_counter()
                    r = est.estimate(prev, curr, cfg.intrinsics)
                    ms = (time.perf_counter() - t0) * 1e3
                    results[name] = r
                    accs[name].add(r.T_prev_curr, T_true, ms, r.ok)
                if ukf is not None and classical is not None:
                    t0 = time.perf_counter()
                    if "classical" in results:
                        r = results["classical"]
                        vo_ms = accs["classical"].ms[-1]
                    else:
                        r = classical.estimate(prev, curr, cfg.intrinsics)
                        vo_ms = (time.perf_counter() - t0) * 1e3
                    t1 = time.perf_counter()
                    t_k = k / cfg.fps
                    while t_now < t_k - 1e-12:
                        i = imu.sample_index(t_now)
                        dt = min((i + 1) * imu.dt_s, t_k) - t_now
                        ukf.predict_imu(imu.gyro_radps[i], imu.accel_mps2[i], dt)
                        t_now += dt
                    if r.ok and r.covariance_6x6 is not None:
                        ukf.update_relative(r.T_prev_curr, r.covariance_6x6)
                        T_fused = ukf.last_T_prev_curr
                    else:
                        T_fused = ukf.skip_relative()
                    ms = vo_ms + (time.perf_counter() - t1) * 1e3
                    accs["ukf"].add(T_fused, T_true, ms, True)
            prev = curr
            if progress is not None:
                progress(1)
    return {name: acc.summary() for name, acc in accs.items()}


def run_evaluation(
    cfg: EvalConfig,
    out_dir: Path | None = None,
    progress: Callable[[int], None] | None = None,
    estimators: dict[str, RelativePoseEstimator] | None = None,
) -> dict[str, Any]:
    """The whole evaluation as one JSON-able dict (and a PNG under ``out_dir`` when given)."""
    missing: dict[str, str] = {}
    if estimators is None:
        estimators = {}
        for name in cfg.estimators:
            if name == "ukf":
                continue
            est = make_estimator(name)
            if isinstance(est, str):
                missing[name] = est
            else:
                estimators[name] = est
    t0 = time.perf_counter()
    rows = evaluate_sequences(cfg, estimators, progress)
    out: dict[str, Any] = {
        "per_frame_pair": {
            "metric": (
                "mean |error| of the relative pose between consecutive frames (body axes, degrees); "
                "NOT the paper's metric (the paper's is the attitude along a 10-minute flight, see "
                "flight_level), so no paper comparison is made on these"
            ),
            "comparable_with_paper": False,
            "rows": {name: rows.get(name) for name in cfg.estimators},
        }
    }
    out["missing"] = sorted(missing)
    out["missing_reasons"] = missing
    if cfg.flights is not None:
        fl_ests = {n: e for n, e in estimators.items()}
        fl_dir = None if out_dir is None else out_dir / "flights"
        out["flight_level"] = evaluate_flights(cfg.flights, fl_ests, fl_dir, progress)
        out["beats_paper_like_for_like"] = {
            name: {"paper_row": c["like_for_like_paper_row"], "beats": c["beats_like_for_like"]}
            for name, c in out["flight_level"]["comparison"].items()
            if "beats_like_for_like" in c
        }
    else:
        out["flight_level"] = None
        out["beats_paper_like_for_like"] = {}
    flight: FlightResult | None = None
    if cfg.flight is not None:
        flight = fly_path(cfg.flight, progress=progress)
        out["path_max_dev_m"] = round(flight.max_dev_m, 4)
        out["path_mean_dev_m"] = round(flight.mean_dev_m, 4)
        out["path_floor_max_dev_m"] = PATH_MAX_DEV_FLOOR_M
        out["path_ok"] = flight.max_dev_m <= PATH_MAX_DEV_FLOOR_M
        out["flight"] = {
            "side_m": cfg.flight.side_m,
            "speed_mps": cfg.flight.speed_mps,
            "altitude_m": cfg.flight.altitude_m,
            "duration_s": round(float(flight.t_s[-1]), 2),
            "frames": flight.frames,
            "est_max_err_m": round(flight.max_est_err_m, 4),
            "est_mean_err_m": round(flight.mean_est_err_m, 4),
            "vo_failures": flight.vo_failures,
            "ukf_rejected": flight.ukf_rejected,
            "ukf_resets": flight.ukf_resets,
            "ms_per_frame_vo": round(flight.ms_per_frame_vo, 2),
            "ms_per_frame_ukf": round(flight.ms_per_frame_ukf, 2),
        }
    else:
        out["path_max_dev_m"] = None
        out["path_mean_dev_m"] = None
    out["config"] = {
        "n_sequences": cfg.n_sequences,
        "n_frames": cfg.n_frames,
        "fps": cfg.fps,
        "imu_rate_hz": cfg.imu_rate_hz,
        "resolution": [cfg.intrinsics.width, cfg.intrinsics.height],
        "room_seeds": [EVAL_ROOM_SEED0 + s for s in range(cfg.n_sequences)],
        "seed": cfg.seed,
        "depth_noise": {
            "sigma_mm_at_1m": cfg.depth_sigma_mm_at_1m,
            "invalid_fraction": cfg.depth_invalid_fraction,
        },
        "imu_noise": asdict(cfg.imu_noise),
    }
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        png = out_dir / "vo_eval.png"
        plot(out, flight, png)
        out["png"] = str(png)
    return out


def progress_total(cfg: EvalConfig) -> int:
    """Number of progress ticks ``run_evaluation`` makes (frames rendered)."""
    n = cfg.n_sequences * cfg.n_frames
    if cfg.flights is not None:
        fc = cfg.flights.flight
        n += cfg.flights.n_flights * len(range(0, round(fc.duration_s * fc.rate_hz), fc.frame_every))
    if cfg.flight is not None:
        from flightd.vo.flightsim import PathReference, square_path

        f = cfg.flight
        ref = PathReference(
            square_path(f.center_ne_m, f.side_m, f.altitude_m), f.speed_mps, f.ref_accel_mps2, f.hold_s
        )
        n += int(ref.duration_s * f.fps)
    return n


def plot(result: dict[str, Any], flight: FlightResult | None, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    ax = axes[0]
    pair_rows = result["per_frame_pair"]["rows"]
    # No paper figures here: the paper's are flight-level (integrated attitude), not per pair.
    rows = [(n, pair_rows[n]) for n in ALL_ESTIMATORS if pair_rows.get(n)]
    keys = ("roll_deg", "pitch_deg", "yaw_deg")
    x = np.arange(len(rows))
    for j, key in enumerate(keys):
        vals = [row[key] if row[key] is not None else 0.0 for _, row in rows]
        ax.bar(x + (j - 1) * 0.27, vals, 0.27, label=key.replace("_deg", ""))
    ax.set_xticks(x, [n for n, _ in rows], rotation=20)
    ax.set_yscale("log")
    ax.set_ylabel("mean |error| of frame-to-frame rotation, deg")
    ax.set_title("per frame pair: relative pose error (not the paper's metric)")
    ax.legend()
    if result.get("missing"):
        ax.text(
            0.01,
            0.98,
            "missing: " + ", ".join(result["missing"]),
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )
    ax = axes[1]
    if flight is not None:
        w = flight.waypoints_m
        ax.plot(w[:, 1], w[:, 0], "k--", lw=1.5, label="specified path")
        ax.plot(flight.p_true_m[:, 1], flight.p_true_m[:, 0], "C0", lw=1.2, label="flown (true)")
        ax.plot(flight.p_est_m[:, 1], flight.p_est_m[:, 0], "C1", lw=0.8, alpha=0.8, label="UKF estimate")
        ax.set_aspect("equal")
        ax.set_xlabel("east, m")
        ax.set_ylabel("north, m")
        ax.set_title(
            f"GPS-denied path following: max dev {flight.max_dev_m * 100:.1f} cm, mean {flight.mean_dev_m * 100:.1f} cm"
        )
        ax.legend(fontsize=8)
    else:
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def with_overrides(cfg: EvalConfig, **kw: Any) -> EvalConfig:
    """``dataclasses.replace`` that ignores None values (CLI flags left unset)."""
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
