"""Bus messages to Foxglove channels on one `foxglove.Context` (sync; the recorder's writer thread
calls it). Every sink opened on the context gets the same messages: the MCAP file
(flightd.record.mcap_log) and the live WebSocket server (flightd.record.live).

Channels (protobuf: Foxglove's built-in schemas, the file carries their FileDescriptorSet):
    /tf                   FrameTransforms   world (z up) -> world_ned -> body -> arm -> camera / tip,
                                            body -> tof
    /odometry             PoseInFrame       the vehicle in world_ned, every sample
    /camera               CompressedImage   JPEG of the pinhole-rectified image (frame `camera`)
    /camera/calibration   CameraCalibration the rectified image's pinhole, with every image
    /camera/annotations   ImageAnnotations  detections, tracks, the selected target, the tip
    /tof                  PointCloud        downsampled ToF cloud, packed float32 x y z (frame `tof`)
    /scene                SceneUpdate       wall plane, target estimate with its 2-sigma ellipsoid, tip
    /log                  Log               the daemon's structlog lines
JSON, under a schema generated from the message dataclass (flightd.record.jsonschema):
    /odometry/raw, /setpoint, /control_state, /target_estimate, /detections, ... (every bus topic,
    the daemon clock's stamp `t_s` kept: autopilot boot seconds), /policies (each policy's
    acceleration and weight), /clock (boot time <-> Unix time and where the offset came from).
Lossless replay inputs (`replay_inputs`): /replay/camera, /replay/tof (flightd.record.frames).

Time: the caller gives every message's log time (Unix ns). Foxglove `timestamp` fields are the
message's own stamp `t_s` made Unix by `unix_offset_s()` (autopilot boot s + offset = Unix s);
without an offset they carry the log time.

Rates: camera, ToF, /tf and /scene are thinned to the `RecordSettings` rates on their own stamps
(the recording stays under 60 MB a minute with the sim's sensors); an image is encoded only when a
sink listens on /camera (nothing is encoded for a live server nobody watches).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any

import foxglove
from foxglove.channels import (
    CameraCalibrationChannel,
    CompressedImageChannel,
    FrameTransformsChannel,
    ImageAnnotationsChannel,
    LogChannel,
    PointCloudChannel,
    PoseInFrameChannel,
    SceneUpdateChannel,
)

from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.extrinsics import RigExtrinsics
from flightd.record import foxglove_msgs as fm
from flightd.record.frames import ENCODING as FRAME_ENCODING
from flightd.record.jsonschema import NUMBER, json_schema
from flightd.record.to_json import to_jsonable

REPLAY_PREFIX = "/replay"  # lossless input channels: /replay/camera, /replay/tof
CLOCK_PERIOD_S = 1.0

CLOCK_SCHEMA: dict[str, Any] = {
    "title": "flightd.Clock",
    "description": "the recording's time base: Unix s = boot s + unix_offset_s",
    "type": "object",
    "properties": {
        "t_s": {**NUMBER, "description": "daemon clock: autopilot boot seconds once synced"},
        "t_unix_s": {**NUMBER, "description": "the same instant in Unix seconds"},
        "unix_offset_s": NUMBER,
        "source": {"type": "string", "enum": ["system_time", "timesync", "host"]},
    },
    "required": ["t_s", "t_unix_s", "unix_offset_s", "source"],
}
POLICIES_SCHEMA: dict[str, Any] = {
    "title": "flightd.Policies",
    "description": "each motion policy's contribution and the resolved command (mission controller)",
    "type": "object",
    "properties": {
        "t_s": NUMBER,
        "state": {"type": "string"},
        "policies": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "weight": NUMBER,
                    "used": {"type": "boolean"},
                    "a": {"type": "array", "items": NUMBER},
                    "a_norm": NUMBER,
                    "metric_eig": {"type": "array", "items": NUMBER},
                    "note": {"type": "string"},
                },
            },
        },
        "resolved": {"anyOf": [{"type": "array", "items": NUMBER}, {"type": "null"}]},
        "rejected": {"type": "object", "additionalProperties": {}},
        "clamped": {"type": "array", "items": {}},
    },
    "required": ["t_s", "state", "policies"],
}


@dataclass(frozen=True)
class RecordSettings:
    """What the Foxglove channels thin and shrink (profile `record.*`)."""

    image_rate_hz: float = 10.0
    image_scale: float = 0.5
    jpeg_quality: int = 75
    tof_rate_hz: float = 5.0
    tof_stride: int = 8
    tf_rate_hz: float = 50.0
    scene_rate_hz: float = 10.0

    @staticmethod
    def of(record: Any) -> RecordSettings:
        return RecordSettings(
            record.image_rate_hz,
            record.image_scale,
            record.jpeg_quality,
            record.tof_rate_hz,
            record.tof_stride,
            record.tf_rate_hz,
            record.scene_rate_hz,
        )


class _Throttle:
    """At most one pass per period of the message's own time (10 % slack for stamp jitter); a
    stamp more than a second back (a clock re-anchor) starts over."""

    def __init__(self, rate_hz: float) -> None:
        self.min_gap_s = 0.9 / rate_hz
        self.last_s = -math.inf

    def due(self, t_s: float) -> bool:
        if not math.isfinite(t_s):
            return True
        if t_s < self.last_s - 1.0:
            self.last_s = -math.inf
        if t_s - self.last_s < self.min_gap_s:
            return False
        self.last_s = t_s
        return True


def _finite(x: float) -> bool:
    return isinstance(x, float | int) and math.isfinite(x)


class Publisher:
    """See the module doc. `unix_offset_s()`: (offset, source) or None when no offset is known."""

    def __init__(
        self,
        context: foxglove.Context,
        *,
        rig: RigExtrinsics | None = None,
        lens: KannalaBrandtCamera | None = None,
        settings: RecordSettings | None = None,
        unix_offset_s: Callable[[], tuple[float, str] | None] | None = None,
        arm_angle_rad: float = 0.0,
    ) -> None:
        self.ctx = context
        self.settings = settings or RecordSettings()
        self.rig = rig or RigExtrinsics()
        self.lens = lens or KannalaBrandtCamera.thesis()
        # The remap table takes ~0.4 s: `prepare()` builds it beside the writer (images before it
        # is ready are skipped, the writer never waits); standalone, the first image builds it.
        self.rectifier: fm.Rectifier | None = None
        self._preparing: Future[fm.Rectifier] | None = None
        self.unix_offset_s = unix_offset_s or (lambda: None)
        self.replay_inputs = False
        self.logged = 0  # messages handed to the context's sinks
        s = self.settings
        self._image_every = _Throttle(s.image_rate_hz)
        self._tof_every = _Throttle(s.tof_rate_hz)
        self._tf_every = _Throttle(s.tf_rate_hz)
        self._scene_every = _Throttle(s.scene_rate_hz)
        self._clock_every = _Throttle(1.0 / CLOCK_PERIOD_S)
        self._arm_angle_rad = arm_angle_rad
        self._wall: Any = None
        self._target: Any = None
        self._imaged: deque[tuple[int, int]] = deque(maxlen=32)  # (frame_id, stamp ns) of images sent
        ctx = context
        self.ch_tf = FrameTransformsChannel("/tf", context=ctx)
        self.ch_pose = PoseInFrameChannel("/odometry", context=ctx)
        self.ch_image = CompressedImageChannel("/camera", context=ctx)
        self.ch_calib = CameraCalibrationChannel("/camera/calibration", context=ctx)
        self.ch_annot = ImageAnnotationsChannel("/camera/annotations", context=ctx)
        self.ch_tof = PointCloudChannel("/tof", context=ctx)
        self.ch_scene = SceneUpdateChannel("/scene", context=ctx)
        self.ch_log = LogChannel("/log", context=ctx)
        self._json: dict[str, foxglove.Channel] = {}
        self._binary: dict[str, Any] = {}
        self._json_channel("/clock", "flightd.Clock", CLOCK_SCHEMA)

    def prepare(self, pool: Executor) -> None:
        """Build the camera's remap table in `pool` (another thread than the writer's)."""
        if self.rectifier is None and self._preparing is None:
            self._preparing = pool.submit(fm.Rectifier, self.lens, self.settings.image_scale)

    # --- channels ---------------------------------------------------------------------------------

    def _json_channel(self, topic: str, name: str, schema: dict[str, Any]) -> foxglove.Channel:
        ch = self._json.get(topic)
        if ch is None:
            ch = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json",
                context=self.ctx,
            )
            self._json[topic] = ch
        return ch

    def _log_json(self, topic: str, name: str, schema: dict[str, Any], payload: Any, t_ns: int) -> None:
        ch = self._json_channel(topic, name, schema)
        ch.log(json.dumps(payload, allow_nan=False).encode(), log_time=t_ns)
        self.logged += 1

    def declare(self, topic: str, cls: type) -> None:
        """Create (advertise) the JSON channel a bus topic of message type `cls` is written on,
        before its first message: a live client can subscribe to it at once."""
        if cls.__name__ in ("CameraFrame", "ToFFrame") or not dataclasses.is_dataclass(cls):
            return
        name = f"{topic}/raw" if cls.__name__ == "Odometry" else topic
        self._json_channel(name, f"flightd.{cls.__name__}", json_schema(cls))

    def _json_wanted(self, topic: str) -> bool:
        """A JSON channel's first message creates (advertises) it; later ones are encoded only
        for a sink that listens (the file, a live client subscribed to it)."""
        ch = self._json.get(topic)
        return ch is None or bool(ch.has_sinks())

    def any_sink(self) -> bool:
        """Whether any channel has a sink (the file, or a live client subscribed to something)."""
        fixed = (
            self.ch_tf,
            self.ch_pose,
            self.ch_image,
            self.ch_tof,
            self.ch_scene,
            self.ch_log,
            self.ch_annot,
        )
        return any(ch.has_sinks() for ch in (*fixed, *self._json.values()))

    def _log(self, ch: Any, msg: Any, t_ns: int) -> None:
        ch.log(msg, log_time=t_ns)
        self.logged += 1

    def _log_replay(self, topic: str, data: bytes, t_ns: int) -> None:
        ch = self._binary.get(topic)
        if ch is None:
            # schemaless (schema id 0): foxglove.Channel insists on a schema for non-JSON encodings
            ch = self.ctx._create_channel(topic, message_encoding=FRAME_ENCODING, schema=None)
            self._binary[topic] = ch
        ch.log(data, t_ns)
        self.logged += 1

    # --- time -------------------------------------------------------------------------------------

    def stamp_ns(self, t_s: float, log_time_ns: int) -> int:
        """The Unix ns of a daemon-clock stamp; the log time where there is no offset or stamp."""
        off = self.unix_offset_s()
        if off is None or not _finite(t_s):
            return log_time_ns
        return round((t_s + off[0]) * 1e9)

    def _clock(self, t_s: float, t_ns: int) -> None:
        off = self.unix_offset_s()
        if (
            off is None
            or not _finite(t_s)
            or not self._clock_every.due(t_s)
            or not self._json_wanted("/clock")
        ):
            return
        payload = {"t_s": t_s, "t_unix_s": t_s + off[0], "unix_offset_s": off[0], "source": off[1]}
        self._log_json("/clock", "flightd.Clock", CLOCK_SCHEMA, payload, t_ns)

    # --- messages ---------------------------------------------------------------------------------

    def publish(self, topic: str, msg: Any, packed: bytes | None, t_ns: int, extra: Any = None) -> None:
        """One bus message at log time `t_ns` (Unix ns). `packed`: its lossless replay copy, made
        beforehand; `extra`: what the caller read beside it on the loop (the tracks of a frame)."""
        kind = type(msg).__name__
        t_s = float(getattr(msg, "t_s", math.nan))
        if kind == "CameraFrame":
            self._camera(topic, msg, packed, t_s, t_ns)
            return
        if kind == "ToFFrame":
            if self.replay_inputs:
                self._log_replay(f"{REPLAY_PREFIX}{topic}", packed or _pack(msg), t_ns)
            if self._tof_every.due(t_s) and self.ch_tof.has_sinks():
                stamp = self.stamp_ns(t_s, t_ns)
                self._log(self.ch_tof, fm.point_cloud(stamp, msg.points_m, self.settings.tof_stride), t_ns)
            return
        if kind == "Odometry":
            self._clock(t_s, t_ns)
            stamp = self.stamp_ns(t_s, t_ns)
            if self.ch_pose.has_sinks():
                self._log(self.ch_pose, fm.pose_in_frame(stamp, msg.p_ned_m, msg.q_wxyz), t_ns)
            if self._tf_every.due(t_s) and self.ch_tf.has_sinks():
                tf = fm.transforms(stamp, self.rig, self._arm_angle_rad, msg.p_ned_m, msg.q_wxyz)
                self._log(self.ch_tf, tf, t_ns)
            self._bus_json(f"{topic}/raw", msg, t_ns)
            return
        if kind == "ServoState" and _finite(msg.angle_rad):
            self._arm_angle_rad = float(msg.angle_rad)
        elif kind == "WallPlane":
            self._wall = msg if msg.valid else None
            self._scene(t_s, t_ns)
        elif kind == "TrackEstimate" and topic == "/target_estimate":
            self._target = msg if msg.valid else None
            self._scene(t_s, t_ns)
        elif kind == "Detections":
            self._annotate(msg, extra, t_ns)
        self._bus_json(topic, msg, t_ns)

    def _bus_json(self, topic: str, msg: Any, t_ns: int) -> None:
        if not self._json_wanted(topic):
            return
        cls = type(msg)
        self._log_json(topic, f"flightd.{cls.__name__}", json_schema(cls), to_jsonable(msg), t_ns)

    def _camera(self, topic: str, msg: Any, packed: bytes | None, t_s: float, t_ns: int) -> None:
        if self.replay_inputs:
            self._log_replay(f"{REPLAY_PREFIX}{topic}", packed or _pack(msg), t_ns)
        if not (self.ch_image.has_sinks() and self._image_every.due(t_s)):
            return
        if self.rectifier is None:
            if self._preparing is not None and not self._preparing.done():
                return
            self.rectifier = (
                self._preparing.result()
                if self._preparing is not None
                else fm.Rectifier(self.lens, self.settings.image_scale)
            )
        stamp = self.stamp_ns(t_s, t_ns)
        img = fm.compressed_image(stamp, msg.image, self.rectifier, self.settings.jpeg_quality)
        if img is None:
            return
        self._log(self.ch_image, img, t_ns)
        self._log(self.ch_calib, self.rectifier.calibration(stamp), t_ns)
        self._imaged.append((int(msg.frame_id), stamp))
        if msg.arm_angle_rad is not None and _finite(msg.arm_angle_rad):
            self._arm_angle_rad = float(msg.arm_angle_rad)

    def _annotate(self, dets: Any, tracks: Any, t_ns: int) -> None:
        """Annotations of an image sent, stamped as that image (Foxglove pairs them by stamp)."""
        frame = next((f for f in self._imaged if f[0] == dets.frame_id), None)
        if frame is None or self.rectifier is None or not self.ch_annot.has_sinks():
            return
        items = [
            fm.ImagePoint("", "detection", uv_raw=(d.u_px, d.v_px), size_px=d.size_px) for d in dets.items
        ]
        for tr in tracks or ():
            if tr.valid:
                kind = "target" if tr.selected else "track"
                label = f"{'target ' if tr.selected else ''}#{tr.track_id} {tr.distance_m:.2f} m"
                items.append(fm.ImagePoint(label, kind, p_cam_m=tuple(tr.p_cam_m)))
        annotations = fm.image_annotations(frame[1], self.rectifier, items, self.rig.p_tip_cam())
        self._log(self.ch_annot, annotations, t_ns)

    def _scene(self, t_s: float, t_ns: int) -> None:
        if not (self.ch_scene.has_sinks() and self._scene_every.due(t_s)):
            return
        stamp = self.stamp_ns(t_s, t_ns)
        wall = fm.wall_entity(stamp, self._wall.n_cam, self._wall.d_m) if self._wall is not None else None
        tg = self._target
        target = fm.target_entity(stamp, tg.p_world_ned_m, tg.var_world_m2) if tg is not None else None
        self._log(self.ch_scene, fm.scene_update([wall, target, fm.tip_entity(stamp)]), t_ns)

    def policies(self, t_s: float, view: dict[str, Any], t_ns: int) -> None:
        """The mission controller's policies view (`MissionController.policies_view()`)."""
        if not self._json_wanted("/policies"):
            return
        self._log_json(
            "/policies", "flightd.Policies", POLICIES_SCHEMA, {"t_s": t_s, **to_jsonable(view)}, t_ns
        )

    def log_event(self, event: dict[str, Any], t_ns: int) -> None:
        if self.ch_log.has_sinks():
            self._log(self.ch_log, fm.log_message(t_ns, event), t_ns)


def _pack(msg: Any) -> bytes:
    from flightd.record.mcap_log import pack_replay_input

    return pack_replay_input(msg)
