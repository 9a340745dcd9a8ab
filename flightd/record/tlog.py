"""MAVLink traffic to a standard .tlog (as MAVProxy and QGroundControl write and replay it):
each frame preceded by its receive time as a big-endian uint64 of microseconds since the Unix epoch."""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import BinaryIO

TLOG_FLUSH_PERIOD_S = 1.0  # a kill -9 loses at most this much


class TlogWriter:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115  (owned until close())
        self._last_flush = time.monotonic()
        self.frames = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        t = time.time() if t_unix_s is None else t_unix_s
        self._f.write(struct.pack(">Q", int(t * 1e6)) + bytes(frame))
        self.frames += 1
        now = time.monotonic()
        if now - self._last_flush >= TLOG_FLUSH_PERIOD_S:
            self._f.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()
