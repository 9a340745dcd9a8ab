#!/usr/bin/env python3
"""Cost per frame of each vision pose estimator at 640x480 on one core (issue 6).

Renders one held-out room sequence of flightd.vo.synth first (not timed), then times every available
estimator over its consecutive frame pairs: median, 90th percentile and mean ms per frame pair.
``ukf`` is the fusion step alone (the 200 Hz IMU predictions of one 30 Hz frame interval plus the
relative update), and ``classical+ukf`` what the flight loop spends per frame.

    python tools/bench_vo.py                 # 60 frames
    python tools/bench_vo.py -n 200 --json   # exactly one JSON object on stdout

One core: cv2.setNumThreads(1), onnxruntime intra_op_num_threads=1 for the learned models.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # run from a checkout without installing


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "median_ms": round(float(np.median(a)), 3),
        "p90_ms": round(float(np.percentile(a, 90)), 3),
        "mean_ms": round(float(a.mean()), 3),
        "n": len(ms),
    }


def bench(n_frames: int = 60, *, seed: int = 0, estimators: tuple[str, ...] | None = None) -> dict[str, Any]:
    import cv2

    from flightd.vo.classical import ClassicalOdometry
    from flightd.vo.dataset import SEVEN_SCENES, RgbdFrame
    from flightd.vo.evaluate import ALL_ESTIMATORS, EVAL_ROOM_SEED0, make_estimator
    from flightd.vo.synth import DepthNoise, RoomScene, T_body_cam_forward, random_trajectory
    from flightd.vo.ukf import VisualInertialUkf

    cv2.setNumThreads(1)
    if n_frames < 3:
        raise ValueError(f"n_frames must be >= 3, is {n_frames}")
    names = estimators or ALL_ESTIMATORS
    intr = SEVEN_SCENES
    scene = RoomScene(EVAL_ROOM_SEED0 + 99)
    poses = random_trajectory(np.random.default_rng(seed), n_frames, 30.0, scene=scene)
    noise = DepthNoise(seed=seed, sigma_mm_at_1m=1.5, invalid_fraction=0.02)
    frames = []
    for k, T in enumerate(poses):
        c, d = scene.render(T, intr, depth_noise=noise, noise_key=k)
        frames.append(RgbdFrame(k, c, d, T.copy()))
    out: dict[str, Any] = {
        "resolution": [intr.width, intr.height],
        "frames": n_frames,
        "missing": [],
        "missing_reasons": {},
    }
    classical_results = []
    for name in names:
        if name == "ukf":
            continue
        if name == "classical":
            est: Any = ClassicalOdometry()
        else:
            made = make_estimator(name)
            if isinstance(made, str):
                out[name] = None
                out["missing"].append(name)
                out["missing_reasons"][name] = made
                continue
            est = made
        est.reset()
        ms = []
        for k in range(1, n_frames):
            t0 = time.perf_counter()
            r = est.estimate(frames[k - 1], frames[k], intr)
            ms.append((time.perf_counter() - t0) * 1e3)
            if name == "classical":
                classical_results.append(r)
        out[name] = _stats(ms[1:])  # the first pair also detects on prev: not the steady state
    if "ukf" in names:
        if not classical_results:
            vo = ClassicalOdometry()
            classical_results = [vo.estimate(frames[k - 1], frames[k], intr) for k in range(1, n_frames)]
        T_bc = T_body_cam_forward()
        ukf = VisualInertialUkf(T_bc)
        ukf.initialize(poses[0] @ np.linalg.inv(T_bc))
        steps = round(200.0 / 30.0)
        gyro, accel = np.zeros(3), np.array([0.0, 0.0, -9.80665])
        ms = []
        for r in classical_results:
            t0 = time.perf_counter()
            for _ in range(steps):
                ukf.predict_imu(gyro, accel, 1.0 / 200.0)
            if r.ok and r.covariance_6x6 is not None:
                ukf.update_relative(r.T_prev_curr, r.covariance_6x6)
            else:
                ukf.skip_relative()
            ms.append((time.perf_counter() - t0) * 1e3)
        out["ukf"] = _stats(ms)
        if out.get("classical"):
            out["classical+ukf"] = {
                "median_ms": round(out["classical"]["median_ms"] + out["ukf"]["median_ms"], 3)
            }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", "--frames", type=int, default=60, help="frames to render and time (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--estimators", help="comma-separated subset of classical,learned,learned_no_aug,ukf")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    args = ap.parse_args(argv)
    names = tuple(s.strip() for s in args.estimators.split(",")) if args.estimators else None
    res = bench(args.frames, seed=args.seed, estimators=names)
    if args.json:
        print(json.dumps(res))
        return 0
    print(
        f"{'estimator':16s} {'median ms':>10s} {'p90 ms':>8s} {'mean ms':>8s}   ({res['resolution'][0]}x{res['resolution'][1]}, 1 core)"
    )
    for name, row in res.items():
        if not isinstance(row, dict) or name == "missing_reasons":
            continue
        rest = "".join(f" {row[k]:8.2f}" if k in row else f" {'-':>8s}" for k in ("p90_ms", "mean_ms"))
        print(f"{name:16s} {row['median_ms']:10.2f}{rest}")
    for name in res["missing"]:
        print(f"{name:16s} missing: {res['missing_reasons'][name]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
