"""tools/make_vo_dataset.py and tools/augment_vo_dataset.py run as subprocesses on a tiny dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flightd.vo.augment import read_index, sample_relative_poses
from flightd.vo.dataset import read_sequence, read_splits
from flightd.vo.poses import compose, relative_pose

REPO = Path(__file__).resolve().parents[3]
# A small room with coarse texels keeps the texture bake well under a second.
TINY = [
    "--sequences",
    "2",
    "--frames",
    "20",
    "--width",
    "160",
    "--height",
    "120",
    "--room",
    "4,3,2.5",
    "--texel-mm",
    "10",
    "--crates",
    "1",
    "--pillars",
    "0",
    "--no-progress",
]


def _run(tool: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(REPO / "tools" / tool), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    root = tmp_path_factory.mktemp("vo") / "scene"
    proc = _run("make_vo_dataset.py", str(root), *TINY, "--seed", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    return root, json.loads(proc.stdout)


def test_make_dataset_writes_a_loadable_scene(tiny_root: tuple[Path, dict[str, Any]]) -> None:
    root, summary = tiny_root
    assert summary["frames"] == 40 and summary["sequences"] == 2
    assert len(summary["test"]) == 1 and len(summary["train"]) == 1  # 0.25 of 2 rounds to >= 1 test
    splits = read_splits(root)
    assert sorted(p.name for p in splits["train"] + splits["test"]) == ["seq-01", "seq-02"]
    for d in splits["train"] + splits["test"]:
        seq = read_sequence(d)
        assert len(seq) == 20
        assert (seq.intrinsics.width, seq.intrinsics.height) == (160, 120)
        f = seq[7]
        assert f.color.shape == (120, 160, 3)
        assert (f.depth_mm != 65535).all() and f.depth_mm.min() > 0
        # Poses move (a flight, not a still camera)
        assert np.linalg.norm(seq.poses()[-1, :3, 3] - seq.poses()[0, :3, 3]) > 0.01
    assert summary["render_ms_per_frame"] > 0


def test_make_dataset_is_deterministic(tiny_root: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    root, _ = tiny_root
    args = [a if a != "20" else "3" for a in TINY]  # same seed, fewer frames: the first 3 poses agree
    assert _run("make_vo_dataset.py", str(tmp_path / "again"), *args, "--seed", "3").returncode == 0
    for name in ("seq-01", "seq-02"):
        a = read_sequence(root / name)
        b = read_sequence(tmp_path / "again" / name)
        np.testing.assert_array_equal(a.poses()[:3], b.poses())
        np.testing.assert_array_equal(a[2].color, b[2].color)


def test_augment_writes_index_and_materialises(
    tiny_root: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    root, _ = tiny_root
    index = tmp_path / "idx.jsonl"
    out = tmp_path / "aug"
    proc = _run(
        "augment_vo_dataset.py",
        str(root),
        "--method",
        "both",
        "--out",
        str(index),
        "--materialise",
        str(out),
        "--seed",
        "1",
        "--min-len",
        "10",
        "--delete-min",
        "2",
        "--delete-max",
        "5",
        "--rounds",
        "3",
        "--window-min",
        "6",
        "--window-max",
        "6",
        "--stride",
        "5",
        "--json",
        "--no-progress",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    samples = read_index(index)
    # 3 MbDA rounds + windows at 0, 5, 10 (a 6-frame window at 15 would pass frame 19)
    assert summary["samples"] == len(samples) == 6
    assert [s.method for s in samples].count("mbda") == 3
    by_method = {r["method"]: r for r in summary["speed_table"]}
    assert by_method["mbda"]["n_samples"] == 3 and by_method["sliding"]["n_samples"] == 3
    assert (
        by_method["all"]["speed_min_mps"]
        <= by_method["all"]["speed_median_mps"]
        <= by_method["all"]["speed_max_mps"]
    )

    splits = read_splits(out)
    assert len(splits["train"]) == 6 and len(splits["test"]) == 1
    for s, d in zip(samples, splits["train"], strict=True):
        src, dst = read_sequence(s.sequence), read_sequence(d)
        assert len(dst) == len(s.indices)
        np.testing.assert_array_equal(dst.poses(), src.poses()[s.indices])
        np.testing.assert_array_equal(dst[1].color, src[int(s.indices[1])].color)
        # Relative poses of the sample compose to the original first-to-last motion
        rel = sample_relative_poses(src.poses(), s.indices)
        P = src.poses()
        np.testing.assert_allclose(compose(*rel), relative_pose(P[s.indices[0]], P[s.indices[-1]]), atol=1e-9)
    sources = [json.loads(line) for line in (out / "sources.jsonl").read_text().splitlines()]
    assert [x["method"] for x in sources][-1] == "test"


def test_augment_text_summary_and_errors(tiny_root: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    root, _ = tiny_root
    proc = _run("augment_vo_dataset.py", str(root), "--method", "mbda", "--out", str(tmp_path / "i.jsonl"))
    assert proc.returncode == 0, proc.stderr
    # 20 frames <= the paper's 100: left unchanged and said so
    assert "1 sequences <= 100 frames left unchanged by MbDA" in proc.stdout
    assert "med m/s" in proc.stdout
    bad = _run("augment_vo_dataset.py", str(tmp_path / "nowhere"), "--out", str(tmp_path / "j.jsonl"))
    assert bad.returncode == 2 and "TrainSplit.txt" in bad.stderr


def test_augment_sliding_start_end(tiny_root: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    root, _ = tiny_root
    index = tmp_path / "s.jsonl"
    proc = _run(
        "augment_vo_dataset.py",
        str(root),
        "--method",
        "sliding",
        "--start",
        "3",
        "--end",
        "-2",
        "--window-min",
        "5",
        "--window-max",
        "5",
        "--stride",
        "4",
        "--out",
        str(index),
        "--no-progress",
    )
    assert proc.returncode == 0, proc.stderr
    # 20 frames, windows inside [3, 18): starts 3, 7, 11
    assert [s.indices.tolist() for s in read_index(index)] == [list(range(k, k + 5)) for k in (3, 7, 11)]


def test_gps_denied_laps_profile_repeats_the_square(tmp_path: Path) -> None:
    from flightd.config import load_profile

    from ..tool_loader import load_tool

    tool = load_tool("fly_gps_denied", "_vo_tool_fly_gps_denied")
    path = tool.laps_profile(tool.PROFILE, 5, str(tmp_path))
    plan = load_profile(path).control.plan
    assert sum(s.action == "move" for s in plan) == 20 and plan[-1].action == "land"
    wps, _, _ = tool.planned_path(path, np.zeros(3))
    assert len(wps) == 21  # start + 4 corners x 5
    np.testing.assert_allclose(wps[-1], wps[0], atol=1e-12)  # each lap closes the square
