#!/usr/bin/env python3
"""Evaluate the vision pose estimators: per frame pair, over long flights, and path following.

Two metrics, under separate JSON names (see flightd/vo/evaluate.py and flightd/vo/flighteval.py):
- per_frame_pair: mean absolute roll / pitch / yaw error of the relative pose between consecutive
  frames (4 x 200 frames at 640x480). Not the paper's metric, so never compared with it.
- flight_level: the paper's Fig. 9 metric, mean absolute error of the INTEGRATED roll / pitch / yaw
  over simulated 10-minute flights (3 held-out rooms; 320x240 frames at 7.5 fps, i.e. every fourth
  frame of a 30 fps camera; IMU 75 Hz), each estimator alone and fused with the IMU in the UKF,
  plus evo's ATE / RPE. TUM files land in <out>/flights/flight_<i>/ for evo_ape / evo_rpe.
Then flies a 2 x 2 m square on the UKF estimate alone (max / mean deviation of the TRUE path).

    python tools/evaluate_vo.py --json > r.json      # everything: ~30-40 min on one busy core
    python tools/evaluate_vo.py --quick              # ~3 min: 30 s flight
    python tools/evaluate_vo.py --no-flights         # per-pair rows and the square only (~5 min)
    python tools/evaluate_vo.py --flights 3 --flight-min 10 --no-flight --sequences 1 --frames 20

Writes <out>/vo_eval.png (per-pair bars; path top view) and <out>/flights/vo_flight_attitude.png
(attitude error over time; the paper's figures beside the like-for-like rows only).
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
    ap.add_argument("--flights", type=int, help="long flights for the flight-level metric (default 3)")
    ap.add_argument("--flight-min", type=float, help="minutes per long flight (default 10)")
    ap.add_argument("--no-flights", action="store_true", help="skip the flight-level metric")
    ap.add_argument("--fuse", help="estimators fused with the IMU in the UKF (default classical,vbpet_mono)")
    ap.add_argument("--no-imu-only", action="store_true", help="no imu_only row in the flight-level metric")
    ap.add_argument(
        "--flight-runs",
        help="only fly these long flights (comma-separated indices) into <out>/flights and exit; a "
        "later run with the same settings reads them back (lets flights run as parallel processes)",
    )
    ap.add_argument(
        "--estimators",
        help="comma-separated subset of classical,classical_kf,learned,learned_no_aug,vbpet_mono,"
        "deepvo_mono,ukf (classical_kf: the classical odometry against retained keyframes)",
    )
    ap.add_argument(
        "--merge-into",
        type=Path,
        help="flight level only: evaluate the flights of --estimators (flown or read back from "
        "<out>/flights), then replace / add those rows in this JSON's flight_level (other rows "
        "kept), recompute its paper comparison and record which rows were recomputed",
    )
    ap.add_argument(
        "--out", type=Path, default=Path("out/vo"), help="output folder for the PNG (default out/vo)"
    )
    ap.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    return ap.parse_args(argv)


def print_table(res: dict[str, Any], file: Any) -> None:
    from flightd.vo.evaluate import ALL_ESTIMATORS, PAPER_FLOORS_DEG

    def fmt(x: float | None, w: int, nd: int = 4) -> str:
        return f"{'-':>{w}s}" if x is None else f"{x:{w}.{nd}f}"

    print("per frame pair (relative pose between consecutive frames; NOT the paper's metric)", file=file)
    print(
        f"{'estimator':16s} {'roll°':>9s} {'pitch°':>9s} {'yaw°':>9s} {'max°':>8s} {'t mm':>7s} {'ms/frame':>9s} {'fail':>5s}",
        file=file,
    )
    pair_rows = res["per_frame_pair"]["rows"]
    for name in ALL_ESTIMATORS:
        if name not in pair_rows:
            continue
        row = pair_rows[name]
        if row is None:
            print(f"{name:16s} {'missing':>9s}", file=file)
            continue
        print(
            f"{name:16s} {fmt(row['roll_deg'], 9)} {fmt(row['pitch_deg'], 9)} {fmt(row['yaw_deg'], 9)} "
            f"{fmt(row['max_deg'], 8, 3)} {fmt(row['trans_err_mm'], 7, 2)} {fmt(row['ms_per_frame'], 9, 1)} {row['failures']:5d}",
            file=file,
        )
    fl = res.get("flight_level")
    if fl:
        c = fl["config"]
        print(
            f"\nflight level (the paper's metric): integrated attitude, {c['n_flights']} x "
            f"{c['duration_s'] / 60:g} min, {c['camera_fps_evaluated']:g} fps, IMU {c['imu_rate_hz']:g} Hz",
            file=file,
        )
        print(
            f"{'row':20s} {'roll°':>8s} {'pitch°':>8s} {'yaw°':>8s} {'ATE m':>7s} {'RPE1m m':>8s} "
            f"{'ms':>6s}  like-for-like with",
            file=file,
        )
        for name, row in fl["rows"].items():
            cmp_ = fl["comparison"][name]
            paper = cmp_["like_for_like_paper_row"]
            verdict = (
                "-" if paper is None else f"{paper}: {'beats' if cmp_['beats_like_for_like'] else 'behind'}"
            )
            print(
                f"{name:20s} {fmt(row['roll_deg'], 8, 3)} {fmt(row['pitch_deg'], 8, 3)} {fmt(row['yaw_deg'], 8, 3)} "
                f"{fmt(row['evo']['ate_rmse_m'], 7, 3)} {fmt(row['evo']['rpe_1m_trans_rmse_m'], 8, 3)} "
                f"{fmt(row['ms_per_frame'], 6, 1)}  {verdict}",
                file=file,
            )
        for name, (r, p, y) in PAPER_FLOORS_DEG.items():
            print(f"{name:20s} {r:8.2f} {p:8.2f} {y:8.2f}", file=file)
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


def fly_only(cfg: Any, indices: list[int], out_dir: Path) -> int:
    from tqdm import tqdm

    from flightd.vo.evaluate import make_estimator
    from flightd.vo.flighteval import run_flight_cached

    if cfg.flights is None:
        raise SystemExit("--flight-runs needs the flight-level metric (drop --no-flights)")
    ests = {}
    for name in cfg.estimators:
        if name != "ukf":
            est = make_estimator(name)
            if not isinstance(est, str):
                ests[name] = est
    fc = cfg.flights.flight
    n = len(range(0, round(fc.duration_s * fc.rate_hz), fc.frame_every))
    walls = {}
    for i in indices:
        with tqdm(total=n, desc=f"flight {i}", file=sys.stderr, unit="f") as bar:
            walls[i] = round(run_flight_cached(cfg.flights, i, ests, out_dir, bar.update).wall_s, 1)
    print(json.dumps({"flown": indices, "estimators": list(ests), "wall_s": walls, "dir": str(out_dir)}))
    return 0


def merge_flight_rows(cfg: Any, out_dir: Path, path: Path, argv: list[str]) -> int:
    """Evaluate the flight level for cfg.estimators and merge its rows into the JSON at ``path``."""
    import datetime
    import subprocess

    from flightd.vo.evaluate import make_estimator
    from flightd.vo.flighteval import evaluate_flights, paper_comparison

    if cfg.flights is None:
        raise SystemExit("--merge-into needs the flight-level metric (drop --no-flights)")
    ests = {}
    for name in cfg.estimators:
        if name != "ukf":
            est = make_estimator(name)
            if isinstance(est, str):
                raise SystemExit(f"{name}: {est}")
            ests[name] = est
    new = evaluate_flights(cfg.flights, ests, out_dir)
    doc = json.loads(path.read_text())
    fl = doc["flight_level"]
    for key in ("flights", "metric"):
        if fl.get(key) != json.loads(json.dumps(new.get(key))):
            raise SystemExit(f"flight_level.{key} differs from {path}'s: not like for like")
    old_cfg = {k: v for k, v in fl["config"].items() if k != "fuse"}
    new_cfg = json.loads(json.dumps({k: v for k, v in new["config"].items() if k != "fuse"}))
    if old_cfg != new_cfg:
        diff = sorted(k for k in old_cfg.keys() | new_cfg.keys() if old_cfg.get(k) != new_cfg.get(k))
        raise SystemExit(f"flight_level.config differs from {path}'s in {diff}: not like for like")
    fl["rows"].update(new["rows"])
    fl["comparison"] = paper_comparison(fl["rows"])
    fl["config"]["fuse"] = sorted(set(fl["config"]["fuse"]) | set(new["config"]["fuse"]))
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    fl.setdefault("recomputed", []).append(
        {
            "rows": list(new["rows"]),
            "utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "commit": commit,
            "command": "python tools/evaluate_vo.py " + " ".join(argv),
            "flight_wall_s": new["flight_wall_s"],
        }
    )
    fl["flight_wall_s_recomputed"] = new["flight_wall_s"]
    if "png" in new:
        fl["png"] = new["png"]
    doc["beats_paper_like_for_like"] = {
        name: {"paper_row": c["like_for_like_paper_row"], "beats": c["beats_like_for_like"]}
        for name, c in fl["comparison"].items()
        if "beats_like_for_like" in c
    }
    path.write_text(json.dumps(doc) + "\n")
    print_table({"per_frame_pair": {"rows": {}}, "flight_level": fl}, sys.stdout)
    return 0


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
    if args.no_flights:
        cfg = replace(cfg, flights=None)
    elif cfg.flights is not None and (args.flights is not None or args.flight_min is not None):
        fl = cfg.flights
        if args.flights is not None:
            fl = replace(fl, n_flights=args.flights)
        if args.flight_min is not None:
            fl = replace(fl, flight=replace(fl.flight, duration_s=60.0 * args.flight_min))
        cfg = replace(cfg, flights=fl)
    if cfg.flights is not None and args.fuse is not None:
        cfg = replace(cfg, flights=replace(cfg.flights, fuse=tuple(x for x in args.fuse.split(",") if x)))
    if cfg.flights is not None and args.no_imu_only:
        cfg = replace(cfg, flights=replace(cfg.flights, imu_only=False))
    if args.no_flight:
        cfg = replace(cfg, flight=None)
    elif args.side_m is not None and cfg.flight is not None:
        cfg = replace(cfg, flight=replace(cfg.flight, side_m=args.side_m))
    if args.flight_runs:
        return fly_only(cfg, [int(i) for i in args.flight_runs.split(",")], args.out / "flights")
    if args.merge_into:
        return merge_flight_rows(
            cfg, args.out / "flights", args.merge_into, sys.argv[1:] if argv is None else argv
        )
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
