"""Bus messages to MCAP, readable in Foxglove, written by Foxglove's SDK (`foxglove-sdk`).

The recorder is one MCAP sink on the `foxglove.Context` of a flightd.record.publish.Publisher: what
the publisher logs (Foxglove's built-in protobuf messages for images, calibration, annotations,
clouds, transforms, the 3D scene and logs; flightd's own messages as JSON under schemas generated
from their dataclasses) goes into the file, through the SDK's MCAP writer (zstd chunks, indexes,
summary). The live WebSocket server (flightd.record.live) is another sink on the same context.
With `replay_inputs=True` every camera and ToF frame is also written losslessly on `/replay/camera`
and `/replay/tof` (flightd.record.frames: the exact array and its original timestamp), which is what
`flightd replay` reruns perception and tracking on; odometry and servo feedback replay from their
JSON channels, whose floats round-trip exactly.

Time base: every message's log time (and publish time) is Unix nanoseconds given by the caller. In
the daemon (flightd.record.task) that is the moment the recorder received it on the autopilot's
clock made Unix (flightd.record.timebase: the autopilot's SYSTEM_TIME, else the TIMESYNC-synced
boot clock pinned to the host's UTC once); standalone (tests, tools) it is a UtcClock. The
daemon clock's own stamp of each message (autopilot boot seconds once synced) stays in the JSON
payloads as `t_s`; the Foxglove `timestamp` fields carry it made Unix; `/clock` gives the offset.

Crash safety: chunks are bounded (`chunk_size`) and each one is handed to the OS as soon as the
writer emits it, and the chunk in progress is closed every `flush_period_s` (1 s) of log time or
wall time, whichever comes first (`tick()` covers a quiet recording). The SDK writes into a
`CommittedFile` (seeking disabled: it only appends): each hand-over is one positioned write of the
new records followed by a provisional end (DataEnd + Footer without summary + magic), which the
next hand-over overwrites. So after `kill -9` the file is a complete MCAP holding every message but
those of the last second: `mcap.reader.make_reader(f).iter_messages()` (it finds no summary and
reads the file through) and `NonSeekingReader` read it as it is, and so does Foxglove, which loads
a file without index by scanning it whole (slow for long flights: repair them first).
`flightd record repair` indexes it, and also recovers a file that really ends mid-record. The
write is not fsync'ed: a power cut can still lose what the OS had not yet written out.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer

from flightd.record.frames import encode_frame
from flightd.record.publish import REPLAY_PREFIX, Publisher
from flightd.record.to_json import to_jsonable

FLUSH_PERIOD_S = 1.0  # what a kill -9 can lose at most
CHUNK_SIZE = 4 * 1024 * 1024  # uncompressed bytes after which a chunk is closed (plus one message)
MAGIC = b"\x89MCAP0\r\n"

__all__ = [
    "CHUNK_SIZE",
    "FLUSH_PERIOD_S",
    "MAGIC",
    "REPLAY_PREFIX",
    "CommittedFile",
    "McapRecorder",
    "UtcClock",
    "pack_replay_input",
    "read_messages",
    "to_jsonable",
]

TIME_METADATA = {
    "log_time": "Unix ns at which the recorder received the message, on the autopilot's clock "
    "(SYSTEM_TIME offset, else the TIMESYNC-synced boot clock pinned to host UTC); never steps back",
    "timestamp": "Foxglove timestamp fields: the message's own stamp (t_s) in Unix ns",
    "t_s": "the daemon clock's stamp in JSON payloads: autopilot boot s once synced, host s before",
    "clock_channel": "/clock: t_s, t_unix_s, unix_offset_s and its source, once a second",
}


class UtcClock:
    """UTC nanoseconds that never step: the wall clock read once, then the monotonic clock's advance
    (an NTP step during a flight would otherwise tear the timeline)."""

    def __init__(self) -> None:
        self.utc0_ns = time.time_ns()
        self.mono0_ns = time.monotonic_ns()

    def __call__(self) -> int:
        return self.utc0_ns + time.monotonic_ns() - self.mono0_ns


def _provisional_end() -> bytes:
    rb = RecordBuilder()
    DataEnd(0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return bytes(rb.end()) + MAGIC


PROVISIONAL_END = _provisional_end()  # 50 bytes: a complete MCAP without summary ends here


def _pwrite_all(fd: int, parts: list[bytes | bytearray], offset: int) -> None:
    """One system call (no copy of the chunk); a short write, which a regular file does not do
    short of a full disk, is finished from a copy."""
    n = os.pwritev(fd, parts, offset)
    rest = b"".join(parts)[n:] if n < sum(len(p) for p in parts) else b""
    while rest:
        k = os.pwrite(fd, rest, offset + n)
        n, rest = n + k, rest[k:]


class CommittedFile:
    """The MCAP writer's output: what it writes is held here and `commit()`ed to the file in one
    positioned write, followed by PROVISIONAL_END, which the next commit overwrites. Between commits
    the file on disk is always a complete MCAP. The SDK's writer, with seeking disabled, needs only
    write() / flush() and seek() to where it already is."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pending = bytearray()
        self.committed = 0  # bytes of records on disk; PROVISIONAL_END follows them

    @property
    def pending(self) -> int:  # bytes written by the MCAP writer, not committed yet
        return len(self._pending)

    def write(self, data: bytes | bytearray | memoryview) -> int:
        self._pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self._pending)

    def seek(self, offset: int, whence: int = 0) -> int:
        pos = self.tell()
        if (whence == os.SEEK_CUR and offset == 0) or (whence == os.SEEK_SET and offset == pos):
            return pos
        raise OSError(f"recording file is append-only (seek to {offset}, whence {whence})")

    def flush(self) -> None:
        self.commit()

    def commit(self, *, final: bool = False) -> None:
        _pwrite_all(self._fd, [self._pending] if final else [self._pending, PROVISIONAL_END], self.committed)
        self.committed += len(self._pending)
        self._pending.clear()  # after the write: a failed one (disk full) is retried next time
        if final:
            os.ftruncate(self._fd, self.committed)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class McapRecorder:
    """One MCAP file (see the module doc): a sink on `publisher`'s context (default: a publisher of
    its own, for standalone use). `clock_ns`: Unix ns for messages recorded without an explicit
    log time (default: a UtcClock started now); it also times the wall-clock flushes."""

    def __init__(
        self,
        path: str | Path,
        *,
        flush_period_s: float = FLUSH_PERIOD_S,
        replay_inputs: bool = False,
        chunk_size: int = CHUNK_SIZE,
        clock_ns: Callable[[], int] | None = None,
        publisher: Publisher | None = None,
    ) -> None:
        self.path = Path(path)
        self.replay_inputs = replay_inputs
        self.now_ns: Callable[[], int] = clock_ns or UtcClock()
        self.publisher = publisher if publisher is not None else Publisher(foxglove.Context())
        self.publisher.replay_inputs = replay_inputs
        self._out = CommittedFile(self.path)
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd,
            profile="",
            chunk_size=chunk_size,
            disable_seeking=True,  # CommittedFile appends only
            compression_threads=0,  # zstd on this (the writer's) thread, not on every core
        )
        self._writer = foxglove.open_mcap(self._out, context=self.publisher.ctx, writer_options=options)
        self._writer.write_metadata("flightd.time", {**TIME_METADATA, "start_unix_ns": str(self.now_ns())})
        self._writer.flush()  # an empty but complete MCAP from the start
        self._logged0 = self.publisher.logged
        self.flush_period_ns = flush_period_s * 1e9
        self._last_flush_ns: int | None = None  # clock time of the last flush
        self._last_flush_log_ns = 0  # newest log time in the file at the last flush
        self._unflushed = 0
        self.flushed_messages = 0  # what a kill -9 now would leave in the file
        self.last_log_time_ns = 0
        self.on_flush: Callable[[McapRecorder], None] | None = None  # after each flush, on its thread
        self.closed = False

    @property
    def messages(self) -> int:
        """Messages written since the file was opened (every channel of the context)."""
        return self.publisher.logged - self._logged0

    def wrote(self, t_ns: int) -> None:
        """After the publisher logged messages at log time `t_ns`: hand a closed chunk to the OS at
        once, and flush once a period of log time has passed."""
        if self.closed:
            return
        n = self.messages
        self._unflushed = n - self.flushed_messages
        self.last_log_time_ns = max(self.last_log_time_ns, t_ns)
        if self._out.pending:  # the writer emitted a chunk: to the OS now
            self._out.commit()
        if self._last_flush_ns is None or t_ns - self._last_flush_log_ns >= self.flush_period_ns:
            self.flush()  # the first message at once (channels visible), then every period of data
        else:
            self.tick()

    def tick(self) -> None:
        """Flush if a period of wall-clock time passed since the last flush: call it now and then
        on the writer's thread, so a recording that went quiet still reaches the disk."""
        if self.closed:
            return
        if self.messages != self.flushed_messages and (
            self._last_flush_ns is None or self.now_ns() - self._last_flush_ns >= self.flush_period_ns
        ):
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (no fsync: a kill -9 keeps it)."""
        if self.closed:
            return
        self._writer.flush()  # ends with CommittedFile.flush(): the commit
        self._last_flush_ns = self.now_ns()
        self._last_flush_log_ns = self.last_log_time_ns
        self.flushed_messages = self.messages
        self._unflushed = 0
        if self.on_flush is not None:
            self.on_flush(self)

    def record(
        self,
        topic: str,
        msg: Any,
        packed: bytes | None = None,
        log_time_ns: int | None = None,
        extra: Any = None,
    ) -> None:
        """Write one bus message, logged at `log_time_ns` (Unix ns; default: now on this recorder's
        clock). `packed`: the lossless replay copy of a camera / ToF frame, already made by
        `pack_replay_input` in another thread."""
        if self.closed:
            return
        t_ns = self.now_ns() if log_time_ns is None else int(log_time_ns)
        self.publisher.publish(topic, msg, packed, t_ns, extra)
        self.wrote(t_ns)

    def close(self) -> None:
        """Finish the file: summary, indexes and footer (a clean stop leaves an indexed MCAP)."""
        if not self.closed:
            self.closed = True
            try:
                self._writer.close()
                self._out.commit(final=True)
            finally:
                self._out.close()


def pack_replay_input(msg: Any, zstd_level: int | None = None) -> bytes:
    """The lossless replay record of a CameraFrame or ToFFrame (flightd.record.frames)."""
    header: dict[str, Any] = {"t_s": float(msg.t_s), "frame_id": int(msg.frame_id)}
    if type(msg).__name__ == "CameraFrame":
        angle = msg.arm_angle_rad
        header["kind"] = "rgb"
        header["arm_angle_rad"] = float(angle) if angle is not None and math.isfinite(angle) else None
        return encode_frame(header, msg.image, zstd_level=zstd_level)
    header["kind"] = "tof"
    return encode_frame(header, msg.points_m, zstd_level=zstd_level)


def read_messages(path: str | Path) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, decoded JSON) of every complete message on a JSON channel (flightd's
    own messages; the protobuf and replay channels are skipped), also from a file cut short by a
    crash (the truncated tail is ignored)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader

    out: list[tuple[str, int, dict[str, Any]]] = []
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    if rec.message_encoding == "json":
                        channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is not None:
                        out.append((topic, rec.log_time, json.loads(rec.data)))
                elif isinstance(rec, Chunk):
                    continue
        except (McapError, EOFError, ValueError, struct_error()):
            pass  # the tail a crash cut off
    return out


def struct_error() -> type[Exception]:
    import struct

    return struct.error
