"""Sequence augmentation over frame indices: mask-based deletion (MbDA) and sliding windows.

Both augmentations of the paper (drone pose estimation, section III.A) only choose which frames of
a recorded sequence form a training sample; no image is changed. A sample is therefore a sequence
path plus a strictly increasing index array, and every relative pose of a sample is computed from
the original ground-truth poses (`sample_relative_poses`), so augmented labels stay exactly
consistent with ground truth.

- MbDA (mask-based data augmentation): deleting frames from a sequence shortens it while the
  overall displacement and rotation stay the same, so when the sample is played at the camera's
  frame rate its average linear and angular speed rise (equation (5): T = v̄ Δt). Repeating the
  deletion with a fresh random count gives sub-sequences of different average speed.
- Sliding windows: fixed-size (or per-window random size) windows slid with a stride between a
  start and an end frame; each window is an independent sample (the paper's motion-control set).

Index files are JSON lines, one sample per line:
    {"sequence": "seq-01", "method": "mbda", "indices": [0, 1, 3, ...]}
`sequence` is stored relative to the index file's directory when possible, and read back resolved
against it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.vo.dataset import DatasetError
from flightd.vo.poses import relative_pose, rotation_angle_rad

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

__all__ = [
    "Sample",
    "SpeedStats",
    "mbda",
    "read_index",
    "sample_relative_poses",
    "sample_speeds",
    "sliding_windows",
    "speed_stats",
    "write_index",
]

MBDA_MIN_LEN = 100  # the paper masks only sequences longer than this
MBDA_DELETE_RANGE = (5, 50)  # frames deleted per round, as the paper suggests


def mbda(
    n_frames: int,
    rng: np.random.Generator,
    *,
    min_len: int = MBDA_MIN_LEN,
    delete_range: tuple[int, int] = MBDA_DELETE_RANGE,
    rounds: int = 5,
    run_length_range: tuple[int, int] = (1, 1),
    cumulative: bool = False,
) -> list[I64]:
    """Mask-based augmentation: `rounds` sub-sequences of 0..n_frames-1 with frames deleted.

    Sequences with n_frames <= min_len are returned unchanged, as the single sample [0..n-1]
    (the paper masks only sequences longer than 100 frames).

    Each round draws a deletion count k uniformly in `delete_range` (inclusive) and deletes k
    interior frames at random positions, in runs of random length in `run_length_range` (1 means
    scattered single frames). The first and last frames are never deleted, so the overall
    displacement and rotation of every sub-sequence equal the original's. Rounds start from the full
    sequence, or with `cumulative` from the previous round's result (progressively faster samples;
    rounds stop early once a result is no longer than min_len). The original itself is not in the
    result for n_frames > min_len. Every array is strictly increasing.
    """
    lo, hi = delete_range
    if not 1 <= lo <= hi:
        raise ValueError(f"mbda: delete_range must satisfy 1 <= min <= max, is {delete_range}")
    rlo, rhi = run_length_range
    if not 1 <= rlo <= rhi:
        raise ValueError(f"mbda: run_length_range must satisfy 1 <= min <= max, is {run_length_range}")
    if rounds < 1:
        raise ValueError(f"mbda: rounds must be >= 1, is {rounds}")
    full = np.arange(n_frames, dtype=np.int64)
    if n_frames <= min_len:
        return [full]
    out: list[I64] = []
    current = full
    for _ in range(rounds):
        base = current if cumulative else full
        if len(base) <= min_len:
            break
        k = int(rng.integers(lo, hi + 1))
        k = min(k, len(base) - 2)  # keep the two end frames
        keep = np.ones(len(base), dtype=bool)
        interior = np.arange(1, len(base) - 1)
        deleted = 0
        while deleted < k:
            run = min(int(rng.integers(rlo, rhi + 1)), k - deleted)
            alive = interior[keep[interior]]
            # A run takes `run` consecutive surviving interior frames from a random start.
            start = int(rng.integers(0, len(alive) - run + 1))
            take = alive[start : start + run]
            keep[take] = False
            deleted += run
        current = base[keep]
        out.append(current)
    return out


def sliding_windows(
    n_frames: int,
    *,
    start: int = 0,
    end: int | None = None,
    window_range: tuple[int, int] = (32, 32),
    stride: int = 8,
    rng: np.random.Generator | None = None,
    per_window_size: bool = False,
) -> list[I64]:
    """Contiguous windows [s, s + w) for s = start, start + stride, ... while s + w <= end.

    `end` is exclusive (default n_frames). The window size w is drawn once from `window_range`
    (inclusive) for the whole pass, or for every window with `per_window_size`; drawing needs `rng`
    unless min == max. Returns [] when even the smallest window does not fit.
    """
    stop = n_frames if end is None else end
    if not 0 <= start <= stop <= n_frames:
        raise ValueError(
            f"sliding_windows: need 0 <= start <= end <= n_frames, got {start}, {stop}, {n_frames}"
        )
    wlo, whi = window_range
    if not 2 <= wlo <= whi:
        raise ValueError(f"sliding_windows: window_range must satisfy 2 <= min <= max, is {window_range}")
    if stride < 1:
        raise ValueError(f"sliding_windows: stride must be >= 1, is {stride}")
    if wlo != whi and rng is None:
        raise ValueError("sliding_windows: a window_range with min != max needs rng")

    def draw() -> int:
        return wlo if rng is None or wlo == whi else int(rng.integers(wlo, whi + 1))

    out: list[I64] = []
    w = draw()
    s = start
    while s + w <= stop:
        out.append(np.arange(s, s + w, dtype=np.int64))
        s += stride
        if per_window_size:
            w = draw()
    return out


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """A training sample: frames `indices` (positions in the sequence, strictly increasing) of `sequence`."""

    sequence: Path
    indices: I64
    method: str = ""

    def __post_init__(self) -> None:
        idx = np.asarray(self.indices)
        if idx.ndim != 1 or idx.size < 1 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"Sample {self.sequence}: indices must be a non-empty 1-D integer array")
        if idx[0] < 0 or np.any(np.diff(idx) <= 0):
            raise ValueError(f"Sample {self.sequence}: indices must be >= 0 and strictly increasing")
        # Normalise so samples built from str paths or lists compare and look up like the rest.
        object.__setattr__(self, "sequence", Path(self.sequence))
        object.__setattr__(self, "indices", idx.astype(np.int64, copy=False))


def write_index(path: str | os.PathLike[str], samples: Iterable[Sample]) -> int:
    """Write samples as JSON lines (atomic: temporary file then rename); returns the count."""
    out = Path(path)
    base = out.parent.resolve()
    lines = []
    for s in samples:
        seq_abs = Path(s.sequence).resolve()
        try:
            rel = seq_abs.relative_to(base).as_posix()
        except ValueError:
            rel = seq_abs.as_posix()  # outside the index's directory: keep it absolute
        lines.append(
            json.dumps({"sequence": rel, "method": s.method, "indices": [int(i) for i in s.indices]})
        )
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text("".join(line + "\n" for line in lines))
    os.replace(tmp, out)
    return len(lines)


def read_index(path: str | os.PathLike[str]) -> list[Sample]:
    """Read a JSON-lines index; relative sequence paths resolve against the index file's directory."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise DatasetError(f"{p}: cannot read index ({exc})") from exc
    out: list[Sample] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            seq = Path(d["sequence"])
            out.append(
                Sample(
                    sequence=seq if seq.is_absolute() else p.parent / seq,
                    indices=np.asarray(d["indices"], dtype=np.int64),
                    method=str(d.get("method", "")),
                )
            )
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{p}:{lineno}: bad sample ({exc})") from exc
    return out


