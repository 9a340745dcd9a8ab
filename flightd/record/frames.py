"""Lossless sensor frames for replay: a small JSON header and the array as .npy bytes (pure codec).

    record = uint32 little-endian header length | header (UTF-8 JSON) | array (numpy .npy format)

The header carries what the bus message carries besides the array (`t_s`, `frame_id`,
`arm_angle_rad`). The .npy bytes keep dtype, shape and every value (NaN included) exactly; the
MCAP writer's zstd chunk compression makes them small. JPEG and the subsampled Foxglove cloud are
for viewing; replay reads only these.
"""

from __future__ import annotations

import io
import json
import struct
from typing import Any

import numpy as np

ENCODING = "flightd.frame.v1"  # MCAP channel message_encoding of these records
_LEN = struct.Struct("<I")
MAX_HEADER_BYTES = 64 * 1024  # a longer header is a corrupt record, not a frame


class FrameCodecError(ValueError):
    """A record that is not a frame written by `encode_frame`."""


def encode_frame(header: dict[str, Any], array: Any) -> bytes:
    h = json.dumps(header, sort_keys=True, allow_nan=False).encode()
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return _LEN.pack(len(h)) + h + buf.getvalue()


def decode_frame(data: bytes) -> tuple[dict[str, Any], np.ndarray]:
    if len(data) < _LEN.size:
        raise FrameCodecError(f"frame record of {len(data)} bytes is shorter than its length field")
    (n,) = _LEN.unpack_from(data)
    if n > MAX_HEADER_BYTES or _LEN.size + n > len(data):
        raise FrameCodecError(f"frame header length {n} does not fit a {len(data)}-byte record")
    try:
        header = json.loads(data[_LEN.size : _LEN.size + n])
        array = np.load(io.BytesIO(data[_LEN.size + n :]), allow_pickle=False)
    except (ValueError, EOFError, OSError) as e:
        raise FrameCodecError(f"frame record unreadable: {e}") from None
    if not isinstance(header, dict):
        raise FrameCodecError("frame header is not a JSON object")
    return header, array
