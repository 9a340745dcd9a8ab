"""7-Scenes layout RGB-D sequences: read, validate and write (a real 7-Scenes download loads unchanged).

Layout (Microsoft RGB-D 7-Scenes):
    SCENE_ROOT/
        TrainSplit.txt          lines "sequence1", "sequence3", ... meaning seq-01, seq-03
        TestSplit.txt
        seq-01/
            frame-000000.color.png   8-bit RGB (OpenCV decodes BGR; converted to RGB here)
            frame-000000.depth.png   16-bit grey, z-depth in millimetres; 0 and 65535 invalid
            frame-000000.pose.txt    4x4 T_world_cam (camera-to-world), whitespace separated
            intrinsics.json          optional (written by flightd's generator): overrides the
                                     7-Scenes default intrinsics for this sequence

Frames: camera optical (x right, y down, z forward); `T_world_cam` maps camera points to the world.
In the real 7-Scenes data colour and depth come from two Kinect cameras and are not registered;
the nominal intrinsics (585, 585, 320, 240) belong to the depth camera. Synthetic sequences written
by `flightd.vo.synth` are registered exactly.

Opening a sequence validates what is cheap to validate for every frame: all three files per frame,
contiguous numbering, every pose rigid, and each PNG's header (signature, size, bit depth, colour
type; 33 bytes each). Pixel data is decoded lazily in `Sequence[i]`, which raises `DatasetError`
naming the file if a PNG does not decode. Files that are not frame files are not errors (real
downloads carry none, but editors leave backups): they are counted in `Sequence.ignored_files`.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from flightd.vo.poses import check_rigid

__all__ = [
    "DEPTH_INVALID_MM",
    "SEVEN_SCENES",
    "DatasetError",
    "Intrinsics",
    "RgbdFrame",
    "Sequence",
    "format_pose",
    "materialise_sequence",
    "read_pose_file",
    "read_sequence",
    "read_splits",
    "seq_dir_name",
    "write_scene",
    "write_sequence",
    "write_splits",
]

DEPTH_INVALID_MM = 65535  # 7-Scenes marks missing depth with 65535; 0 is treated as invalid too
INTRINSICS_FILE = "intrinsics.json"
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}

_FRAME_RE = re.compile(r"^frame-(\d{6})\.(color\.png|depth\.png|pose\.txt)$")
_SPLIT_RE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)
_SEQ_RE = re.compile(r"^seq-(\d+)$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_GREY, _PNG_RGB, _PNG_RGBA = 0, 2, 6


class DatasetError(ValueError):
    """A dataset file is missing, malformed or inconsistent; the message names the file."""


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres at integer coordinates (OpenCV)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics: image size must be positive, is {self.width}x{self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Intrinsics: {name} must be finite, is {getattr(self, name)}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics: focal lengths must be positive, are fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by `factor` (as cv2.resize does it).

        Width and height round to the nearest pixel; the principal point maps through the pixel-centre
        convention u' = (u + 0.5) * f - 0.5, so a 640x480 image with cx = 319.5 halves to cx = 159.5.
        """
        if not factor > 0:
            raise ValueError(f"Intrinsics.scaled: factor must be > 0, is {factor}")
        return Intrinsics(
            width=round(self.width * factor),
            height=round(self.height * factor),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    def to_json(self) -> dict[str, float | int]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, object], source: str = "intrinsics") -> Intrinsics:
        keys = {"width", "height", "fx", "fy", "cx", "cy"}
        if set(d) != keys:
            raise DatasetError(f"{source}: intrinsics keys must be {sorted(keys)}, are {sorted(d)}")
        try:
            return cls(
                width=int(d["width"]),  # type: ignore[call-overload]
                height=int(d["height"]),  # type: ignore[call-overload]
                fx=float(d["fx"]),  # type: ignore[arg-type]
                fy=float(d["fy"]),  # type: ignore[arg-type]
                cx=float(d["cx"]),  # type: ignore[arg-type]
                cy=float(d["cy"]),  # type: ignore[arg-type]
            )
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{source}: bad intrinsics ({exc})") from exc


SEVEN_SCENES = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)


