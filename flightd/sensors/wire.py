"""Framing of sensor frames on a byte stream (simulator -> daemon's `sim` backend, and recordings).

One frame on the wire:

    magic  u32  0x46444653 ("SFDF" little-endian)     header_len u16   version u8   kind u8
    frame_id u64   t_s f64   dtype u8   ndim u8   shape ndim x u32   extra_len u32   payload_len u64
    extra: UTF-8 JSON (pose truth, exposure, arm angle ...)   payload: C-order array bytes

The decoder is a pure incremental parser: it never raises on garbage, resynchronises on the magic,
refuses absurd sizes (counted as `rejected`), and returns whole frames only.
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAGIC = 0x46444653
VERSION = 1
_HEAD = struct.Struct("<IHBBQdBB")  # magic, header_len, version, kind, frame_id, t_s, dtype, ndim
_TAIL = struct.Struct("<IQ")  # extra_len, payload_len
MAX_NDIM = 4
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # a 4K RGB frame is 25 MB; anything bigger is corruption
MAX_EXTRA_BYTES = 1024 * 1024

DTYPES = {0: np.uint8, 1: np.uint16, 2: np.float32, 3: np.float64, 4: np.int32}
DTYPE_CODES = {np.dtype(v): k for k, v in DTYPES.items()}


class FrameKind(enum.IntEnum):
    RGB = 1
    TOF = 2
    DEPTH = 3  # depth image (uint16 mm or float32 m)
    RGBD = 4  # registered colour + depth for vision odometry: uint8 (H, W, 5), see pack_rgbd


@dataclass(frozen=True, slots=True, eq=False)
class WireFrame:
    kind: FrameKind
    frame_id: int
    t_s: float
    array: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


def encode_frame(
    kind: FrameKind, frame_id: int, t_s: float, array: np.ndarray, extra: dict[str, Any] | None = None
) -> list[bytes | memoryview]:
    """Header + payload as a list of buffers (for writelines: the array is not copied)."""
    arr = np.ascontiguousarray(array)
    code = DTYPE_CODES.get(arr.dtype)
    if code is None:
        raise ValueError(
            f"dtype {arr.dtype} cannot be framed; allowed: {sorted(str(np.dtype(d)) for d in DTYPES.values())}"
        )
    if not 1 <= arr.ndim <= MAX_NDIM:
        raise ValueError(f"array must have 1..{MAX_NDIM} dimensions, has {arr.ndim}")
    extra_b = json.dumps(extra or {}, separators=(",", ":")).encode()
    shape = struct.pack(f"<{arr.ndim}I", *arr.shape)
    header_len = _HEAD.size + len(shape) + _TAIL.size
    head = _HEAD.pack(MAGIC, header_len, VERSION, int(kind), frame_id, t_s, code, arr.ndim) + shape
    head += _TAIL.pack(len(extra_b), arr.nbytes)
    return [head, extra_b, memoryview(arr).cast("B")]  # type: ignore[arg-type]  # ndarray is a buffer


class FrameDecoder:
    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.rejected = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> list[WireFrame]:
        self._buf += data
        out: list[WireFrame] = []
        while True:
            f = self._next()
            if f is None:
                return out
            out.append(f)

    def _resync(self) -> None:
        idx = self._buf.find(struct.pack("<I", MAGIC), 1)
        drop = idx if idx > 0 else max(0, len(self._buf) - 3)
        self.skipped_bytes += drop
        del self._buf[:drop]

    def _next(self) -> WireFrame | None:
        while True:
            if len(self._buf) < _HEAD.size:
                return None
            magic, header_len, version, kind, frame_id, t_s, dtype, ndim = _HEAD.unpack_from(self._buf)
            if magic != MAGIC:
                self._resync()
                continue
            expect_len = _HEAD.size + 4 * ndim + _TAIL.size
            if (
                version != VERSION
                or not 1 <= ndim <= MAX_NDIM
                or header_len != expect_len
                or dtype not in DTYPES
                or kind not in FrameKind._value2member_map_
            ):
                self.rejected += 1
                self._resync()
                continue
            if len(self._buf) < header_len:
                return None
            shape = struct.unpack_from(f"<{ndim}I", self._buf, _HEAD.size)
            extra_len, payload_len = _TAIL.unpack_from(self._buf, _HEAD.size + 4 * ndim)
            item = np.dtype(DTYPES[dtype]).itemsize
            if (
                extra_len > MAX_EXTRA_BYTES
                or payload_len > MAX_PAYLOAD_BYTES
                or payload_len != item * int(np.prod(shape, dtype=np.int64))
            ):
                self.rejected += 1
                self._resync()
                continue
            total = header_len + extra_len + payload_len
            if len(self._buf) < total:
                return None
            try:
                extra = json.loads(bytes(self._buf[header_len : header_len + extra_len]) or b"{}")
                if not isinstance(extra, dict):
                    raise ValueError("extra is not an object")
            except ValueError:
                self.rejected += 1
                del self._buf[:total]
                continue
            # One copy out of the buffer (a slice and bytes() would make two of a 4.7 MB frame); the
            # view on the buffer is gone before the buffer is trimmed.
            arr = (
                np.frombuffer(
                    self._buf, dtype=DTYPES[dtype], count=payload_len // item, offset=header_len + extra_len
                )
                .reshape(shape)
                .copy()
            )
            del self._buf[:total]
            self.frames += 1
            return WireFrame(FrameKind(kind), frame_id, t_s, arr, extra)


def pack_rgbd(color: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """One RGBD frame as uint8 (H, W, 5): RGB bytes, then the uint16 depth (mm) as 2 little-endian bytes.

    One array keeps colour and depth of a capture together on the wire (one frame id, one time).
    """
    if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"pack_rgbd: color must be uint8 (H, W, 3), is {color.dtype} {color.shape}")
    if depth_mm.dtype != np.uint16 or depth_mm.shape != color.shape[:2]:
        raise ValueError(
            f"pack_rgbd: depth must be uint16 {color.shape[:2]}, is {depth_mm.dtype} {depth_mm.shape}"
        )
    out = np.empty((*color.shape[:2], 5), np.uint8)
    out[..., :3] = color
    out[..., 3:] = depth_mm.astype("<u2", copy=False).view(np.uint8).reshape(*color.shape[:2], 2)
    return out


def unpack_rgbd(array: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(color uint8 (H, W, 3), depth uint16 mm (H, W)) from `pack_rgbd`'s layout; None when malformed."""
    if not (
        isinstance(array, np.ndarray) and array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 5
    ):
        return None
    if array.shape[0] == 0 or array.shape[1] == 0:
        return None
    color = np.ascontiguousarray(array[..., :3])
    depth = (
        np.ascontiguousarray(array[..., 3:])
        .view("<u2")
        .reshape(array.shape[:2])
        .astype(np.uint16, copy=False)
    )
    return color, depth
