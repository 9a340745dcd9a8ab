"""7-Scenes reader/writer of flightd.vo.dataset: exact round trips, real-layout loading, bad inputs."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vo.dataset import (
    SEVEN_SCENES,
    DatasetError,
    Intrinsics,
    RgbdFrame,
    materialise_sequence,
    read_sequence,
    read_splits,
    write_scene,
    write_sequence,
)
from flightd.vo.poses import pose_from_tq, quat_from_euler

SMALL = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


def _frames(n: int, intr: Intrinsics = SMALL, seed: int = 0) -> list[RgbdFrame]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        color = rng.integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8)
        depth = rng.integers(0, 65536, (intr.height, intr.width), dtype=np.uint16)
        T = pose_from_tq(rng.normal(size=3), quat_from_euler(*rng.uniform(-math.pi, math.pi, 3)))
        out.append(RgbdFrame(i, color, depth, T))
    return out


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    # Given random frames (random depth includes 0 and 65535 codes in principle)
    frames = _frames(4)
    # When written and read back
    assert write_sequence(tmp_path / "seq-01", frames, SMALL) == 4
    seq = read_sequence(tmp_path / "seq-01")
    # Then every pixel, depth code and pose bit survives, and the intrinsics come from intrinsics.json
    assert len(seq) == 4 and seq.frame_ids == (0, 1, 2, 3)
    assert seq.intrinsics == SMALL
    assert seq.ignored_files == ()
    for a, b in zip(frames, seq, strict=True):
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
        assert b.color.dtype == np.uint8 and b.depth_mm.dtype == np.uint16
        assert np.array_equal(a.T_world_cam, b.T_world_cam)  # exact, not approximately
    assert np.array_equal(seq.poses(), np.stack([f.T_world_cam for f in frames]))
    assert seq[-1].index == 3
    np.testing.assert_array_equal(seq.color(2), frames[2].color)
    np.testing.assert_array_equal(seq.depth_mm(-1), frames[3].depth_mm)
    assert np.array_equal(seq.pose(1), frames[1].T_world_cam)
    with pytest.raises(IndexError):
        seq[4]


def test_color_is_rgb_not_bgr(tmp_path: Path) -> None:
    # Given a pure red frame (R=255) written through the writer
    f = _frames(1)[0]
    red = np.zeros_like(f.color)
    red[..., 0] = 255
    write_sequence(tmp_path / "s", [RgbdFrame(0, red, f.depth_mm, f.T_world_cam)], SMALL)
    # Then OpenCV's own reader (BGR) sees red in channel 2, and ours in channel 0
    bgr = cv2.imread(str(tmp_path / "s" / "frame-000000.color.png"))
    assert bgr[..., 2].min() == 255 and bgr[..., 0].max() == 0
    assert read_sequence(tmp_path / "s")[0].color[..., 0].min() == 255


def test_depth_m_marks_invalid_as_nan() -> None:
    f = _frames(1)[0]
    d = np.full_like(f.depth_mm, 1500)
    d[0, 0], d[0, 1] = 0, 65535
    m = RgbdFrame(0, f.color, d, f.T_world_cam).depth_m()
    assert m.dtype == np.float32
    assert np.isnan(m[0, 0]) and np.isnan(m[0, 1])
    assert m[1, 1] == pytest.approx(1.5)
    assert np.count_nonzero(np.isnan(m)) == 2


# Pose text exactly as a 7-Scenes download has it: tab separated, 3-digit exponents, trailing tabs.
REAL_POSE = (
    "9.9935108e-001\t-2.9358597e-002\t2.0721115e-002\t-1.0052115e-001\t\n"
    "2.7728306e-002\t9.9739796e-001\t6.6590749e-002\t-3.7306499e-002\t\n"
    "-2.2622144e-002\t-6.5968998e-002\t9.9756396e-001\t2.3226058e-001\t\n"
    "0.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\t\n"
)


def _write_real_style(root: Path, n_frames: int = 3) -> None:
    """A hand-made tiny scene laid out and encoded like the real download (no intrinsics.json)."""
    rng = np.random.default_rng(5)
    for seq in ("seq-01", "seq-02"):
        d = root / seq
        d.mkdir(parents=True)
        for i in range(n_frames):
            bgr = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
            depth = rng.integers(500, 4000, (480, 640), dtype=np.uint16)
            depth[:10] = 65535
            assert cv2.imwrite(str(d / f"frame-{i:06d}.color.png"), bgr)
            assert cv2.imwrite(str(d / f"frame-{i:06d}.depth.png"), depth)
            (d / f"frame-{i:06d}.pose.txt").write_text(REAL_POSE)
    (root / "TrainSplit.txt").write_text("sequence1\r\n")
    (root / "TestSplit.txt").write_text("sequence2\n\n")


def test_real_seven_scenes_layout_loads(tmp_path: Path) -> None:
    _write_real_style(tmp_path)
    splits = read_splits(tmp_path)
    assert splits == {"train": [tmp_path / "seq-01"], "test": [tmp_path / "seq-02"]}
    seq = read_sequence(splits["train"][0])
    assert seq.intrinsics == SEVEN_SCENES
    assert len(seq) == 3
    f = seq[1]
    assert f.color.shape == (480, 640, 3) and f.depth_mm.shape == (480, 640)
    assert f.T_world_cam[0, 0] == pytest.approx(0.99935108)
    assert f.T_world_cam[2, 3] == pytest.approx(0.23226058)
    assert np.isnan(f.depth_m()[:10]).all() and not np.isnan(f.depth_m()[10:]).any()


def test_write_scene_round_trip(tmp_path: Path) -> None:
    counts = write_scene(
        tmp_path, {"seq-01": _frames(2), "seq-03": _frames(3, seed=1)}, {"seq-02": _frames(2, seed=2)}, SMALL
    )
    assert counts == {"seq-01": 2, "seq-03": 3, "seq-02": 2}
    assert (tmp_path / "TrainSplit.txt").read_text() == "sequence1\nsequence3\n"
    splits = read_splits(tmp_path)
    assert [p.name for p in splits["train"]] == ["seq-01", "seq-03"]
    assert [len(read_sequence(p)) for p in splits["test"]] == [2]
    with pytest.raises(DatasetError, match="bad-name"):
        write_scene(tmp_path / "x", {"bad-name": _frames(1)}, {}, SMALL)


def test_writer_refuses_existing_frames_and_overwrite_prunes(tmp_path: Path) -> None:
    write_sequence(tmp_path / "s", _frames(3), SMALL)
    with pytest.raises(DatasetError, match="already holds"):
        write_sequence(tmp_path / "s", _frames(2), SMALL)
    write_sequence(tmp_path / "s", _frames(2, seed=9), SMALL, overwrite=True)
    assert len(read_sequence(tmp_path / "s")) == 2


def test_writer_rejects_wrong_size_and_bad_pose(tmp_path: Path) -> None:
    f = _frames(1)[0]
    with pytest.raises(DatasetError, match="differs from intrinsics"):
        write_sequence(tmp_path / "a", [f], SEVEN_SCENES)
    bad = f.T_world_cam.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(DatasetError, match="frame-000000"):
        write_sequence(tmp_path / "b", [RgbdFrame(0, f.color, f.depth_mm, bad)], SMALL)


# --- each bad input names the offending file -------------------------------------------------


@pytest.fixture
def seq_dir(tmp_path: Path) -> Path:
    write_sequence(tmp_path / "seq-01", _frames(3), SMALL)
    return tmp_path / "seq-01"


@pytest.mark.parametrize("kind", ["color.png", "depth.png", "pose.txt"])
def test_missing_file_is_named(seq_dir: Path, kind: str) -> None:
    (seq_dir / f"frame-000001.{kind}").unlink()
    with pytest.raises(DatasetError, match=rf"frame-000001\.{kind.replace('.', '[.]')}: missing"):
        read_sequence(seq_dir)


def test_gap_in_numbering_is_named(seq_dir: Path) -> None:
    for kind in ("color.png", "depth.png", "pose.txt"):
        (seq_dir / f"frame-000001.{kind}").unlink()
    with pytest.raises(DatasetError, match=r"frame-000001\.color\.png: missing"):
        read_sequence(seq_dir)


@pytest.mark.parametrize(
    "text",
    [
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n",  # 12 numbers
        "1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n",  # not a number
        "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",  # not orthonormal
        "-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",  # reflection
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n",  # bad last row
        "1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",  # non-finite
    ],
)
def test_bad_pose_is_named(seq_dir: Path, text: str) -> None:
    (seq_dir / "frame-000002.pose.txt").write_text(text)
    with pytest.raises(DatasetError, match=r"frame-000002\.pose\.txt"):
        read_sequence(seq_dir)


def test_not_a_png_is_named(seq_dir: Path) -> None:
    (seq_dir / "frame-000001.color.png").write_bytes(b"hello")
    with pytest.raises(DatasetError, match=r"frame-000001\.color\.png: not a PNG"):
        read_sequence(seq_dir)


def test_truncated_png_is_named_on_decode(seq_dir: Path) -> None:
    # The header is intact (so opening passes) but the pixel data is cut: decoding names the file.
    p = seq_dir / "frame-000001.depth.png"
    p.write_bytes(p.read_bytes()[:60])
    seq = read_sequence(seq_dir)
    seq[0]
    with pytest.raises(DatasetError, match=r"frame-000001\.depth\.png"):
        seq[1]


def test_depth_must_be_uint16(seq_dir: Path) -> None:
    assert cv2.imwrite(str(seq_dir / "frame-000000.depth.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(DatasetError, match=r"frame-000000\.depth\.png: depth must be 16-bit"):
        read_sequence(seq_dir)


def test_depth_size_must_match_colour(seq_dir: Path) -> None:
    assert cv2.imwrite(str(seq_dir / "frame-000002.depth.png"), np.zeros((12, 16), np.uint16))
    with pytest.raises(DatasetError, match=r"frame-000002\.depth\.png: depth is 16x12"):
        read_sequence(seq_dir)


def test_colour_size_must_match_intrinsics(seq_dir: Path) -> None:
    with pytest.raises(DatasetError, match=r"frame-000000\.color\.png: colour is 32x24"):
        read_sequence(seq_dir, intrinsics=SEVEN_SCENES)


def test_bad_intrinsics_json_is_named(seq_dir: Path) -> None:
    (seq_dir / "intrinsics.json").write_text('{"width": 32}')
    with pytest.raises(DatasetError, match=r"intrinsics\.json"):
        read_sequence(seq_dir)


def test_empty_and_missing_dirs(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        read_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: no frame"):
        read_sequence(tmp_path / "empty")


def test_other_files_are_counted_not_errors(seq_dir: Path) -> None:
    (seq_dir / "Thumbs.db").write_bytes(b"x")
    assert read_sequence(seq_dir).ignored_files == ("Thumbs.db",)


def test_split_errors_name_the_file(tmp_path: Path) -> None:
    _write_real_style(tmp_path, n_frames=1)
    (tmp_path / "TestSplit.txt").write_text("sequence1\nsequence7\n")
    with pytest.raises(DatasetError, match=r"seq-07: listed in TestSplit\.txt line 2"):
        read_splits(tmp_path)
    (tmp_path / "TestSplit.txt").write_text("seq1\n")
    with pytest.raises(DatasetError, match=r"TestSplit\.txt:1"):
        read_splits(tmp_path)
    (tmp_path / "TrainSplit.txt").unlink()
    with pytest.raises(DatasetError, match=r"TrainSplit\.txt"):
        read_splits(tmp_path)


def test_intrinsics_scaled_and_K() -> None:
    half = Intrinsics(640, 480, 585.0, 585.0, 319.5, 239.5).scaled(0.5)
    assert half == Intrinsics(320, 240, 292.5, 292.5, 159.5, 119.5)
    np.testing.assert_array_equal(SEVEN_SCENES.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(10, 10, float("nan"), 1, 1, 1)


def test_materialise_sequence_copies_exact_frames(tmp_path: Path) -> None:
    frames = _frames(5)
    write_sequence(tmp_path / "src", frames, SMALL)
    src = read_sequence(tmp_path / "src")
    assert materialise_sequence(src, [0, 2, 4], tmp_path / "dst") == 3
    dst = read_sequence(tmp_path / "dst")
    assert dst.frame_ids == (0, 1, 2) and dst.intrinsics == SMALL
    for j, i in enumerate([0, 2, 4]):
        np.testing.assert_array_equal(dst[j].color, frames[i].color)
        np.testing.assert_array_equal(dst[j].depth_mm, frames[i].depth_mm)
        assert np.array_equal(dst[j].T_world_cam, frames[i].T_world_cam)
    with pytest.raises(DatasetError, match="already holds"):
        materialise_sequence(src, [1], tmp_path / "dst")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 12), st.integers(1, 12))
def test_round_trip_property(seed: int, width: int, height: int) -> None:
    # Any image size and any rigid pose survive bit-exactly (17 significant digits in the pose text).
    intr = Intrinsics(width, height, 10.0, 10.0, width / 2, height / 2)
    frames = _frames(2, intr, seed)
    with tempfile.TemporaryDirectory() as tmp:
        write_sequence(Path(tmp) / "s", frames, intr)
        seq = read_sequence(Path(tmp) / "s")
        for a, b in zip(frames, seq, strict=True):
            assert np.array_equal(a.color, b.color) and np.array_equal(a.depth_mm, b.depth_mm)
            assert np.array_equal(a.T_world_cam, b.T_world_cam)