@dataclass(frozen=True, slots=True, eq=False)
class RgbdFrame:
    """One registered RGB-D frame: colour uint8 (H,W,3) RGB, depth uint16 (H,W) mm, T_world_cam."""

    index: int
    color: NDArray[np.uint8]
    depth_mm: NDArray[np.uint16]
    T_world_cam: NDArray[np.float64]

    def __post_init__(self) -> None:
        c, d = self.color, self.depth_mm
        if c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] != 3:
            raise ValueError(f"RgbdFrame {self.index}: color must be uint8 (H,W,3), is {c.dtype} {c.shape}")
        if d.dtype != np.uint16 or d.shape != c.shape[:2]:
            raise ValueError(
                f"RgbdFrame {self.index}: depth_mm must be uint16 {c.shape[:2]}, is {d.dtype} {d.shape}"
            )
        if self.T_world_cam.shape != (4, 4) or self.T_world_cam.dtype != np.float64:
            raise ValueError(
                f"RgbdFrame {self.index}: T_world_cam must be float64 (4,4), is {self.T_world_cam.dtype} {self.T_world_cam.shape}"
            )

    def depth_m(self) -> NDArray[np.float32]:
        """Depth in metres as float32, NaN where invalid (0 or 65535)."""
        d = self.depth_mm
        out = d.astype(np.float32) * np.float32(1e-3)
        out[(d == 0) | (d == DEPTH_INVALID_MM)] = np.nan
        return out


def _frame_name(frame_id: int, kind: str) -> str:
    return f"frame-{frame_id:06d}.{kind}"


def seq_dir_name(number: int) -> str:
    """7-Scenes directory name of sequence `number` (1 -> 'seq-01')."""
    return f"seq-{number:02d}"