def sample_relative_poses(seq_poses: ArrayLike, indices: ArrayLike) -> F64:
    """(len-1, 4, 4) T_{i_k}_{i_k+1}: each sample frame's pose in the previous one, from ground truth.

    Their product is inv(T_world_first) @ T_world_last whatever frames were deleted.
    """
    P = np.asarray(seq_poses, dtype=np.float64)
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= len(P)):
        raise IndexError(
            f"sample_relative_poses: indices span {idx.min()}..{idx.max()}, sequence has {len(P)} poses"
        )
    sel = P[idx]
    return relative_pose(sel[:-1], sel[1:])


def sample_speeds(seq_poses: ArrayLike, indices: ArrayLike, fps: float) -> tuple[float, float]:
    """(mean linear speed m/s, mean angular speed rad/s) of a sample played at `fps`.

    Path length (sum of frame-to-frame translations and rotation angles) over (len - 1) / fps:
    deleting frames keeps the path and shortens the time, so the speed rises.
    """
    rel = sample_relative_poses(seq_poses, indices)
    if len(rel) == 0:
        return 0.0, 0.0
    duration_s = len(rel) / fps
    dist_m = float(np.linalg.norm(rel[:, :3, 3], axis=1).sum())
    angle_rad = float(sum(rotation_angle_rad(T) for T in rel))
    return dist_m / duration_s, angle_rad / duration_s


@dataclass(frozen=True, slots=True)
class SpeedStats:
    """Distribution over samples of each sample's mean speed."""

    n_samples: int
    speed_mps: F64  # per sample
    angular_speed_radps: F64  # per sample

    def summary(self) -> dict[str, float | int]:
        def q(a: F64, f: float) -> float:
            return float(np.quantile(a, f)) if a.size else float("nan")

        return {
            "n_samples": self.n_samples,
            "speed_min_mps": q(self.speed_mps, 0.0),
            "speed_median_mps": q(self.speed_mps, 0.5),
            "speed_max_mps": q(self.speed_mps, 1.0),
            "angular_min_radps": q(self.angular_speed_radps, 0.0),
            "angular_median_radps": q(self.angular_speed_radps, 0.5),
            "angular_max_radps": q(self.angular_speed_radps, 1.0),
        }


def speed_stats(
    poses: Mapping[Path, ArrayLike] | ArrayLike, samples: Iterable[Sample], fps: float
) -> SpeedStats:
    """Mean speed of each sample. `poses`: (N,4,4) for samples of one sequence, or {sequence path: poses}."""
    lin: list[float] = []
    ang: list[float] = []
    for s in samples:
        P = poses[Path(s.sequence)] if isinstance(poses, Mapping) else poses
        v, w = sample_speeds(P, s.indices, fps)
        lin.append(v)
        ang.append(w)
    return SpeedStats(len(lin), np.array(lin, dtype=np.float64), np.array(ang, dtype=np.float64))
