"""Bus messages to MCAP, readable in Foxglove.

Each topic becomes an MCAP channel with JSON message encoding and a JSON schema. Messages Foxglove
knows are written in its own schemas, so its panels show them without set-up:
- CameraFrame -> `foxglove.CompressedImage` (JPEG), ToFFrame -> `foxglove.PointCloud` (float32 x y z),
- Odometry -> `foxglove.PoseInFrame` on `/odometry` (plus the full message on `/odometry/raw`).
With `replay_inputs=True` every camera and ToF frame is also written losslessly on `/replay/camera`
and `/replay/tof` (flightd.record.frames: the exact array and its original timestamp), which is what
`flightd replay` reruns perception and tracking on; odometry and servo feedback replay from their
JSON channels, whose floats round-trip exactly.
Everything else (setpoints, detections, control states...) is written field by field under a
`flightd.<Type>` schema derived from the dataclass.

Crash safety: the writer closes its current chunk and flushes the file every `flush_period_s`
(1 s by default, in message time), so after `kill -9` at most that much is lost. The file then
has no summary section; `read_messages()` here, and Foxglove, read such a file sequentially.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import json
import math
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from flightd.record.frames import ENCODING as FRAME_ENCODING
from flightd.record.frames import encode_frame

FLUSH_PERIOD_S = 1.0  # what a kill -9 can lose at most
JPEG_QUALITY = 90
REPLAY_PREFIX = "/replay"  # lossless input channels: /replay/camera, /replay/tof

FOXGLOVE_COMPRESSED_IMAGE = {
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
FOXGLOVE_POINT_CLOUD = {
    "type": "object",
    "properties": {
        "timestamp": {"type": "object"},
        "frame_id": {"type": "string"},
        "pose": {"type": "object"},
        "point_stride": {"type": "integer"},
        "fields": {"type": "array"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
FOXGLOVE_POSE_IN_FRAME = {
    "type": "object",
    "properties": {
        "timestamp": {"type": "object"},
        "frame_id": {"type": "string"},
        "pose": {"type": "object"},
    },
}


def _stamp(t_s: float) -> dict[str, int]:
    t = max(0.0, t_s if math.isfinite(t_s) else 0.0)
    sec = int(t)
    return {"sec": sec, "nsec": round((t - sec) * 1e9) % 1_000_000_000}


def to_jsonable(v: Any) -> Any:
    """Dataclasses, enums, tuples, numpy scalars -> JSON values; NaN/inf -> null (JSON has none)."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: to_jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, dict):
        return {str(k): to_jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [to_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return to_jsonable(v.tolist()) if v.size <= 64 else {"shape": list(v.shape), "dtype": str(v.dtype)}
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def _schema_of(obj: Any) -> dict[str, Any]:
    props: dict[str, Any] = (
        {f.name: {} for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else {}
    )
    return {"type": "object", "title": type(obj).__name__, "properties": props}


class McapRecorder:
    def __init__(
        self, path: str | Path, *, flush_period_s: float = FLUSH_PERIOD_S, replay_inputs: bool = False
    ) -> None:
        self.path = Path(path)
        self.replay_inputs = replay_inputs
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115  (owned until close())
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024)
        self._writer.start(profile="", library="flightd")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.flush_period_s = flush_period_s
        self._last_flush_s = -math.inf
        self.messages = 0
        self.closed = False

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any] | None) -> int:
        if topic not in self._channels:
            if schema is None:  # binary replay frames: schemaless, their own message encoding
                self._channels[topic] = self._writer.register_channel(topic, FRAME_ENCODING, 0)
            else:
                sid = self._schemas.get(schema_name)
                if sid is None:
                    sid = self._writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
                    self._schemas[schema_name] = sid
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
            self._seq[topic] = 0
        return self._channels[topic]

    def _write(
        self, topic: str, schema_name: str, schema: dict[str, Any] | None, payload: Any, t_s: float
    ) -> None:
        if self.closed:
            return
        ch = self._channel(topic, schema_name, schema)
        t_ns = int(max(0.0, t_s) * 1e9) if math.isfinite(t_s) else 0
        self._seq[topic] += 1
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        self._writer.add_message(ch, log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq[topic])
        self.messages += 1
        if (
            not math.isfinite(self._last_flush_s)
            or t_s - self._last_flush_s >= self.flush_period_s
            or t_s < self._last_flush_s
        ):
            self.flush(t_s)

    def flush(self, t_s: float | None = None) -> None:
        self._writer.flush()
        if t_s is not None:
            self._last_flush_s = t_s

    def record(self, topic: str, msg: Any, packed: bytes | None = None) -> None:
        """Write one bus message (its own `t_s` is the log time). `packed`: the lossless replay copy
        of a camera / ToF frame, already made by `pack_replay_input` in another thread."""
        t_s = float(getattr(msg, "t_s", 0.0))
        kind = type(msg).__name__
        if self.replay_inputs and kind in ("CameraFrame", "ToFFrame"):
            data = packed if packed is not None else pack_replay_input(msg)
            self._write(f"{REPLAY_PREFIX}{topic}", "", None, data, float(msg.t_s))
        if kind == "CameraFrame":
            ok, jpg = cv2.imencode(".jpg", msg.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                self._write(
                    topic,
                    "foxglove.CompressedImage",
                    FOXGLOVE_COMPRESSED_IMAGE,
                    {
                        "timestamp": _stamp(t_s),
                        "frame_id": "camera",
                        "format": "jpeg",
                        "data": base64.b64encode(jpg.tobytes()).decode(),
                    },
                    t_s,
                )
            return
        if kind == "ToFFrame":
            pts = np.asarray(msg.points_m, dtype=np.float32).reshape(-1, 3)
            pts = pts[np.isfinite(pts).all(axis=1)][::4]  # every 4th valid point keeps files reasonable
            self._write(
                topic,
                "foxglove.PointCloud",
                FOXGLOVE_POINT_CLOUD,
                {
                    "timestamp": _stamp(t_s),
                    "frame_id": "tof",
                    "pose": {
                        "position": {"x": 0, "y": 0, "z": 0},
                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                    },
                    "point_stride": 12,
                    "fields": [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate("xyz")],
                    "data": base64.b64encode(pts.tobytes()).decode(),
                },
                t_s,
            )
            return
        if kind == "Odometry":
            w, x, y, z = msg.q_wxyz
            px, py, pz = msg.p_ned_m
            self._write(
                topic,
                "foxglove.PoseInFrame",
                FOXGLOVE_POSE_IN_FRAME,
                {
                    "timestamp": _stamp(t_s),
                    "frame_id": "world_ned",
                    "pose": {
                        "position": {"x": px, "y": py, "z": pz},
                        "orientation": {"x": x, "y": y, "z": z, "w": w},
                    },
                },
                t_s,
            )
            topic = f"{topic}/raw"
        self._write(topic, f"flightd.{kind}", _schema_of(msg), to_jsonable(msg), t_s)

    def close(self) -> None:
        if not self.closed:
            self._writer.finish()
            self._file.close()
            self.closed = True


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
    """(topic, log_time_ns, decoded JSON) of every complete message, also from a file cut short by a
    crash (the truncated tail is ignored)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader

    out: list[tuple[str, int, dict[str, Any]]] = []
    channels: dict[int, str] = {}
    binary: set[int] = set()
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                    if rec.message_encoding != "json":
                        binary.add(rec.id)
                elif isinstance(rec, Message):
                    if rec.channel_id in binary:
                        continue  # replay frames: flightd.record.replay reads those
                    out.append((channels.get(rec.channel_id, "?"), rec.log_time, json.loads(rec.data)))
                elif isinstance(rec, Chunk):
                    continue
        except (McapError, EOFError, ValueError, struct_error()):
            pass  # the tail a crash cut off
    return out


def struct_error() -> type[Exception]:
    import struct

    return struct.error
