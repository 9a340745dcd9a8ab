"""Flight-level evaluation: the paper's metric on the INTEGRATED attitude over long flights.

The paper (Fig. 9) reports "the average error of roll, pitch and yaw angle during a 10-minute
flight": the attitude each method estimates along the whole flight against the true attitude, so
frame-to-frame errors add up. ``flightd.vo.evaluate`` measures the error of each frame-to-frame
relative pose instead, which is a different, much smaller quantity.

Here every estimator flies the same simulated flights (``flightd.vo.longflight``, held-out rooms
``FLIGHT_ROOM_SEED0 + i``). Rows:

- ``<estimator>``: visual odometry alone, no IMU. The attitude is the chain of the relative poses
  from the true initial pose, T_world_cam[k] = T_world_cam[k-1] T_prev_curr[k]; a failed pair adds
  no motion.
- ``ukf_<estimator>``: the visual-inertial UKF (``flightd.vo.ukf``) fusing the simulated IMU with
  that estimator's relative poses; the attitude is the filter's after each camera frame.
- ``imu_only``: the same UKF with no camera update (gyro integration, for reference).

Metric (``attitude_errors_deg``): per frame, |roll_est - roll_true|, |pitch_est - pitch_true|,
|yaw_est - yaw_true| of the body FRD attitude in world NED (Z-Y-X Euler angles, differences wrapped to
±180°), averaged over every camera frame of the flight, then over the flights (equal lengths).

evo (``evo_metrics``): ATE after SE(3) alignment, RPE per 1 m and per 10 frames and per-axis
rotation errors, computed by evo's Python API on the body trajectories, which are also written as
TUM files (``gt.txt`` and ``<row>.txt`` per flight) so ``evo_ape tum gt.txt est.txt -a`` reruns it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightd.vo.dataset import SEVEN_SCENES, Intrinsics, RgbdFrame
from flightd.vo.estimator import RelativePose, RelativePoseEstimator
from flightd.vo.longflight import LongFlight, LongFlightConfig, imu_for_flight, long_flight
from flightd.vo.synth import DepthNoise, RoomScene, T_body_cam_forward
from flightd.vo.ukf import ImuNoise, KeyframeFusion, VisualInertialUkf

__all__ = [
    "FLIGHT_ROOM_SEED0",
    "PAPER_FLIGHT_DEG",
    "FlightEvalConfig",
    "FlightRun",
    "attitude_errors_deg",
    "evaluate_flights",
    "evo_metrics",
    "paper_comparison",
    "write_tum",
]

F64 = NDArray[np.float64]

FLIGHT_ROOM_SEED0 = 30_000  # held out: the learned models train on rooms 1000+ and validate on 9000+
# The paper's Fig. 9: mean absolute roll / pitch / yaw error during a 10-minute flight, degrees.
PAPER_FLIGHT_DEG = {
    "paper_vbpet": (0.07, 0.18, 0.31),
    "paper_ukf": (0.19, 0.34, 0.47),
    "paper_deepvo": (0.20, 0.31, 0.54),
}
_AXES = ("roll_deg", "pitch_deg", "yaw_deg")
_T_BC = T_body_cam_forward()
_T_CB = np.linalg.inv(_T_BC)

# What each row is, against the paper's rows. "metric" is always the paper's; "inputs" says whether
# the row sees what the paper's method sees (monocular RGB for VbPET and DeepVO).
ROW_INPUTS = {
    "classical": ("RGB + sensor depth (features + PnP, frame to frame), no IMU", None),
    "classical_kf": ("RGB + sensor depth (features + PnP against keyframes), no IMU", None),
    "learned": ("RGB + sensor depth (VbPET-style RGB-D network), no IMU", None),
    "learned_no_aug": ("RGB + sensor depth (VbPET-style RGB-D network, no augmentation), no IMU", None),
    "vbpet_mono": ("monocular RGB (VbPET-style: ACMix + 4/2/1 SPP), no IMU", "paper_vbpet"),
    "deepvo_mono": ("monocular RGB (DeepVO-style CNN + LSTM), no IMU", "paper_deepvo"),
    "imu_only": ("IMU only (UKF, no camera update)", None),
}


def _row_inputs(row: str) -> tuple[str, str | None]:
    if row.startswith("ukf_"):
        base, _ = ROW_INPUTS.get(row[4:], (row[4:], None))
        # The paper does not say what its UKF fuses; an IMU with visual odometry is the usual set-up.
        return f"UKF: IMU + {base.split(', no IMU')[0]}", "paper_ukf"
    return ROW_INPUTS.get(row, (row, None))


@dataclass(frozen=True)
class FlightEvalConfig:
    n_flights: int = 3
    flight: LongFlightConfig = field(default_factory=LongFlightConfig)
    intrinsics: Intrinsics = field(default_factory=lambda: SEVEN_SCENES.scaled(0.5))  # 320x240
    room_size_m: tuple[float, float, float] = (8.0, 6.0, 3.0)
    seed: int = 0  # trajectories, IMU noise and biases, depth noise
    depth_sigma_mm_at_1m: float = 1.5
    depth_invalid_fraction: float = 0.02
    fuse: tuple[str, ...] = ("classical", "vbpet_mono")  # estimators with a UKF row
    imu_only: bool = True
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    gyro_bias_sigma_radps: float = 0.002
    accel_bias_sigma_mps2: float = 0.03
    # Every row starts at the true initial pose, so the filter is told its attitude is known (to a
    # numerical floor). Global yaw is unobservable from relative poses and an IMU: a wider prior
    # never shrinks, and the filter keeps trading velocity noise into a yaw it believes uncertain
    # (with perfect relative poses and a 1 deg prior, yaw wandered by up to 1.8 deg in 3 minutes).
    init_sigma_att_rad: float = 1e-4

    def room_seed(self, i: int) -> int:
        return FLIGHT_ROOM_SEED0 + i

    def trajectory_seed(self, i: int) -> list[int]:
        return [self.seed, 7_000 + i]


@dataclass
class FlightRun:
    """One flight: the true body poses at the camera frames and every row's estimate."""

    index: int
    room_seed: int
    t_s: F64
    T_true: F64  # (N, 4, 4) T_world_body
    T_est: dict[str, F64]  # row -> (N, 4, 4)
    ms: dict[str, list[float]]
    failures: dict[str, int]
    rejected: dict[str, int]
    wall_s: float = 0.0


