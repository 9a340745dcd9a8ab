"""Augment a 7-Scenes layout scene root with MbDA and/or sliding windows (flightd.vo.augment).

    .venv/bin/python tools/augment_vo_dataset.py /data/7scenes/chess --method both --out chess_aug.jsonl
    .venv/bin/python tools/augment_vo_dataset.py /tmp/vo_room --method mbda --rounds 8 \\
        --out /tmp/vo_room/mbda.jsonl --materialise /tmp/vo_room_mbda --json

Reads the sequences of --split (default train) from TrainSplit.txt / TestSplit.txt (poses only; no
image is decoded), draws sub-sequences, and writes them as a JSON-lines index (sequence, method,
frame positions). With --materialise OUT_DIR the samples are also copied (byte for byte, renumbered)
into a new 7-Scenes scene root: one seq-NN per sample in TrainSplit.txt, the scene's test sequences
copied unchanged into TestSplit.txt, and OUT_DIR/sources.jsonl saying where each seq-NN came from.

The summary gives the number of samples per method and the distribution (min / median / max) of
each sample's mean linear and angular speed when played at --fps, the quantity MbDA spreads.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.vo.augment import Sample, mbda, sliding_windows, speed_stats, write_index
from flightd.vo.dataset import (
    DatasetError,
    materialise_sequence,
    read_sequence,
    read_splits,
    seq_dir_name,
    write_splits,
)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "scene_root", type=Path, help="7-Scenes layout scene root (TrainSplit.txt, TestSplit.txt, seq-NN)"
    )
    ap.add_argument("--method", choices=("mbda", "sliding", "both"), default="both")
    ap.add_argument("--out", type=Path, default=Path("index.jsonl"), help="index file to write (JSON lines)")
    ap.add_argument(
        "--materialise",
        type=Path,
        default=None,
        metavar="OUT_DIR",
        help="also copy samples into a new scene root",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--split", choices=("train", "test", "all"), default="train", help="which sequences to augment"
    )
    ap.add_argument(
        "--fps", type=float, default=30.0, help="frame rate the samples are played at (7-Scenes: 30)"
    )
    ap.add_argument(
        "--include-original", action="store_true", help="also list each whole sequence as a sample"
    )
    g = ap.add_argument_group("MbDA")
    g.add_argument("--rounds", type=int, default=5, help="sub-sequences per sequence")
    g.add_argument("--min-len", type=int, default=100, help="sequences this short are left unchanged")
    g.add_argument("--delete-min", type=int, default=5, help="min frames deleted per round")
    g.add_argument("--delete-max", type=int, default=50, help="max frames deleted per round")
    g.add_argument("--run-max", type=int, default=1, help="deleted frames come in runs of 1..run-max")
    g.add_argument(
        "--cumulative", action="store_true", help="each round deletes from the previous round's result"
    )
    g = ap.add_argument_group("sliding windows")
    g.add_argument("--start", type=int, default=0, help="first frame a window may use")
    g.add_argument(
        "--end",
        type=int,
        default=None,
        help="window end bound (exclusive); negative counts from the end; default all",
    )
    g.add_argument("--window-min", type=int, default=32)
    g.add_argument("--window-max", type=int, default=64)
    g.add_argument("--stride", type=int, default=16)
    g.add_argument(
        "--per-window-size", action="store_true", help="draw each window's size (default: one per sequence)"
    )
    ap.add_argument(
        "--overwrite", action="store_true", help="replace an existing materialised scene's frames"
    )
    ap.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dev extra; run without a bar
        tqdm = None
    rng = np.random.default_rng(args.seed)
    try:
        splits = read_splits(args.scene_root)
        seq_dirs = splits["train"] + splits["test"] if args.split == "all" else splits[args.split]
        sequences = {d: read_sequence(d) for d in seq_dirs}
    except DatasetError as exc:
        print(f"augment_vo_dataset: {exc}", file=sys.stderr)
        return 2
    if not sequences:
        print(f"augment_vo_dataset: {args.scene_root}: no sequences in split {args.split!r}", file=sys.stderr)
        return 2

    samples: list[Sample] = []
    unchanged_by_mbda = 0  # sequences too short for MbDA (returned whole)
    no_window = 0  # sequences shorter than the smallest window
    for d, seq in sequences.items():
        n = len(seq)
        if args.include_original:
            samples.append(Sample(d, np.arange(n, dtype=np.int64), "original"))
        if args.method in ("mbda", "both"):
            if n <= args.min_len:
                unchanged_by_mbda += 1
                if not args.include_original:
                    samples.append(Sample(d, np.arange(n, dtype=np.int64), "original"))
            else:
                for idx in mbda(
                    n,
                    rng,
                    min_len=args.min_len,
                    delete_range=(args.delete_min, args.delete_max),
                    rounds=args.rounds,
                    run_length_range=(1, args.run_max),
                    cumulative=args.cumulative,
                ):
                    samples.append(Sample(d, idx, "mbda"))
        if args.method in ("sliding", "both"):
            end = n if args.end is None else (n + args.end if args.end < 0 else min(args.end, n))
            wins = sliding_windows(
                n,
                start=min(args.start, end),
                end=end,
                window_range=(args.window_min, args.window_max),
                stride=args.stride,
                rng=rng,
                per_window_size=args.per_window_size,
            )
            if not wins:
                no_window += 1
            samples.extend(Sample(d, w, "sliding") for w in wins)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_index(args.out, samples)

    materialised = 0
    if args.materialise is not None:
        out_root: Path = args.materialise
        bar = (
            None
            if tqdm is None or args.no_progress
            else tqdm(total=len(samples), unit="sample", file=sys.stderr)
        )
        sources = []
        train_numbers = []
        for k, s in enumerate(samples, 1):
            materialise_sequence(
                sequences[s.sequence], s.indices, out_root / seq_dir_name(k), overwrite=args.overwrite
            )
            train_numbers.append(k)
            sources.append(
                {
                    "sequence": seq_dir_name(k),
                    "source": str(s.sequence),
                    "method": s.method,
                    "indices": s.indices.tolist(),
                }
            )
            if bar is not None:
                bar.update(1)
        test_numbers = []
        if args.split == "train":
            # Keep the scene's own test sequences, unchanged, so the materialised root is complete.
            for j, d in enumerate(splits["test"], len(samples) + 1):
                src = read_sequence(d)
                materialise_sequence(
                    src, range(len(src)), out_root / seq_dir_name(j), overwrite=args.overwrite
                )
                test_numbers.append(j)
                sources.append(
                    {
                        "sequence": seq_dir_name(j),
                        "source": str(d),
                        "method": "test",
                        "indices": list(range(len(src))),
                    }
                )
        if bar is not None:
            bar.close()
        write_splits(out_root, train_numbers, test_numbers)
        (out_root / "sources.jsonl").write_text("".join(json.dumps(x) + "\n" for x in sources))
        materialised = len(sources)

    poses = {d: seq.poses() for d, seq in sequences.items()}
    methods = sorted({s.method for s in samples})
    table: list[dict[str, Any]] = []
    for m in [*methods, "all"]:
        sel = [s for s in samples if m in ("all", s.method)]
        st = speed_stats(poses, sel, args.fps).summary()
        frames = [len(s.indices) for s in sel]
        table.append({"method": m, **st, "frames_min": min(frames), "frames_max": max(frames)})
    summary: dict[str, Any] = {
        "scene_root": str(args.scene_root),
        "split": args.split,
        "sequences": len(sequences),
        "samples": len(samples),
        "index": str(args.out),
        "materialised_sequences": materialised,
        "sequences_too_short_for_mbda": unchanged_by_mbda if args.method != "sliding" else 0,
        "sequences_shorter_than_window": no_window if args.method != "mbda" else 0,
        "ignored_files": sum(len(seq.ignored_files) for seq in sequences.values()),
        "fps": args.fps,
        "speed_table": table,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{len(samples)} samples from {len(sequences)} {args.split} sequences -> {args.out}")
    if materialised:
        print(f"  materialised {materialised} sequences under {args.materialise}")
    if summary["sequences_too_short_for_mbda"]:
        print(
            f"  {summary['sequences_too_short_for_mbda']} sequences <= {args.min_len} frames left unchanged by MbDA"
        )
    if summary["sequences_shorter_than_window"]:
        print(
            f"  {summary['sequences_shorter_than_window']} sequences shorter than {args.window_min} frames gave no window"
        )
    if summary["ignored_files"]:
        print(f"  {summary['ignored_files']} non-frame files in the sequence directories were ignored")
    print(f"  mean speed per sample at {args.fps:g} fps:")
    print(
        f"  {'method':<9} {'n':>5} {'frames':>11} {'min m/s':>8} {'med m/s':>8} {'max m/s':>8} {'min deg/s':>9} {'med deg/s':>9} {'max deg/s':>9}"
    )
    for r in table:
        print(
            f"  {r['method']:<9} {r['n_samples']:>5} {r['frames_min']:>5}-{r['frames_max']:<5} "
            f"{r['speed_min_mps']:>8.3f} {r['speed_median_mps']:>8.3f} {r['speed_max_mps']:>8.3f} "
            f"{math.degrees(r['angular_min_radps']):>9.2f} {math.degrees(r['angular_median_radps']):>9.2f} "
            f"{math.degrees(r['angular_max_radps']):>9.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
