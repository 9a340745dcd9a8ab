"""MbDA and sliding-window augmentation of flightd.vo.augment: invariants as hypothesis properties."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vo.augment import (
    Sample,
    mbda,
    read_index,
    sample_relative_poses,
    sample_speeds,
    sliding_windows,
    speed_stats,
    write_index,
)
from flightd.vo.dataset import DatasetError
from flightd.vo.poses import compose, pose_from_tq, quat_from_euler, relative_pose

seeds = st.integers(0, 2**32 - 1)


def _strictly_increasing_in(idx: np.ndarray, n: int) -> bool:
    return bool(idx.size > 0 and idx[0] >= 0 and idx[-1] < n and np.all(np.diff(idx) > 0))


def _walk(n: int, seed: int = 0, step_m: float = 0.02) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((n, 4, 4))
    p = np.zeros(3)
    for i in range(n):
        p = p + rng.normal(0, step_m, 3)
        out[i] = pose_from_tq(p, quat_from_euler(*rng.normal(0, 0.3, 3)))
    return out


@given(st.integers(101, 2000), seeds, st.integers(1, 6), st.integers(1, 8))
def test_mbda_invariants(n: int, seed: int, rounds: int, run_max: int) -> None:
    subs = mbda(n, np.random.default_rng(seed), rounds=rounds, run_length_range=(1, run_max))
    assert len(subs) == rounds
    for idx in subs:
        assert _strictly_increasing_in(idx, n)
        assert 5 <= n - len(idx) <= 50
        # End frames kept: overall displacement and rotation unchanged
        assert idx[0] == 0 and idx[-1] == n - 1


@given(st.integers(101, 600), seeds)
def test_mbda_cumulative_deletes_within_bounds_per_round(n: int, seed: int) -> None:
    subs = mbda(n, np.random.default_rng(seed), rounds=8, cumulative=True)
    prev = np.arange(n)
    for idx in subs:
        assert len(prev) > 100
        assert np.all(np.isin(idx, prev))  # a subset of the previous round
        assert 5 <= len(prev) - len(idx) <= 50
        prev = idx


@given(st.integers(1, 100), seeds)
def test_mbda_short_sequences_unchanged(n: int, seed: int) -> None:
    subs = mbda(n, np.random.default_rng(seed))
    assert len(subs) == 1
    np.testing.assert_array_equal(subs[0], np.arange(n))


@given(st.integers(101, 1000), seeds)
def test_mbda_deterministic_under_seed(n: int, seed: int) -> None:
    a = mbda(n, np.random.default_rng(seed), rounds=3)
    b = mbda(n, np.random.default_rng(seed), rounds=3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_mbda_rounds_differ_in_speed() -> None:
    poses = _walk(400)
    subs = mbda(400, np.random.default_rng(1), rounds=6)
    speeds = [sample_speeds(poses, idx, 30.0)[0] for idx in subs]
    base = sample_speeds(poses, np.arange(400), 30.0)[0]
    assert all(s > base for s in speeds)  # fewer frames, same path: faster
    assert len({round(s, 9) for s in speeds}) > 1


@settings(max_examples=60)
@given(
    st.integers(10, 500),
    st.integers(2, 40),
    st.integers(0, 30),
    st.integers(1, 20),
    seeds,
    st.booleans(),
    st.data(),
)
def test_sliding_window_invariants(
    n: int, wmin: int, wextra: int, stride: int, seed: int, per_window: bool, data: st.DataObject
) -> None:
    start = data.draw(st.integers(0, n // 3))
    end = data.draw(st.integers(start, n))
    wmax = wmin + wextra
    wins = sliding_windows(
        n,
        start=start,
        end=end,
        window_range=(wmin, wmax),
        stride=stride,
        rng=np.random.default_rng(seed),
        per_window_size=per_window,
    )
    for k, w in enumerate(wins):
        assert _strictly_increasing_in(w, n)
        assert np.all(np.diff(w) == 1)  # contiguous
        assert start <= w[0] and w[-1] < end
        assert wmin <= len(w) <= wmax
        assert w[0] == start + k * stride
    if not per_window:
        assert len({len(w) for w in wins}) <= 1
        if wins:
            # It slid until the next window would pass the end
            assert wins[-1][0] + stride + len(wins[0]) > end
    if end - start < wmin:
        assert wins == []


def test_sliding_windows_count() -> None:
    wins = sliding_windows(100, window_range=(20, 20), stride=10)
    assert len(wins) == 9 and wins[-1][-1] == 99
    with pytest.raises(ValueError, match="needs rng"):
        sliding_windows(100, window_range=(10, 20))


@settings(max_examples=40)
@given(st.integers(101, 300), seeds)
def test_sample_relative_poses_compose_to_first_last(n: int, seed: int) -> None:
    poses = _walk(n, seed % 1000)
    for idx in mbda(n, np.random.default_rng(seed), rounds=2) + sliding_windows(
        n, window_range=(7, 7), stride=50
    ):
        rel = sample_relative_poses(poses, idx)
        assert rel.shape == (len(idx) - 1, 4, 4)
        np.testing.assert_allclose(compose(*rel), relative_pose(poses[idx[0]], poses[idx[-1]]), atol=1e-9)
        # Each step is the ground-truth motion between the two kept frames
        np.testing.assert_allclose(rel[0], np.linalg.inv(poses[idx[0]]) @ poses[idx[1]], atol=1e-9)


def test_index_round_trip(tmp_path: Path) -> None:
    (tmp_path / "seq-01").mkdir()
    samples = [
        Sample(tmp_path / "seq-01", np.array([0, 2, 5]), "mbda"),
        Sample(Path("/elsewhere/seq-09"), np.arange(4), "sliding"),
    ]
    assert write_index(tmp_path / "idx.jsonl", samples) == 2
    text = (tmp_path / "idx.jsonl").read_text()
    assert '"sequence": "seq-01"' in text  # relative to the index file
    back = read_index(tmp_path / "idx.jsonl")
    assert [s.method for s in back] == ["mbda", "sliding"]
    assert back[0].sequence.resolve() == (tmp_path / "seq-01").resolve()
    assert back[1].sequence == Path("/elsewhere/seq-09")
    np.testing.assert_array_equal(back[0].indices, [0, 2, 5])


def test_bad_index_names_file_and_line(tmp_path: Path) -> None:
    p = tmp_path / "idx.jsonl"
    p.write_text('{"sequence": "a", "indices": [0, 1]}\n{"sequence": "a", "indices": [3, 2]}\n')
    with pytest.raises(DatasetError, match=r"idx\.jsonl:2"):
        read_index(p)
    p.write_text("not json\n")
    with pytest.raises(DatasetError, match=r"idx\.jsonl:1"):
        read_index(p)


def test_speed_stats() -> None:
    # Given a straight flight at 0.03 m per frame (0.9 m/s at 30 fps)
    poses = np.stack([pose_from_tq([0.03 * i, 0, 0], [1, 0, 0, 0]) for i in range(200)])
    seq = Path("seq-01")
    samples = [Sample(seq, np.arange(200)), Sample(seq, np.arange(0, 200, 2))]
    stats = speed_stats({seq: poses}, samples, 30.0)
    np.testing.assert_allclose(stats.speed_mps, [0.9, 1.8], rtol=1e-9)
    assert stats.summary()["speed_min_mps"] == pytest.approx(0.9)
    assert stats.summary()["n_samples"] == 2
    v, w = sample_speeds(_walk(50), np.arange(50), 30.0)
    assert v > 0 and w > 0 and math.isfinite(w)


def test_sample_normalises_and_rejects() -> None:
    s = Sample("seq-01", [0, 3, 4])  # type: ignore[arg-type]
    assert s.sequence == Path("seq-01") and s.indices.dtype == np.int64
    for bad in ([], [3, 3], [2, 1], [-1, 0], [0.5, 1.5]):
        with pytest.raises(ValueError, match="seq-01"):
            Sample(Path("seq-01"), np.asarray(bad))