def euler_batch(T: F64) -> F64:
    """(N, 3) roll, pitch, yaw (rad) of (N, 4, 4) or (N, 3, 3), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = np.asarray(T)[:, :3, :3]
    pitch = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)


def attitude_errors_deg(T_est: F64, T_true: F64) -> F64:
    """(N, 3) |Δroll|, |Δpitch|, |Δyaw| in degrees, each difference wrapped to [-180, 180)."""
    d = euler_batch(T_est) - euler_batch(T_true)
    d = (d + math.pi) % (2 * math.pi) - math.pi
    return np.abs(np.degrees(d))


def _estimate_timed(
    est: RelativePoseEstimator, prev: RgbdFrame, curr: RgbdFrame, intr: Intrinsics
) -> tuple[RelativePose, float]:
    t0 = time.perf_counter()
    r = est.estimate(prev, curr, intr)
    return r, (time.perf_counter() - t0) * 1e3


def run_flight(
    cfg: FlightEvalConfig,
    i: int,
    estimators: dict[str, RelativePoseEstimator],
    progress: Callable[[int], None] | None = None,
) -> FlightRun:
    t_start = time.perf_counter()
    scene = RoomScene(cfg.room_seed(i), size_m=cfg.room_size_m)
    rng = np.random.default_rng(cfg.trajectory_seed(i))
    flight: LongFlight = long_flight(scene, rng, cfg.flight)
    imu = imu_for_flight(
        flight,
        rng,
        cfg.imu_noise,
        gyro_bias_radps=rng.normal(0.0, cfg.gyro_bias_sigma_radps, 3),
        accel_bias_mps2=rng.normal(0.0, cfg.accel_bias_sigma_mps2, 3),
    )
    noise = DepthNoise(
        seed=cfg.seed * 1000 + i,
        sigma_mm_at_1m=cfg.depth_sigma_mm_at_1m,
        invalid_fraction=cfg.depth_invalid_fraction,
    )
    idx = flight.frame_indices
    n = len(idx)
    T_true = flight.T_world_body[idx]
    T_cam_true = T_true @ _T_BC
    fused = [e for e in cfg.fuse if e in estimators]
    ukfs: dict[str, VisualInertialUkf] = {}
    kf_fusion: dict[str, KeyframeFusion] = {}
    for name in [*(f"ukf_{e}" for e in fused), *(["imu_only"] if cfg.imu_only else [])]:
        u = VisualInertialUkf(_T_BC, cfg.imu_noise)
        u.initialize(T_true[0], flight.v_world_mps[0], sigma_att_rad=cfg.init_sigma_att_rad)
        ukfs[name] = u
        if name.startswith("ukf_") and getattr(estimators[name[4:]], "keyframes", False):
            kf_fusion[name] = KeyframeFusion(u)  # clone held at the keyframe
            kf_fusion[name].start(0)
    rows = [*estimators, *ukfs]
    T_est = {r: np.empty((n, 4, 4)) for r in rows}
    for r in rows:
        T_est[r][0] = T_true[0]
    T_cam_est = {e: T_cam_true[0].copy() for e in estimators}
    ms: dict[str, list[float]] = {r: [] for r in rows}
    failures = dict.fromkeys(rows, 0)
    rejected = dict.fromkeys(rows, 0)
    for est in estimators.values():
        est.reset()
    fe = cfg.flight.frame_every
    prev: RgbdFrame | None = None
    for k in range(n):
        color, depth = scene.render(T_cam_true[k], cfg.intrinsics, depth_noise=noise, noise_key=k)
        curr = RgbdFrame(k, color, depth, T_cam_true[k].copy())
        if prev is not None:
            results: dict[str, RelativePose] = {}
            for name, est in estimators.items():
                r, dt_ms = _estimate_timed(est, prev, curr, cfg.intrinsics)
                results[name] = r
                ms[name].append(dt_ms)
                if r.ok:
                    T_cam_est[name] = T_cam_est[name] @ r.T_prev_curr
                else:
                    failures[name] += 1
                T_est[name][k] = T_cam_est[name] @ _T_CB
            for name, u in ukfs.items():
                t0 = time.perf_counter()
                for s in range((k - 1) * fe, k * fe):
                    u.predict_imu(imu.gyro_radps[s], imu.accel_mps2[s], imu.dt_s)
                r = results.get(name[4:]) if name.startswith("ukf_") else None
                kff = kf_fusion.get(name)
                if kff is not None and r is not None:
                    fused_ok = kff.update(k, r)
                    if fused_ok is None:
                        failures[name] += 1
                    elif not fused_ok:
                        rejected[name] += 1
                elif r is not None and r.ok and r.covariance_6x6 is not None:
                    if not u.update_relative(r.T_prev_curr, r.covariance_6x6):
                        rejected[name] += 1
                else:
                    if r is not None:
                        failures[name] += 1
                    u.skip_relative()
                ms[name].append((time.perf_counter() - t0) * 1e3)
                T_est[name][k] = u.state().T_world_body
        prev = curr
        if progress is not None:
            progress(1)
    return FlightRun(
        i,
        cfg.room_seed(i),
        idx / cfg.flight.rate_hz,
        T_true,
        T_est,
        ms,
        failures,
        rejected,
        time.perf_counter() - t_start,
    )


def _run_key(cfg: FlightEvalConfig, i: int, estimators: dict[str, RelativePoseEstimator]) -> str:
    # Model sidecars (training record included) tell a retrained model from the cached one.
    models = {
        n: hashlib.sha1(json.dumps(getattr(e, "meta", None), sort_keys=True).encode()).hexdigest()
        for n, e in estimators.items()
    }
    # Which rows a group adds (fuse, imu_only) and how many flights are asked for do not change a
    # flight, so they are not part of its key.
    base = replace(cfg, fuse=(), imu_only=False, n_flights=0)
    return json.dumps([repr(base), i, models], sort_keys=True)


def _load_run(
    path: Path, cfg: FlightEvalConfig, i: int, estimators: dict[str, RelativePoseEstimator]
) -> FlightRun | None:
    """The stored run at ``path`` if its estimators are all in ``estimators`` and its key matches."""
    d = np.load(path, allow_pickle=False)
    meta = json.loads(str(d["meta"]))
    group = meta["estimators"]
    if not all(n in estimators for n in group):
        return None
    if str(d["key"]) != _run_key(cfg, i, {n: estimators[n] for n in group}):
        return None
    rows = meta["rows"]
    return FlightRun(
        i,
        cfg.room_seed(i),
        d["t_s"],
        d["T_true"],
        {r: d[f"T_{r}"] for r in rows},
        {r: list(d[f"ms_{r}"]) for r in rows},
        meta["failures"],
        meta["rejected"],
        float(meta["wall_s"]),
    )


def _save_run(path: Path, run: FlightRun, key: str, group: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = list(run.T_est)
    meta = {
        "estimators": group,
        "rows": rows,
        "failures": run.failures,
        "rejected": run.rejected,
        "wall_s": run.wall_s,
    }
    arrays = {f"T_{r}": run.T_est[r] for r in rows} | {f"ms_{r}": np.asarray(run.ms[r]) for r in rows}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, key=key, meta=json.dumps(meta), t_s=run.t_s, T_true=run.T_true, **arrays)
    tmp.replace(path)


def run_flight_cached(
    cfg: FlightEvalConfig,
    i: int,
    estimators: dict[str, RelativePoseEstimator],
    out_dir: Path | None,
    progress: Callable[[int], None] | None = None,
) -> FlightRun:
    """``run_flight``, stored as ``out_dir/flight_<i>/run_<estimators>.npz``.

    Stored runs of any subsets of ``estimators`` with the same settings and models are read back
    and merged (flights and estimator groups can be flown by separate processes); only the
    estimators none of them covers are flown.
    """
    if out_dir is None:
        return run_flight(cfg, i, estimators, progress)
    folder = out_dir / f"flight_{i}"
    parts: list[FlightRun] = []
    covered: set[str] = set()
    for path in sorted(folder.glob("run_*.npz")) if folder.is_dir() else []:
        if path.name.endswith(".tmp.npz"):
            continue
        got = _load_run(path, cfg, i, estimators)
        if got is not None and not set(got.T_est) <= covered:
            parts.append(got)
            covered |= set(got.T_est)
    todo = {n: e for n, e in estimators.items() if n not in covered}
    if todo or not parts:
        run = run_flight(cfg, i, todo, progress)
        _save_run(folder / f"run_{'+'.join(todo) or 'none'}.npz", run, _run_key(cfg, i, todo), list(todo))
        parts.append(run)
    merged = parts[0]
    for extra in parts[1:]:
        for r in extra.T_est:
            if r not in merged.T_est:
                merged.T_est[r] = extra.T_est[r]
                merged.ms[r] = extra.ms[r]
                merged.failures[r] = extra.failures[r]
                merged.rejected[r] = extra.rejected[r]
        merged.wall_s += extra.wall_s
    return merged


# -- evo ------------------------------------------------------------------------------------------


def _evo_traj(t_s: F64, T: F64) -> Any:
    from evo.core.trajectory import PoseTrajectory3D

    from flightd.vo.poses import matrix_to_quat

    q = np.stack([matrix_to_quat(M[:3, :3]) for M in T])
    return PoseTrajectory3D(
        positions_xyz=T[:, :3, 3].copy(), orientations_quat_wxyz=q, timestamps=np.asarray(t_s, float)
    )


def write_tum(path: Path, t_s: F64, T: F64) -> None:
    """TUM trajectory file (timestamp x y z qx qy qz qw) written by evo."""
    from evo.tools import file_interface

    file_interface.write_tum_trajectory_file(str(path), _evo_traj(t_s, T))


def evo_metrics(t_s: F64, T_ref: F64, T_est: F64) -> dict[str, float | None]:
    """evo's ATE (SE(3)-aligned), RPE per 1 m and per 10 frames, and per-axis attitude errors.

    Per-axis errors use evo's ``get_orientations_euler`` ("sxyz": roll, pitch, yaw for world NED /
    body FRD) on the unaligned trajectories, which start at the same pose (the paper's metric), and
    again after the SE(3) alignment.
    """
    from evo.core import metrics
    from evo.core.geometry import GeometryException
    from evo.core.units import Unit

    ref = _evo_traj(t_s, T_ref)
    est = _evo_traj(t_s, T_est)
    out: dict[str, float | None] = {}

    def per_axis(a: Any, b: Any, tag: str) -> None:
        d = a.get_orientations_euler("sxyz") - b.get_orientations_euler("sxyz")
        d = np.abs(np.degrees((d + math.pi) % (2 * math.pi) - math.pi))
        for j, ax in enumerate(("roll", "pitch", "yaw")):
            out[f"{tag}{ax}_deg_mean"] = float(np.mean(d[:, j]))

    per_axis(est, ref, "")
    stat = metrics.StatisticsType
    aligned = copy.deepcopy(est)
    try:
        aligned.align(ref, correct_scale=False)
    except GeometryException:  # a straight-line flight leaves the rotation undetermined
        for k in ("aligned_roll_deg_mean", "aligned_pitch_deg_mean", "aligned_yaw_deg_mean"):
            out[k] = None
        for k in ("ate_rmse_m", "ate_mean_m", "ate_max_m", "ate_rot_rmse_deg"):
            out[k] = None
    else:
        per_axis(aligned, ref, "aligned_")
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, aligned))
        out["ate_rmse_m"] = float(ape.get_statistic(stat.rmse))
        out["ate_mean_m"] = float(ape.get_statistic(stat.mean))
        out["ate_max_m"] = float(ape.get_statistic(stat.max))
        ape_rot = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
        ape_rot.process_data((ref, aligned))
        out["ate_rot_rmse_deg"] = float(ape_rot.get_statistic(stat.rmse))
    for tag, delta, unit in (("1m", 1.0, Unit.meters), ("10f", 10, Unit.frames)):
        for rel, key, scale in (
            (metrics.PoseRelation.translation_part, "trans_rmse_m", 1.0),
            (metrics.PoseRelation.rotation_angle_deg, "rot_rmse_deg", 1.0),
        ):
            rpe = metrics.RPE(rel, delta=delta, delta_unit=unit, all_pairs=False)
            try:
                rpe.process_data((ref, est))
            except metrics.MetricsException:  # shorter than the delta
                out[f"rpe_{tag}_{key}"] = None
                continue
            out[f"rpe_{tag}_{key}"] = float(rpe.get_statistic(stat.rmse)) * scale
    return out


# -- aggregation ----------------------------------------------------------------------------------


def paper_comparison(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per row: its inputs, which paper row it is like-for-like with (or None), and at-or-below flags.

    Every flight-level row uses the paper's metric; "like_for_like" also needs the paper method's
    inputs. The beats flag is only set on like-for-like rows; the others get the plain comparison
    under "at_or_below" so nothing is hidden.
    """
    out: dict[str, Any] = {}
    for name, row in rows.items():
        inputs, paper_row = _row_inputs(name)
        vals = [row.get(a) for a in _AXES]
        ok = all(v is not None for v in vals)
        at_or_below = {
            p: bool(ok and all(v <= f for v, f in zip(vals, fl, strict=True)))  # type: ignore[operator]
            for p, fl in PAPER_FLIGHT_DEG.items()
        }
        entry: dict[str, Any] = {
            "inputs": inputs,
            "metric_same_as_paper": True,
            "like_for_like_paper_row": paper_row,
            "at_or_below": at_or_below,
        }
        if paper_row is not None:
            entry["beats_like_for_like"] = at_or_below[paper_row]
        out[name] = entry
    return out


def _mean_or_none(xs: list[float | None]) -> float | None:
    vals = [x for x in xs if x is not None]
    return round(float(np.mean(vals)), 5) if vals and len(vals) == len(xs) else None


def summarize(runs: list[FlightRun], out_dir: Path | None) -> dict[str, Any]:
    rows: dict[str, dict[str, Any]] = {}
    names = list(runs[0].T_est)
    for name in names:
        per_flight = []
        evos = []
        for run in runs:
            e = attitude_errors_deg(run.T_est[name], run.T_true)
            final = e[-1]
            per_flight.append(
                {
                    "room_seed": run.room_seed,
                    **{a: round(float(np.mean(e[:, j])), 5) for j, a in enumerate(_AXES)},
                    **{f"final_{a}": round(float(final[j]), 4) for j, a in enumerate(_AXES)},
                    "failures": run.failures[name],
                    "rejected": run.rejected[name],
                }
            )
            evos.append(evo_metrics(run.t_s, run.T_true, run.T_est[name]))
            if out_dir is not None:
                d = out_dir / f"flight_{run.index}"
                d.mkdir(parents=True, exist_ok=True)
                write_tum(d / f"{name}.txt", run.t_s, run.T_est[name])
        all_ms = [m for run in runs for m in run.ms[name]]
        rows[name] = {
            **{a: round(float(np.mean([f[a] for f in per_flight])), 5) for a in _AXES},
            **{f"{a}_spread": round(float(np.std([f[a] for f in per_flight])), 5) for a in _AXES},
            "evo": {k: _mean_or_none([e[k] for e in evos]) for k in evos[0]},
            "ms_per_frame": round(float(np.median(all_ms)), 2) if all_ms else None,
            "per_flight": per_flight,
        }
    if out_dir is not None:
        for run in runs:
            write_tum(out_dir / f"flight_{run.index}" / "gt.txt", run.t_s, run.T_true)
    return rows


def evaluate_flights(
    cfg: FlightEvalConfig,
    estimators: dict[str, RelativePoseEstimator],
    out_dir: Path | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Fly every flight through every estimator; the flight-level JSON section.

    With ``out_dir``, a flight already flown by ``run_flight_cached`` with the same configuration
    and estimators is read back instead of flown again (flights can run as separate processes).
    """
    t0 = time.perf_counter()
    runs = [run_flight_cached(cfg, i, estimators, out_dir, progress) for i in range(cfg.n_flights)]
    wall = time.perf_counter() - t0
    flown_wall = sum(r.wall_s for r in runs)
    rows = summarize(runs, out_dir)
    n_frames = len(runs[0].t_s)
    out: dict[str, Any] = {
        "metric": (
            "mean |error| of the integrated roll / pitch / yaw (body FRD in world NED, Z-Y-X Euler "
            "angles) over every camera frame of each flight, mean over the flights; the paper's "
            "Fig. 9 metric"
        ),
        "comparable_with_paper": (
            "every row uses the paper's metric; inputs match the paper's method only for vbpet_mono "
            "(paper_vbpet: monocular RGB), deepvo_mono (paper_deepvo) and the ukf_* rows (paper_ukf; "
            "the paper does not state its UKF's inputs); classical, classical_kf, learned, "
            "learned_no_aug use sensor depth and imu_only no camera, so they have no like-for-like paper row. The "
            "flights are simulated rooms, not the paper's paper-drone flights"
        ),
        "rows": rows,
        "paper_deg": {k: dict(zip(_AXES, v, strict=True)) for k, v in PAPER_FLIGHT_DEG.items()},
        "comparison": paper_comparison(rows),
        "flights": [
            {"index": r.index, "room_seed": r.room_seed, "trajectory_seed": cfg.trajectory_seed(r.index)}
            for r in runs
        ],
        "config": {
            "n_flights": cfg.n_flights,
            "duration_s": cfg.flight.duration_s,
            "camera_fps_evaluated": cfg.flight.fps,
            "frame_rate_note": (
                f"frames every {cfg.flight.frame_every} IMU samples ({cfg.flight.fps:g} fps): a 30 fps camera "
                "subsampled to bound the evaluation cost on a shared machine; the "
                "RGB-D learned models were trained on 30 fps pairs, the monocular ones on 15 fps "
                "pairs, so both see larger motions per pair here than in training"
            ),
            "frames_per_flight": n_frames,
            "imu_rate_hz": cfg.flight.rate_hz,
            "resolution": [cfg.intrinsics.width, cfg.intrinsics.height],
            "seed": cfg.seed,
            "fuse": [e for e in cfg.fuse if e in estimators],
            "flight": asdict(cfg.flight),
            "imu_noise": asdict(cfg.imu_noise),
            "depth_noise": {
                "sigma_mm_at_1m": cfg.depth_sigma_mm_at_1m,
                "invalid_fraction": cfg.depth_invalid_fraction,
            },
        },
        "wall_s": round(wall, 1),
        "flight_wall_s": [round(r.wall_s, 1) for r in runs],
        "wall_s_per_flight_minute": round(flown_wall / cfg.n_flights / (cfg.flight.duration_s / 60.0), 1),
    }
    if out_dir is not None:
        out["tum_dir"] = str(out_dir)
        out["evo_commands"] = [
            f"evo_ape tum {out_dir}/flight_0/gt.txt {out_dir}/flight_0/<row>.txt -a",
            f"evo_rpe tum {out_dir}/flight_0/gt.txt {out_dir}/flight_0/<row>.txt -d 1 -u m",
            f"evo_rpe tum {out_dir}/flight_0/gt.txt {out_dir}/flight_0/<row>.txt -d 10 -u f",
        ]
        png = out_dir / "vo_flight_attitude.png"
        plot_attitude(runs, png)
        out["png"] = str(png)
    return out


def plot_attitude(runs: list[FlightRun], png: Path) -> None:
    """Attitude error over time per row (mean over the flights), the paper's figures beside only
    the rows that are like-for-like with them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(12, 10), sharex=True)
    t = runs[0].t_s / 60.0
    names = list(runs[0].T_est)
    for c, name in enumerate(names):
        e = np.mean([attitude_errors_deg(r.T_est[name], r.T_true) for r in runs], axis=0)
        _, paper_row = _row_inputs(name)
        for j, ax in enumerate(axes):
            ax.plot(t, np.maximum(e[:, j], 1e-4), color=f"C{c}", lw=1.0, label=name)
            if paper_row is not None:
                v = PAPER_FLIGHT_DEG[paper_row][j]
                ax.axhline(v, color=f"C{c}", ls="--", lw=0.8, label=f"{paper_row} (for {name})")
    for j, ax in enumerate(axes):
        ax.set_yscale("log")
        ax.set_ylabel(f"|{_AXES[j][:-4]} error|, deg")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(
        f"integrated attitude error, mean over {len(runs)} simulated flights "
        "(dashed: the paper's figure, drawn only beside the like-for-like row)"
    )
    axes[-1].set_xlabel("flight time, min")
    axes[0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