def read_pose_file(path: Path) -> NDArray[np.float64]:
    """A 7-Scenes pose file (16 numbers, any whitespace) as a rigid 4x4 T_world_cam."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read pose file ({exc})") from exc
    tokens = text.split()
    if len(tokens) != 16:
        raise DatasetError(f"{path}: pose file must hold 16 numbers, holds {len(tokens)}")
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise DatasetError(f"{path}: pose file has a non-number ({exc})") from exc
    try:
        return check_rigid(np.array(values).reshape(4, 4), str(path))
    except ValueError as exc:
        raise DatasetError(str(exc)) from exc


def _png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit_depth, colour_type) from a PNG's IHDR chunk, without decoding pixels."""
    try:
        with path.open("rb") as f:
            head = f.read(33)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read PNG ({exc})") from exc
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DatasetError(f"{path}: not a PNG file (bad signature or header)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    return width, height, bit_depth, colour_type


def _read_color(path: Path) -> NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # BGR, alpha dropped, 16-bit reduced to 8
    if img is None:
        raise DatasetError(f"{path}: cannot decode colour PNG")
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def _read_depth(path: Path) -> NDArray[np.uint16]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot decode depth PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DatasetError(f"{path}: depth must be single-channel uint16, is {img.dtype} shape {img.shape}")
    return cast(NDArray[np.uint16], img)


class Sequence:
    """A 7-Scenes sequence directory, validated on open, frames decoded lazily.

    `seq[i]` is the i-th frame in order (0 <= i < len, negative indices count from the end); its
    `RgbdFrame.index` is the frame number in the file names (`frame_ids[i]`).
    """

    def __init__(self, path: str | os.PathLike[str], intrinsics: Intrinsics | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: sequence directory does not exist")
        found: dict[int, set[str]] = {}
        ignored: list[str] = []
        for entry in sorted(os.listdir(self.path)):
            m = _FRAME_RE.match(entry)
            if m is None:
                if entry != INTRINSICS_FILE:
                    ignored.append(entry)
                continue
            found.setdefault(int(m.group(1)), set()).add(m.group(2))
        if not found:
            raise DatasetError(f"{self.path}: no frame-XXXXXX.* files in sequence directory")
        self.ignored_files: tuple[str, ...] = tuple(ignored)

        first, last = min(found), max(found)
        ids = list(range(first, last + 1))
        for fid in ids:
            for kind in ("color.png", "depth.png", "pose.txt"):
                if kind not in found.get(fid, ()):
                    # Missing file of an existing frame, or a gap in the numbering.
                    raise DatasetError(
                        f"{self.path / _frame_name(fid, kind)}: missing (frames {first}..{last} expected contiguous)"
                    )
        self.frame_ids: tuple[int, ...] = tuple(ids)

        self.intrinsics = intrinsics if intrinsics is not None else self._read_intrinsics()
        self._poses = np.stack([read_pose_file(self._file(fid, "pose.txt")) for fid in ids])
        self._check_png_headers()

    def _read_intrinsics(self) -> Intrinsics:
        p = self.path / INTRINSICS_FILE
        if not p.exists():
            return SEVEN_SCENES
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{p}: cannot read intrinsics ({exc})") from exc
        if not isinstance(d, dict):
            raise DatasetError(f"{p}: intrinsics must be a JSON object")
        return Intrinsics.from_json(d, str(p))

    def _check_png_headers(self) -> None:
        want = (self.intrinsics.width, self.intrinsics.height)
        for fid in self.frame_ids:
            cp, dp = self._file(fid, "color.png"), self._file(fid, "depth.png")
            cw, ch, cbits, ctype = _png_header(cp)
            if ctype not in (_PNG_RGB, _PNG_RGBA) or cbits != 8:
                raise DatasetError(f"{cp}: colour must be 8-bit RGB(A), is {cbits}-bit colour type {ctype}")
            if (cw, ch) != want:
                raise DatasetError(f"{cp}: colour is {cw}x{ch}, intrinsics say {want[0]}x{want[1]}")
            dw, dh, dbits, dtype = _png_header(dp)
            if dtype != _PNG_GREY or dbits != 16:
                raise DatasetError(
                    f"{dp}: depth must be 16-bit grey (uint16 mm), is {dbits}-bit colour type {dtype}"
                )
            if (dw, dh) != (cw, ch):
                raise DatasetError(f"{dp}: depth is {dw}x{dh}, colour {cp.name} is {cw}x{ch}")

    def _file(self, frame_id: int, kind: str) -> Path:
        return self.path / _frame_name(frame_id, kind)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _position(self, i: int) -> int:
        n = len(self.frame_ids)
        j = i + n if i < 0 else i
        if not 0 <= j < n:
            raise IndexError(f"{self.path}: frame position {i} out of range for {n} frames")
        return j

    def __getitem__(self, i: int) -> RgbdFrame:
        j = self._position(i)
        fid = self.frame_ids[j]
        color = _read_color(self._file(fid, "color.png"))
        depth = _read_depth(self._file(fid, "depth.png"))
        if depth.shape != color.shape[:2]:
            raise DatasetError(
                f"{self._file(fid, 'depth.png')}: depth {depth.shape} differs from colour {color.shape[:2]}"
            )
        return RgbdFrame(index=fid, color=color, depth_mm=depth, T_world_cam=self._poses[j].copy())

    def __iter__(self) -> Iterator[RgbdFrame]:
        for j in range(len(self)):
            yield self[j]

    def color(self, i: int) -> NDArray[np.uint8]:
        """Colour of the i-th frame only, uint8 RGB (H,W,3) (no depth decode)."""
        return _read_color(self.color_path(i))

    def depth_mm(self, i: int) -> NDArray[np.uint16]:
        """Depth of the i-th frame only, uint16 mm (H,W) (no colour decode)."""
        return _read_depth(self.depth_path(i))

    def pose(self, i: int) -> NDArray[np.float64]:
        """T_world_cam of the i-th frame (4,4)."""
        return self._poses[self._position(i)].copy()

    def poses(self) -> NDArray[np.float64]:
        """(N,4,4) T_world_cam of every frame (read and validated on open; no PNG is decoded)."""
        return self._poses.copy()

    def color_path(self, i: int) -> Path:
        return self._file(self.frame_ids[self._position(i)], "color.png")

    def depth_path(self, i: int) -> Path:
        return self._file(self.frame_ids[self._position(i)], "depth.png")

    def pose_path(self, i: int) -> Path:
        return self._file(self.frame_ids[self._position(i)], "pose.txt")

    def __repr__(self) -> str:
        return f"Sequence({str(self.path)!r}, frames={len(self)}, intrinsics={self.intrinsics})"


def read_sequence(path: str | os.PathLike[str], intrinsics: Intrinsics | None = None) -> Sequence:
    """Open and validate a sequence directory. `intrinsics` overrides intrinsics.json and the default."""
    return Sequence(path, intrinsics)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _encode_png(img: np.ndarray, what: str) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise DatasetError(f"{what}: PNG encoding failed")
    return buf.tobytes()


def format_pose(T: NDArray[np.float64]) -> str:
    """Pose text like 7-Scenes' (4 tab-separated rows) with 17 significant digits (exact round trip)."""
    return "".join("\t".join(f"{v:.16e}" for v in row) + "\t\n" for row in T)


def write_sequence(
    path: str | os.PathLike[str],
    frames: Iterable[RgbdFrame],
    intrinsics: Intrinsics,
    *,
    overwrite: bool = False,
) -> int:
    """Write frames as a 7-Scenes sequence directory plus intrinsics.json; returns the frame count.

    Frames are numbered 0..n-1 in iteration order (`RgbdFrame.index` is not used, so sub-sequences
    write contiguous). Every file goes to a hidden temporary name first and is renamed into place, so
    a crash leaves no half-written frame file. An existing directory with frame files is refused
    unless `overwrite`, which then removes stale frame files past the new count.
    """
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    old = [e for e in os.listdir(out) if _FRAME_RE.match(e)]
    if old and not overwrite:
        raise DatasetError(f"{out}: already holds {len(old)} frame files (pass overwrite=True)")
    n = 0
    for frame in frames:
        what = f"{out / _frame_name(n, '*')} (source frame {frame.index})"
        if frame.color.shape[:2] != (intrinsics.height, intrinsics.width):
            raise DatasetError(
                f"{what}: image {frame.color.shape[1]}x{frame.color.shape[0]} differs from intrinsics {intrinsics.width}x{intrinsics.height}"
            )
        try:
            T = check_rigid(frame.T_world_cam, what)
        except ValueError as exc:
            raise DatasetError(str(exc)) from exc
        _atomic_write(
            out / _frame_name(n, "color.png"), _encode_png(cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR), what)
        )
        _atomic_write(out / _frame_name(n, "depth.png"), _encode_png(frame.depth_mm, what))
        _atomic_write(out / _frame_name(n, "pose.txt"), format_pose(T).encode())
        n += 1
    if n == 0:
        raise DatasetError(f"{out}: no frames to write")
    for e in old:
        m = _FRAME_RE.match(e)
        if m is not None and int(m.group(1)) >= n:
            (out / e).unlink()
    _atomic_write(out / INTRINSICS_FILE, (json.dumps(intrinsics.to_json(), indent=1) + "\n").encode())
    return n


def materialise_sequence(
    src: Sequence, positions: Iterable[int], dst: str | os.PathLike[str], *, overwrite: bool = False
) -> int:
    """Copy the frames at `positions` of `src` into a new sequence directory, numbered 0..n-1.

    Files are copied byte for byte (no re-encoding, so pixels and poses are exact), each to a hidden
    temporary name and renamed; the source's intrinsics are written as intrinsics.json. Returns the
    frame count.
    """
    out = Path(dst)
    out.mkdir(parents=True, exist_ok=True)
    old = [e for e in os.listdir(out) if _FRAME_RE.match(e)]
    if old and not overwrite:
        raise DatasetError(f"{out}: already holds {len(old)} frame files (pass overwrite=True)")
    n = 0
    for pos in positions:
        fid = src.frame_ids[src._position(int(pos))]
        for kind in ("color.png", "depth.png", "pose.txt"):
            target = out / _frame_name(n, kind)
            tmp = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(src._file(fid, kind), tmp)
            os.replace(tmp, target)
        n += 1
    if n == 0:
        raise DatasetError(f"{out}: no frames to copy from {src.path}")
    for e in old:
        m = _FRAME_RE.match(e)
        if m is not None and int(m.group(1)) >= n:
            (out / e).unlink()
    _atomic_write(out / INTRINSICS_FILE, (json.dumps(src.intrinsics.to_json(), indent=1) + "\n").encode())
    return n


def write_splits(root: str | os.PathLike[str], train: Iterable[int], test: Iterable[int]) -> None:
    """TrainSplit.txt / TestSplit.txt listing sequence numbers ('sequence3' for seq-03)."""
    out = Path(root)
    for fname, numbers in ((SPLIT_FILES["train"], train), (SPLIT_FILES["test"], test)):
        _atomic_write(out / fname, "".join(f"sequence{k}\n" for k in sorted(numbers)).encode())


def read_splits(scene_root: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """{'train': [...], 'test': [...]} sequence directories named by TrainSplit.txt / TestSplit.txt."""
    root = Path(scene_root)
    out: dict[str, list[Path]] = {}
    for split, fname in SPLIT_FILES.items():
        p = root / fname
        try:
            lines = p.read_text().splitlines()
        except OSError as exc:
            raise DatasetError(f"{p}: cannot read split file ({exc})") from exc
        dirs: list[Path] = []
        for lineno, line in enumerate(lines, 1):
            s = line.strip()
            if not s:
                continue
            m = _SPLIT_RE.match(s)
            if m is None:
                raise DatasetError(f"{p}:{lineno}: expected 'sequenceN', got {s!r}")
            d = root / seq_dir_name(int(m.group(1)))
            if not d.is_dir():
                raise DatasetError(f"{d}: listed in {p.name} line {lineno} but does not exist")
            dirs.append(d)
        out[split] = dirs
    return out


def write_scene(
    root: str | os.PathLike[str],
    train: Mapping[str, Iterable[RgbdFrame]],
    test: Mapping[str, Iterable[RgbdFrame]],
    intrinsics: Intrinsics,
    *,
    overwrite: bool = False,
) -> dict[str, int]:
    """Write a scene root: each named sequence ('seq-NN') plus TrainSplit.txt / TestSplit.txt.

    Returns frames written per sequence name. Split files are written last, so a scene root with
    split files is complete.
    """
    out = Path(root)
    counts: dict[str, int] = {}
    numbers: dict[str, list[int]] = {"train": [], "test": []}
    for split, seqs in (("train", train), ("test", test)):
        for name, frames in seqs.items():
            m = _SEQ_RE.match(name)
            if m is None:
                raise DatasetError(f"{out / name}: sequence names must look like 'seq-01'")
            if name in counts:
                raise DatasetError(f"{out / name}: sequence in both train and test")
            counts[name] = write_sequence(out / name, frames, intrinsics, overwrite=overwrite)
            numbers[split].append(int(m.group(1)))
    write_splits(out, numbers["train"], numbers["test"])
    return counts
