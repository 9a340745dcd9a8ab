"""Lossless sensor frames for replay: a small JSON header and the array as .npy bytes (pure codec).

    record = uint32 little-endian header length | header (UTF-8 JSON) | array (numpy .npy format)

The header carries what the bus message carries besides the array (`t_s`, `frame_id`,
`arm_angle_rad`). The .npy bytes keep dtype, shape and every value (NaN included) exactly. With
`zstd_level` they are zstd-compressed here (header `"compression": "zstd"`), so the recorder can
compress frames in parallel threads rather than in the MCAP writer's single chunk compressor (a
1440x1080 frame takes ~30 ms to compress on a 2-vCPU machine). JPEG and the subsampled Foxglove
cloud are for viewing; replay reads only these.
"""

from __future__ import annotations

import io
import json
import struct
from typing import Any

import numpy as np
import zstandard

ENCODING = "flightd.frame.v1"  # MCAP channel message_encoding of these records
_LEN = struct.Struct("<I")
MAX_HEADER_BYTES = 64 * 1024  # a longer header is a corrupt record, not a frame
MAX_FRAME_BYTES = 512 * 1024 * 1024  # an array inflating beyond this is a corrupt record


class FrameCodecError(ValueError):
    """A record that is not a frame written by `encode_frame`."""


def encode_frame(header: dict[str, Any], array: Any, *, zstd_level: int | None = None) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    body = buf.getvalue()
    if zstd_level is not None:
        header = {**header, "compression": "zstd"}
        body = zstandard.ZstdCompressor(level=zstd_level).compress(body)  # releases the GIL
    h = json.dumps(header, sort_keys=True, allow_nan=False).encode()
    return _LEN.pack(len(h)) + h + body


def decode_frame(data: bytes) -> tuple[dict[str, Any], np.ndarray]:
    if len(data) < _LEN.size:
        raise FrameCodecError(f"frame record of {len(data)} bytes is shorter than its length field")
    (n,) = _LEN.unpack_from(data)
    if n > MAX_HEADER_BYTES or _LEN.size + n > len(data):
        raise FrameCodecError(f"frame header length {n} does not fit a {len(data)}-byte record")
    try:
        header = json.loads(data[_LEN.size : _LEN.size + n])
        if not isinstance(header, dict):
            raise FrameCodecError("frame header is not a JSON object")
        body = data[_LEN.size + n :]
        if header.get("compression") == "zstd":
            body = zstandard.ZstdDecompressor().decompress(body, max_output_size=MAX_FRAME_BYTES)
        elif "compression" in header:
            raise FrameCodecError(f"frame compression {header['compression']!r} unknown")
        array = np.load(io.BytesIO(body), allow_pickle=False)
    except (ValueError, EOFError, OSError, zstandard.ZstdError) as e:
        if isinstance(e, FrameCodecError):
            raise
        raise FrameCodecError(f"frame record unreadable: {e}") from None
    return header, array
