"""Render a synthetic visual-odometry scene root in the 7-Scenes layout (flightd.vo.synth).

    .venv/bin/python tools/make_vo_dataset.py /tmp/vo_room --sequences 8 --frames 500 --seed 1
    .venv/bin/python tools/make_vo_dataset.py /tmp/vo_tiny --sequences 2 --frames 20 \\
        --width 160 --height 120 --json

One textured room (one RoomScene from --seed) is flown N times along independent random drone-like
trajectories, as 7-Scenes records several sequences of one scene. Each sequence is written as
OUT_ROOT/seq-NN (colour PNG, uint16 depth PNG in mm, camera-to-world pose text, intrinsics.json);
a random --test-fraction of them (at least one when there are two or more) is listed in
TestSplit.txt, the rest in TrainSplit.txt. A summary (frames, path lengths, speeds, render time per
frame, disk size) is printed at the end; --json prints it as JSON on stdout instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.vo.augment import sample_speeds
from flightd.vo.dataset import SEVEN_SCENES, Intrinsics, RgbdFrame, seq_dir_name, write_scene
from flightd.vo.synth import DepthNoise, RoomScene, TextureParams, random_trajectory, render_sequence


def intrinsics_for(width: int, height: int) -> Intrinsics:
    """7-Scenes intrinsics scaled to width; a non-4:3 size keeps the focal length per pixel of width."""
    if width * 3 == height * 4:
        return SEVEN_SCENES.scaled(width / SEVEN_SCENES.width)
    f = SEVEN_SCENES.fx * width / SEVEN_SCENES.width
    return Intrinsics(width, height, f, f, width / 2.0, height / 2.0)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("out_root", type=Path, help="scene root to create (seq-NN directories and split files)")
    ap.add_argument("--sequences", type=int, default=4, help="number of sequences (default 4)")
    ap.add_argument("--frames", type=int, default=300, help="frames per sequence (default 300)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument(
        "--fps", type=float, default=30.0, help="camera rate; sets the motion per frame (default 30)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the room and of every trajectory")
    ap.add_argument(
        "--test-fraction", type=float, default=0.25, help="fraction of sequences in TestSplit.txt"
    )
    ap.add_argument("--room", type=str, default="8,6,3", help="room size Lx,Ly,H in metres (default 8,6,3)")
    ap.add_argument("--crates", type=int, default=2, help="obstacle crates on the floor")
    ap.add_argument("--pillars", type=int, default=1, help="floor-to-ceiling pillars")
    ap.add_argument("--texel-mm", type=float, default=5.0, help="texture texel size in mm")
    ap.add_argument("--speed-range", type=str, default="0.2,1.2", help="min,max speed in m/s")
    ap.add_argument("--yaw-rate-max", type=float, default=0.6, help="max |yaw rate| in rad/s")
    ap.add_argument("--margin", type=float, default=0.5, help="clearance from walls and obstacles in m")
    ap.add_argument(
        "--depth-noise-mm", type=float, default=0.0, help="depth noise sigma at 1 m (grows with z^2)"
    )
    ap.add_argument(
        "--invalid-fraction", type=float, default=0.0, help="fraction of depth pixels dropped (65535)"
    )
    ap.add_argument("--overwrite", action="store_true", help="replace frames of existing sequences")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.sequences < 1 or args.frames < 1:
        ap.error("--sequences and --frames must be >= 1")
    if not 0.0 <= args.test_fraction < 1.0:
        ap.error("--test-fraction must be in [0, 1)")
    return args


def _floats(text: str, n: int, name: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise SystemExit(f"make_vo_dataset: {name} needs {n} comma-separated numbers, got {text!r}")
    return vals


def _noise_for(noise: DepthNoise | None, sequence_number: int) -> DepthNoise | None:
    return None if noise is None else dataclasses.replace(noise, seed=noise.seed * 1000 + sequence_number)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    room_m = _floats(args.room, 3, "--room")
    vmin, vmax = _floats(args.speed_range, 2, "--speed-range")
    intr = intrinsics_for(args.width, args.height)
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dev extra; run without a bar
        tqdm = None

    t0 = time.perf_counter()
    scene = RoomScene(
        args.seed,
        (room_m[0], room_m[1], room_m[2]),
        TextureParams(texel_m=args.texel_mm * 1e-3),
        n_crates=args.crates,
        n_pillars=args.pillars,
    )
    bake_s = time.perf_counter() - t0
    rng = np.random.default_rng([args.seed, 99])  # test-split choice
    n_seq = args.sequences
    n_test = round(n_seq * args.test_fraction)
    if args.test_fraction > 0 and n_seq >= 2:
        n_test = min(max(n_test, 1), n_seq - 1)
    test_numbers = set((rng.permutation(n_seq)[:n_test] + 1).tolist())
    noise = None
    if args.depth_noise_mm > 0 or args.invalid_fraction > 0:
        noise = DepthNoise(
            seed=args.seed, sigma_mm_at_1m=args.depth_noise_mm, invalid_fraction=args.invalid_fraction
        )

    trajectories = {
        # One generator per sequence: sequence k does not depend on the others' lengths.
        k: random_trajectory(
            np.random.default_rng([args.seed, 100, k]),
            args.frames,
            args.fps,
            (vmin, vmax),
            (-args.yaw_rate_max, args.yaw_rate_max),
            scene=scene,
            margin_m=args.margin,
        )
        for k in range(1, n_seq + 1)
    }

    bar = (
        None
        if tqdm is None or args.no_progress
        else tqdm(total=n_seq * args.frames, unit="frame", file=sys.stderr)
    )
    render_s = [0.0]

    def timed(frames: Iterator[RgbdFrame]) -> Iterator[RgbdFrame]:
        while True:
            t = time.perf_counter()
            f = next(frames, None)
            render_s[0] += time.perf_counter() - t
            if f is None:
                return
            if bar is not None:
                bar.update(1)
            yield f

    def seqs(split_test: bool) -> dict[str, Iterator[RgbdFrame]]:
        return {
            # Each sequence its own noise stream (render keys noise by frame position only).
            seq_dir_name(k): timed(render_sequence(scene, P, intr, depth_noise=_noise_for(noise, k)))
            for k, P in trajectories.items()
            if (k in test_numbers) == split_test
        }

    t_write = time.perf_counter()
    counts = write_scene(args.out_root, seqs(False), seqs(True), intr, overwrite=args.overwrite)
    total_s = time.perf_counter() - t_write
    if bar is not None:
        bar.close()

    per_seq = []
    for k, P in trajectories.items():
        v, w = sample_speeds(P, np.arange(len(P)), args.fps)
        path_m = float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())
        per_seq.append(
            {
                "sequence": seq_dir_name(k),
                "split": "test" if k in test_numbers else "train",
                "frames": counts[seq_dir_name(k)],
                "path_m": path_m,
                "mean_speed_mps": v,
                "mean_angular_speed_degps": math.degrees(w),
            }
        )
    size_mb = sum(f.stat().st_size for f in args.out_root.rglob("*") if f.is_file()) / 1e6
    n_frames = sum(counts.values())
    summary: dict[str, Any] = {
        "out_root": str(args.out_root),
        "seed": args.seed,
        "sequences": n_seq,
        "frames": n_frames,
        "train": sorted(s["sequence"] for s in per_seq if s["split"] == "train"),
        "test": sorted(s["sequence"] for s in per_seq if s["split"] == "test"),
        "intrinsics": intr.to_json(),
        "room_m": list(room_m),
        "obstacles": len(scene.boxes),
        "obstacles_not_placed": scene.boxes_not_placed,
        "bake_s": bake_s,
        "render_ms_per_frame": 1e3 * render_s[0] / max(n_frames, 1),
        "total_ms_per_frame": 1e3 * total_s / max(n_frames, 1),
        "disk_mb": size_mb,
        "per_sequence": per_seq,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"wrote {n_frames} frames in {n_seq} sequences to {args.out_root} ({size_mb:.1f} MB)")
    print(f"  train: {' '.join(summary['train']) or '-'}   test: {' '.join(summary['test']) or '-'}")
    if scene.boxes_not_placed:
        print(f"  {scene.boxes_not_placed} requested obstacles did not fit the room and were left out")
    print(f"  {intr.width}x{intr.height} fx={intr.fx:g} fy={intr.fy:g} cx={intr.cx:g} cy={intr.cy:g}")
    print(
        f"  texture bake {bake_s:.2f} s; render {summary['render_ms_per_frame']:.1f} ms/frame, "
        f"render + encode + write {summary['total_ms_per_frame']:.1f} ms/frame"
    )
    print(f"  {'sequence':<9} {'split':<5} {'frames':>6} {'path m':>7} {'m/s':>6} {'deg/s':>6}")
    for s in per_seq:
        print(
            f"  {s['sequence']:<9} {s['split']:<5} {s['frames']:>6} {s['path_m']:>7.2f} "
            f"{s['mean_speed_mps']:>6.2f} {s['mean_angular_speed_degps']:>6.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
