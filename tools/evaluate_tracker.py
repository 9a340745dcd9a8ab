"""Tracker evaluation in the style of thesis 4.2: mean estimate error per update method and gate at
1 / 2 / 3 m, on synthetic detection streams with blob-detector outliers.

    .venv/bin/python tools/evaluate_tracker.py                          # table on stdout
    .venv/bin/python tools/evaluate_tracker.py --plot out/tracker_eval.png --json out/tracker_eval.json
    .venv/bin/python tools/evaluate_tracker.py --seeds 2 --duration 10  # quick look

Stream (deterministic from --seed): a vehicle hovering `range` in front of a wall with a slow
hand-held-like sway (translation 5-15 cm, rotation 2-6 deg), odometry at 100 Hz, detections at
10 Hz. Detector model, from the thesis's blob figures (Table 4.1): hit rate 89.7 / 81.8 / 46.2 % at
1 / 2 / 3 m, ~8.5 outliers per true detection spread over the visible wall (half width 0.5 m per
metre of range), detection noise sigma = 4 mm + 6 mm/m per axis. The odometry the tracker sees
drifts (position random walk 1 cm/sqrt(s), yaw random walk 0.2 deg/sqrt(s)) and is noisy
(position 2 mm, velocity 2 cm/s, rates 0.01 rad/s), like a VIO-fused EKF; the truth is the
undisturbed pose.

Metric: the mean distance between the estimate and the true target in the camera frame (what the
controller uses), over odometry ticks with a valid estimate; "valid" is the share of ticks with one
(after the first initialisation window). Thesis 4.2: 1.1-1.2 cm close up, ~20 cm at 3 m,
proportional to the distance; "replace" diverges with blob outliers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.geometry import q_conj, q_from_euler, q_from_rotvec, q_mul, q_rotate, q_to_rotvec
from flightd.msgs import Detections3D, Odometry, Quat, TargetPoint
from flightd.perception.extrinsics import RigExtrinsics, inv_T
from flightd.tracking import TargetTracker, TrackerConfig

RANGES_M = (1.0, 2.0, 3.0)
TP_RATE = {1.0: 0.897, 2.0: 0.818, 3.0: 0.462}  # thesis Table 4.1, blob detector
OUTLIERS_PER_TRUE = 8.5  # thesis 4.1, blob detector
OUTLIER_HALF_WIDTH_PER_M = 0.5  # visible wall half width per metre of range (~90 deg lens)
SIGMA_M, SIGMA_PER_M = 0.004, 0.006  # detection noise per axis
ODOM_HZ, DET_HZ = 100.0, 10.0
DRIFT_M_PER_SQRT_S = 0.01
YAW_DRIFT_RAD_PER_SQRT_S = math.radians(0.2)
POS_NOISE_M, VEL_NOISE_MPS, RATE_NOISE_RADPS = 0.002, 0.02, 0.01
UPDATES = ("replace", "average", "kde_average", "kalman")
GATES = ("fixed", "proportional", "mahalanobis")

T_BODY_CAM = RigExtrinsics().T_body_cam(0.0)
T_CAM_BODY = inv_T(T_BODY_CAM)


@dataclass(frozen=True)
class Sway:
    """Hand-held-like motion: per-axis sinusoids of random phase (world NED, body rates by rpy)."""

    amp_m: np.ndarray
    f_hz: np.ndarray
    phase: np.ndarray
    amp_rpy_rad: np.ndarray
    f_rot_hz: np.ndarray

    @staticmethod
    def draw(rng: np.random.Generator) -> Sway:
        return Sway(
            rng.uniform(0.05, 0.15, 3),
            rng.uniform(0.1, 0.4, 3),
            rng.uniform(0, 2 * math.pi, 6),
            np.radians(rng.uniform(2.0, 6.0, 3)),
            rng.uniform(0.1, 0.4, 3),
        )

    def offset(self, t: float) -> np.ndarray:
        """Translation away from the hover point (world NED)."""
        return self.amp_m * np.sin(2 * math.pi * self.f_hz * t + self.phase[:3])

    def p(self, t: float) -> np.ndarray:
        return self.offset(t) + np.array([0.0, 0.0, -1.5])

    def v(self, t: float) -> np.ndarray:
        return self.amp_m * 2 * math.pi * self.f_hz * np.cos(2 * math.pi * self.f_hz * t + self.phase[:3])

    def q(self, t: float) -> tuple[float, float, float, float]:
        r, p, y = self.amp_rpy_rad * np.sin(2 * math.pi * self.f_rot_hz * t + self.phase[3:])
        return q_from_euler(float(r), float(p), float(y))

    def w(self, t: float) -> np.ndarray:
        h = 1e-5  # body rates: rotvec(q(t-h)^-1 q(t+h)) / 2h
        return np.asarray(q_to_rotvec(q_mul(q_conj(self.q(t - h)), self.q(t + h)))) / (2 * h)

    def to_cam(self, t: float, p_world: np.ndarray) -> np.ndarray:
        p_body = np.asarray(q_rotate(q_conj(self.q(t)), tuple(p_world - self.p(t))))
        return T_CAM_BODY[:3, :3] @ p_body + T_CAM_BODY[:3, 3]


class DriftingOdometry:
    """What a VIO-fused EKF reports for a true trajectory: the true pose seen through a frame that
    drifts (position random walk DRIFT_M_PER_SQRT_S, yaw random walk YAW_DRIFT_RAD_PER_SQRT_S),
    plus white noise on position, velocity and body rates. Call `report` once per tick, in time
    order, every `dt_s`; it draws from `rng` (3 + 1 + 3 + 3 + 3 normals a tick, in that order)."""

    def __init__(self, rng: np.random.Generator, dt_s: float) -> None:
        self.rng = rng
        self.dt_s = dt_s
        self.drift_m = np.zeros(3)
        self.yaw_drift_rad = 0.0

    def report(self, t: float, p: np.ndarray, v: np.ndarray, q: Quat, w: np.ndarray) -> Odometry:
        rng, dt = self.rng, self.dt_s
        self.drift_m += rng.normal(0.0, DRIFT_M_PER_SQRT_S * math.sqrt(dt), 3)
        self.yaw_drift_rad += rng.normal(0.0, YAW_DRIFT_RAD_PER_SQRT_S * math.sqrt(dt))
        q_drift = q_from_rotvec(0.0, 0.0, self.yaw_drift_rad)
        # Reported pose: the true one seen through a drifting frame (T_report_true = drift, yaw).
        p_rep = np.asarray(q_rotate(q_drift, tuple(p))) + self.drift_m + rng.normal(0, POS_NOISE_M, 3)
        v_rep = np.asarray(q_rotate(q_drift, tuple(v))) + rng.normal(0, VEL_NOISE_MPS, 3)
        q_rep = q_mul(q_drift, q)
        w_rep = w + rng.normal(0, RATE_NOISE_RADPS, 3)
        return Odometry(t, tuple(p_rep), tuple(v_rep), q_rep, tuple(w_rep))  # type: ignore[arg-type]


def _point(p_cam: np.ndarray) -> TargetPoint:
    return TargetPoint((float(p_cam[0]), float(p_cam[1]), float(p_cam[2])), True, 0.0, 0.0, 1.0)


def run_one(cfg: TrackerConfig, range_m: float, seed: int, duration_s: float) -> tuple[float, float]:
    """(mean camera-frame error in m, valid share) of one stream."""
    rng = np.random.default_rng(seed)
    sway = Sway.draw(rng)
    target = sway.p(0.0) + np.array([T_BODY_CAM[0, 3] + range_m, 0.0, T_BODY_CAM[2, 3]])
    tp, half = TP_RATE[range_m], OUTLIER_HALF_WIDTH_PER_M * range_m
    sigma = SIGMA_M + SIGMA_PER_M * range_m
    tr = TargetTracker(cfg)
    dt = 1.0 / ODOM_HZ
    odometry = DriftingOdometry(rng, dt)
    every = round(ODOM_HZ / DET_HZ)
    errs: list[float] = []
    valid = ticks = 0
    for i in range(round(duration_s * ODOM_HZ) + 1):
        t = i * dt
        tr.on_odometry(odometry.report(t, sway.p(t), sway.v(t), sway.q(t), sway.w(t)))
        if i % every == 0:
            pts = []
            if rng.random() < tp:
                pts.append(_point(sway.to_cam(t, target + rng.normal(0, sigma, 3))))
            n_out = rng.poisson(OUTLIERS_PER_TRUE * tp)
            for _ in range(n_out):
                o = target + np.array(
                    [rng.normal(0, 0.02 * range_m), rng.uniform(-half, half), rng.uniform(-half, half)]
                )
                pts.append(_point(sway.to_cam(t, o)))
            order = rng.permutation(len(pts))
            tr.on_detections(Detections3D(t, i // every, tuple(pts[k] for k in order)), T_BODY_CAM)
        est = tr.predict(t)
        if t < cfg.init_window_s:
            continue
        ticks += 1
        if est.valid:
            valid += 1
            errs.append(float(np.linalg.norm(np.asarray(est.p_cam_m) - sway.to_cam(t, target))))
    return (float(np.mean(errs)) if errs else math.nan, valid / max(ticks, 1))


def evaluate(seeds: int, duration_s: float, seed0: int, gates: tuple[str, ...]) -> list[dict[str, Any]]:
    rows = []
    for gate in gates:
        for update in UPDATES:
            cfg = TrackerConfig(update=update, gate=gate)
            row: dict[str, Any] = {"update": update, "gate": gate}
            for r in RANGES_M:
                res = [run_one(cfg, r, seed0 + 1000 * int(r) + s, duration_s) for s in range(seeds)]
                row[f"err_{r:g}m"] = float(np.nanmean([e for e, _ in res]))
                row[f"valid_{r:g}m"] = float(np.mean([v for _, v in res]))
            rows.append(row)
            print(_fmt_row(row), flush=True)
    return rows


def _fmt_row(row: dict[str, Any]) -> str:
    cells = [f"{row['update']:<12}", f"{row['gate']:<13}"]
    for r in RANGES_M:
        cells.append(f"{100 * row[f'err_{r:g}m']:7.1f} cm ({100 * row[f'valid_{r:g}m']:3.0f} %)")
    return " | ".join(cells)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gates = sorted({r["gate"] for r in rows}, key=GATES.index)
    fig, axes = plt.subplots(1, len(gates), figsize=(5 * len(gates), 4), sharey=True, squeeze=False)
    for ax, gate in zip(axes[0], gates, strict=True):
        for row in (r for r in rows if r["gate"] == gate):
            ax.plot(RANGES_M, [100 * row[f"err_{r:g}m"] for r in RANGES_M], marker="o", label=row["update"])
        ax.set_title(f"gate: {gate}")
        ax.set_xlabel("range to target (m)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("mean estimate error, camera frame (cm)")
    axes[0][-1].legend()
    fig.suptitle("Tracker error vs distance (synthetic blob-like stream, drifting odometry)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5, help="streams per cell")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per stream")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gates", default=",".join(GATES), help="comma-separated subset of " + ",".join(GATES))
    ap.add_argument("--plot", type=Path, help="write a PNG here")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    a = ap.parse_args(argv)
    gates = tuple(g for g in a.gates.split(",") if g)
    if bad := [g for g in gates if g not in GATES]:
        ap.error(f"--gates: unknown {bad}, allowed {list(GATES)}")
    head = " | ".join(["update      ", "gate         "] + [f"err @ {r:g} m (valid)" for r in RANGES_M])
    print(head)
    print("-" * len(head))
    rows = evaluate(a.seeds, a.duration, a.seed, gates)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=2))
    if a.plot:
        plot(rows, a.plot)
        print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
