#!/usr/bin/env python3
"""Evaluate the vision pose estimators and GPS-denied path following (issue 6).

Renders held-out rooms of flightd.vo.synth (seeded), runs every available estimator (classical,
learned, learned_no_aug, ukf = IMU + classical odometry), reports the paper's metric (mean absolute
roll / pitch / yaw error of the frame-to-frame relative pose, degrees, body axes) and ms per frame,
then flies a 2 x 2 m square at 1.5 m and 0.5 m/s on the UKF estimate alone and reports the max and
mean deviation of the TRUE trajectory from the path. See flightd/vo/evaluate.py for the details.

    python tools/evaluate_vo.py                 # 4 x 200 frames at 640x480 + the flight (~3-6 min)
    python tools/evaluate_vo.py --quick         # ~1 min
    python tools/evaluate_vo.py --json > r.json # exactly one JSON object on stdout
    python tools/evaluate_vo.py --no-flight --sequences 2 --frames 100 --out out/vo

Writes out/vo/vo_eval.png (error bars per estimator with the paper's figures; path top view).
Progress goes to stderr. Timing runs on one core (cv2.setNumThreads(1), onnxruntime 1 thread).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # run from a checkout without installing


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="2 x 40 frames and a 1 m square (~1 min)")
    ap.add_argument("--sequences", type=int, help="held-out sequences (default 4)")
    ap.add_argument("--frames", type=int, help="frames per sequence (default 200)")
    ap.add_argument("--seed", type=int, help="trajectory / noise seed (default 0)")
    ap.add_argument("--side-m", type=float, help="side of the flown square, m (default 2)")
    ap.add_argument("--no-flight", action="store_true", help="skip the path-following flight")
    ap.add_argument("--estimators", help="comma-separated subset of classical,learned,learned_no_aug,ukf")
    ap.add_argument(
        "--out", type=Path, default=Path("out/vo"), help="output folder for the PNG (default out/vo)"
    )
    ap.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    return ap.parse_args(argv)


def print_table(res: dict[str, Any], file: Any) -> None:
    from flightd.vo.evaluate import ALL_ESTIMATORS, PAPER_FLOORS_DEG

    print(
        f"{'estimator':16s} {'roll°':>9s} {'pitch°':>9s} {'yaw°':>9s} {'max°':>8s} {'t mm':>7s} {'ms/frame':>9s} {'fail':>5s}",
        file=file,
    )

    def fmt(x: float | None, w: int, nd: int = 4) -> str:
        return f"{'-':>{w}s}" if x is None else f"{x:{w}.{nd}f}"

    for name in ALL_ESTIMATORS:
        if name not in res:
            continue
        row = res[name]
        if row is None:
            print(f"{name:16s} {'missing':>9s}", file=file)
            continue
        print(
            f"{name:16s} {fmt(row['roll_deg'], 9)} {fmt(row['pitch_deg'], 9)} {fmt(row['yaw_deg'], 9)} "
            f"{fmt(row['max_deg'], 8, 3)} {fmt(row['trans_err_mm'], 7, 2)} {fmt(row['ms_per_frame'], 9, 1)} {row['failures']:5d}",
            file=file,
        )
    for name, (r, p, y) in PAPER_FLOORS_DEG.items():
        print(f"{name:16s} {r:9.2f} {p:9.2f} {y:9.2f}", file=file)
    if res.get("path_max_dev_m") is not None:
        f = res["flight"]
        print(
            f"path following ({f['side_m']:g} m square, {f['speed_mps']:g} m/s, {f['frames']} frames): "
            f"max dev {res['path_max_dev_m'] * 100:.1f} cm, mean {res['path_mean_dev_m'] * 100:.1f} cm "
            f"(floor {res['path_floor_max_dev_m'] * 100:.0f} cm: {'ok' if res['path_ok'] else 'MISSED'}); "
            f"UKF position error max {f['est_max_err_m'] * 100:.1f} cm",
            file=file,
        )
    if res.get("missing"):
        for name in res["missing"]:
            print(f"missing {name}: {res['missing_reasons'][name]}", file=file)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import cv2
    from tqdm import tqdm

    from flightd.vo.evaluate import EvalConfig, progress_total, quick_config, run_evaluation, with_overrides

    cv2.setNumThreads(1)  # timings are for one core
    cfg = quick_config() if args.quick else EvalConfig()
    cfg = with_overrides(cfg, n_sequences=args.sequences, n_frames=args.frames, seed=args.seed)
    if args.estimators:
        cfg = replace(cfg, estimators=tuple(s.strip() for s in args.estimators.split(",") if s.strip()))
    if args.no_flight:
        cfg = replace(cfg, flight=None)
    elif args.side_m is not None and cfg.flight is not None:
        cfg = replace(cfg, flight=replace(cfg.flight, side_m=args.side_m))
    with tqdm(total=progress_total(cfg), desc="frames", file=sys.stderr, unit="f") as bar:
        res = run_evaluation(cfg, None if args.no_plot else args.out, progress=bar.update)
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res, sys.stdout)
        if "png" in res:
            print(f"wrote {res['png']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
