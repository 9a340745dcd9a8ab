"""Foxglove-native recordings: every channel decodes with its own schema (protobuf through the
file's FileDescriptorSet, JSON validated against its JSON schema), the transform tree, camera,
annotations, cloud and scene say what they should, and the time base is Unix on the autopilot's
clock."""

from __future__ import annotations

import dataclasses
import math

import jsonschema
import numpy as np
import pytest

from flightd import msgs
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.extrinsics import RigExtrinsics, apply_T, make_T, rot_from_quat
from flightd.record import foxglove_msgs as fm
from flightd.record.jsonschema import json_schema
from flightd.record.mcap_log import McapRecorder
from flightd.record.publish import RecordSettings, _Throttle
from flightd.record.timebase import HOST, SYSTEM_TIME, TIMESYNC, UnixTime
from flightd.record.to_json import to_jsonable
from flightd.tracking.core import TargetState, TrackEstimate
from tests.unit.record.decode import by_topic, decode_all

pytestmark = pytest.mark.timeout(60)

NAN = math.nan
LENS = KannalaBrandtCamera(320, 240, 270.0, 270.0, 159.5, 119.5, (-0.11, 0.005, 0.003, -0.007))


def _estimate(t_s: float, track_id: int = 3, selected: bool = True) -> TrackEstimate:
    return TrackEstimate(
        t_s,
        track_id,
        True,
        TargetState.FOUND,
        True,
        selected,
        (2.0, 0.1, -1.5),
        (1.5, 0.1, 0.2),
        (0.1, 0.2, 1.5),
        (0.0, 0.0, 0.0),
        (0.0004, 0.0009, 0.0016),
        1.52,
        True,
        12,
        t_s,
    )


def _examples() -> list[object]:
    return [
        msgs.Odometry(1.0, (1.0, 2.0, -1.5), (0.1, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, NAN, 0.0)),
        msgs.VehicleStatus(1.0, msgs.Autopilot.PX4, True, "OFFBOARD", 393216, 157, 4, 2),
        msgs.LinkStatus(1.0, True, msgs.Autopilot.PX4, 1, 1, 10, 0, 0, 12, 1.0, 0),
        msgs.LinkStatus(1.0, False, None, 0, 0, 0, 0, 0, 0, 1.0, 0),
        msgs.Setpoint(1.0, msgs.SetpointKind.ACCELERATION, q_wxyz=None, reason="plan"),
        msgs.Setpoint(1.0, msgs.SetpointKind.POSITION, q_wxyz=(1.0, 0.0, 0.0, 0.0)),
        msgs.ServoState(1.0, 0.3),
        msgs.ControlState(1.0, msgs.ControlMode.HOLD, "odometry stale", hold_p_ned_m=(0.0, NAN, 1.0)),
        msgs.MissionStatus(1.0, "align", "", "target", 1.2, NAN, 1.0, False, False, 1.0, 3),
        msgs.OperatorCommand(1.0, msgs.OperatorCommandKind.MOVE, extra={"standoff_m": 1.0}),
        msgs.FrameTrace(7, 1.0, received_t_s=1.02, detector="blob"),
        msgs.Detections(
            1.0, 7, "blob", (msgs.Detection2D(100.0, 80.0, 12.0, 1.0),), trace=msgs.FrameTrace(7, 1.0)
        ),
        msgs.Detections3D(1.0, 7, (msgs.TargetPoint((0.1, 0.2, 1.5), True, 100.0, 80.0, 1.0),)),
        msgs.WallPlane(1.0, (0.0, 0.0, -1.0), 1.6, 0.9, True),
        msgs.Imu(1.0, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0)),
        msgs.VisionOdometry(
            1.0, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, (0.1,) * 3, True, 0
        ),
        _estimate(1.0),
    ]


@pytest.mark.parametrize("msg", _examples(), ids=lambda m: type(m).__name__)
def test_every_message_type_has_a_typed_schema_its_json_satisfies(msg):
    schema = json_schema(type(msg))
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(to_jsonable(msg), schema)
    props = schema["properties"]
    assert set(props) == {f.name for f in dataclasses.fields(msg)}
    # plottable: t_s is a number, nothing is an untyped "object" stub
    assert props["t_s"]["type"] == ["number", "null"] if "t_s" in props else True
    assert all(p != {} for name, p in props.items() if name not in ("image", "points_m", "color", "depth_mm"))


def test_a_wrong_value_fails_its_schema():
    schema = json_schema(msgs.Odometry)
    bad = to_jsonable(_examples()[0])
    bad["p_ned_m"] = [1.0, 2.0]  # a Vec3 has three items
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
    bad = to_jsonable(msgs.ControlState(1.0, msgs.ControlMode.HOLD, "x"))
    bad["mode"] = "flying"  # not a ControlMode
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, json_schema(msgs.ControlState))


def _flight(path, offset=None) -> McapRecorder:
    """A few seconds of everything the daemon records, offered to a standalone recorder."""
    rec = McapRecorder(path)
    rec.publisher.lens = LENS
    if offset is not None:
        rec.publisher.unix_offset_s = lambda: (offset, SYSTEM_TIME)
    rng = np.random.default_rng(2)
    t0 = 1_800_000_000 * 10**9
    for i in range(90):  # 3 s at 30 Hz of camera and ToF, odometry at 200 Hz between
        t_s = 10.0 + i / 30.0
        ns = t0 + int(i / 30.0 * 1e9)
        for k in range(7):
            o = msgs.Odometry(t_s + k / 200, (1.0, 0.5, -1.5), (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3)
            rec.record("/odometry", o, log_time_ns=ns + k * 5_000_000)
        rec.record("/servo_state", msgs.ServoState(t_s, 0.2), log_time_ns=ns)
        img = rng.integers(0, 256, (LENS.height, LENS.width, 3), np.uint8)
        rec.record("/camera", msgs.CameraFrame(t_s, i, img, arm_angle_rad=0.2), log_time_ns=ns)
        v, u = np.mgrid[0:48, 0:64]
        pts = np.stack([(u - 32) / 50.0, (v - 24) / 50.0, np.full(u.shape, 2.0)], axis=-1).astype(np.float32)
        pts[0, 0] = np.nan
        rec.record("/tof", msgs.ToFFrame(t_s, i, pts), log_time_ns=ns)
        dets = msgs.Detections(t_s, i, "blob", (msgs.Detection2D(100.0, 80.0, 12.0, 1.0),))
        tracks = (_estimate(t_s), _estimate(t_s, 4, selected=False))
        rec.record("/detections", dets, log_time_ns=ns + 1, extra=tracks)
        rec.record("/wall_plane", msgs.WallPlane(t_s, (0.0, 0.0, -1.0), 1.6, 0.9, True), log_time_ns=ns + 2)
        rec.record("/target_estimate", _estimate(t_s), log_time_ns=ns + 3)
        rec.record(
            "/control_state", msgs.ControlState(t_s, msgs.ControlMode.ACTIVE, "plan"), log_time_ns=ns + 4
        )
    view = {"state": "align", "policies": [{"name": "hover", "weight": 1.0, "used": True, "a": [0.0] * 6}]}
    rec.publisher.policies(12.0, view, t0 + 2 * 10**9)
    rec.publisher.log_event({"event": "mission state", "level": "info", "state": "align"}, t0 + 2 * 10**9)
    rec.wrote(t0 + 2 * 10**9)
    return rec


def test_every_channel_decodes_with_its_schema_and_foxglove_types_are_protobuf(tmp_path):
    from mcap.reader import make_reader

    rec = _flight(tmp_path / "f.mcap", offset=1_799_999_990.0)
    rec.close()
    with open(rec.path, "rb") as f:
        summary = make_reader(f).get_summary()
    kinds = {
        c.topic: (c.message_encoding, summary.schemas[c.schema_id].name) for c in summary.channels.values()
    }
    expected = {
        "/tf": "foxglove.FrameTransforms",
        "/odometry": "foxglove.PoseInFrame",
        "/camera": "foxglove.CompressedImage",
        "/camera/calibration": "foxglove.CameraCalibration",
        "/camera/annotations": "foxglove.ImageAnnotations",
        "/tof": "foxglove.PointCloud",
        "/scene": "foxglove.SceneUpdate",
        "/log": "foxglove.Log",
    }
    for topic, name in expected.items():
        assert kinds[topic] == ("protobuf", name), topic
    for topic in ("/odometry/raw", "/servo_state", "/detections", "/target_estimate", "/policies", "/clock"):
        assert kinds[topic][0] == "json", topic
    got = decode_all(rec.path)  # raises on any message its schema does not take
    assert {t for t, _ns, _m in got} == set(kinds)
    assert len(got) == summary.statistics.message_count == rec.messages


def test_rates_and_sizes_follow_the_record_settings(tmp_path):
    rec = _flight(tmp_path / "f.mcap")
    rec.close()
    got = by_topic(rec.path)
    s = RecordSettings()
    # 3 s of 30 Hz frames: camera at image_rate_hz, ToF at tof_rate_hz, odometry every sample
    assert len(got["/camera"]) == len(got["/camera/calibration"]) == round(3 * s.image_rate_hz)
    assert len(got["/tof"]) == round(3 * s.tof_rate_hz)
    assert len(got["/odometry"]) == len(got["/odometry/raw"]) == 630
    assert 0.8 * 3 * s.tf_rate_hz <= len(got["/tf"]) <= 3 * s.tf_rate_hz / 0.9 + 1
    cal = got["/camera/calibration"][0]
    assert (cal["width"], cal["height"]) == (
        round(LENS.width * s.image_scale),
        round(LENS.height * s.image_scale),
    )
    # every tof_stride-th pixel of every tof_stride-th row, the NaN one left out, 12 bytes each
    import base64

    cloud = got["/tof"][0]
    n = len(base64.b64decode(cloud["data"])) // 12
    assert cloud["frame_id"] == "tof" and n == (48 // s.tof_stride) * (64 // s.tof_stride) - 1


def test_transform_tree_puts_the_camera_and_tip_where_the_rig_says(tmp_path):
    rig = RigExtrinsics()
    angle = 0.35
    tf = {(t.parent_frame_id, t.child_frame_id): t for t in _decoded_tf(rig, angle)}
    assert set(tf) == {
        ("world", "world_ned"),
        ("world_ned", "body"),
        ("body", "arm"),
        ("arm", "camera"),
        ("arm", "tip"),
        ("body", "tof"),
    }

    def T(t):
        q = t["rotation"]
        w, x, y, z = (q.get(k, 0.0) for k in "wxyz")
        tr = t["translation"]
        return make_T(rot_from_quat((w, x, y, z)), [tr.get(k, 0.0) for k in "xyz"])

    # world has z up: NED's down is its -z
    np.testing.assert_allclose(
        apply_T(T(tf["world", "world_ned"].d), [0.0, 0.0, 1.0]), [0.0, 0.0, -1.0], atol=1e-12
    )
    T_body_cam = T(tf["body", "arm"].d) @ T(tf["arm", "camera"].d)
    np.testing.assert_allclose(T_body_cam, rig.T_body_cam(angle), atol=1e-9)
    p_tip = apply_T(T(tf["body", "arm"].d) @ T(tf["arm", "tip"].d), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(p_tip, rig.p_tip_body(angle), atol=1e-9)
    np.testing.assert_allclose(T(tf["body", "tof"].d), rig.T_body_tof(), atol=1e-9)


@dataclasses.dataclass
class _Tf:
    parent_frame_id: str
    child_frame_id: str
    d: dict


def _decoded_tf(rig, angle):
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

    msg = fm.transforms(0, rig, angle, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
    schema = type(msg).get_schema()
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    d = json_format.MessageToDict(cls.FromString(msg.encode()), preserving_proto_field_name=True)
    return [_Tf(t["parent_frame_id"], t["child_frame_id"], t) for t in d["transforms"]]


def test_the_rectified_image_is_a_pinhole_of_the_lens():
    r = fm.Rectifier(LENS, 0.5)
    p = np.array([[0.3, -0.2, 1.0], [-0.4, 0.3, 1.2], [0.0, 0.0, 2.0]])
    raw, _ = LENS.project(p)
    # a raw detection lands where the pinhole projects the same point
    np.testing.assert_allclose(r.raw_to_rectified(raw), [r.project(tuple(x)) for x in p], atol=1e-6)
    # and the remapped image shows there what the raw image shows at the raw pixel
    img = np.zeros((LENS.height, LENS.width), np.uint8)
    u, v = np.round(raw[0]).astype(int)
    img[v - 3 : v + 4, u - 3 : u + 4] = 255
    out = r.rectify(img)
    ur, vr = np.round(r.project(tuple(p[0]))).astype(int)
    assert out.shape == (120, 160) and out[vr, ur] > 128 and out[vr, (ur + 40) % 160] == 0


def test_annotations_mark_detections_tracks_the_target_and_the_tip(tmp_path):
    rec = _flight(tmp_path / "f.mcap")
    rec.close()
    got = by_topic(rec.path)
    a = got["/camera/annotations"][0]
    colors = [c["outline_color"] for c in a["circles"]]
    assert len(a["circles"]) == 3  # one detection, two tracks
    assert sum(c.get("r", 0) == 1.0 and c.get("g", 0) < 0.5 for c in colors) == 1  # the target: red
    texts = [t["text"] for t in a["texts"]]
    assert "tip" in texts and any(t.startswith("target #3") for t in texts) and any("#4" in t for t in texts)
    assert a["points"][0]["type"] == "LINE_LIST" and len(a["points"][0]["points"]) == 4
    # stamped as the image it belongs to (Foxglove pairs them by timestamp)
    assert {x["timestamp"] for x in got["/camera/annotations"]} <= {x["timestamp"] for x in got["/camera"]}


def test_scene_has_the_wall_the_target_ellipsoid_and_the_tip(tmp_path):
    rec = _flight(tmp_path / "f.mcap")
    rec.close()
    scene = by_topic(rec.path)["/scene"][-1]
    ents = {e["id"]: e for e in scene["entities"]}
    assert set(ents) == {"wall", "target", "tip"}
    size = ents["target"]["spheres"][0]["size"]
    # +-2 sigma of var (0.0004, 0.0009, 0.0016) m^2: 8, 12, 16 cm across
    assert (size["x"], size["y"], size["z"]) == pytest.approx((0.08, 0.12, 0.16))
    assert ents["target"]["frame_id"] == "world_ned" and ents["tip"]["frame_id"] == "tip"
    wall = ents["wall"]["cubes"][0]["pose"]["position"]
    assert ents["wall"]["frame_id"] == "camera" and wall.get("z", 0.0) == pytest.approx(1.6)


def test_stamps_are_unix_from_the_offset_and_the_boot_time_stays(tmp_path):
    off = 1_799_999_990.0
    rec = _flight(tmp_path / "f.mcap", offset=off)
    rec.close()
    got = by_topic(rec.path)
    raw = got["/odometry/raw"][0]
    assert raw["t_s"] == 10.0  # boot seconds, in the payload
    from datetime import datetime

    stamp = datetime.fromisoformat(got["/odometry"][0]["timestamp"].replace("Z", "+00:00")).timestamp()
    assert stamp == pytest.approx(10.0 + off, abs=1e-6)
    clock = got["/clock"][0]
    assert clock["source"] == "system_time" and clock["t_unix_s"] - clock["t_s"] == pytest.approx(off)
    log = got["/log"][0]
    assert log["level"] == "INFO" and log["message"].startswith("mission state")


def test_the_throttle_passes_at_most_its_rate_on_the_messages_own_time():
    th = _Throttle(10.0)
    passed = [i for i in range(300) if th.due(i / 30.0)]  # 10 s of 30 Hz
    assert len(passed) == 100
    assert th.due(-50.0)  # a clock that went back (re-anchored) starts over


class _Sync:
    def __init__(self) -> None:
        self.synced = False
        self.epoch = 0


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0
        self.sync = _Sync()

    def now_s(self) -> float:
        return self.t


def test_the_time_base_is_chosen_once_system_time_first():
    clock, mono, ap = _Clock(), [0.0], [None]
    ut = UnixTime(clock, lambda: ap[0], wall_s=lambda: 2e9, mono_s=lambda: mono[0])
    assert ut.now_ns() is None  # no sync yet: nothing is stamped
    clock.sync.synced = True
    clock.t = 5.0  # the clock follows the autopilot now
    assert ut.now_ns() is None  # synced, waiting a little for SYSTEM_TIME
    ap[0] = 1.7e9
    assert ut.offset() == (1.7e9, SYSTEM_TIME)
    assert ut.now_ns() == round((5.0 + 1.7e9) * 1e9)
    clock.t = 4.0  # a refined clock a little behind: log times hold, never step back
    assert ut.now_ns() == round((5.0 + 1.7e9) * 1e9)


def test_without_system_time_the_host_utc_is_pinned_to_the_synced_clock():
    clock, mono, wall = _Clock(), [0.0], [2e9]
    ut = UnixTime(clock, lambda: None, wall_s=lambda: wall[0], mono_s=lambda: mono[0])
    clock.sync.synced = True
    clock.t = 5.0
    assert ut.offset() is None
    mono[0] = 3.0  # no SYSTEM_TIME within the wait
    assert ut.offset() == (2e9 - 5.0, TIMESYNC)
    wall[0] += 100.0  # the host's clock steps (NTP): the pinned base does not
    clock.t = 7.0
    assert ut.now_ns() == round((7.0 + 2e9 - 5.0) * 1e9)


def test_with_no_link_the_host_utc_is_taken_after_a_while():
    clock, mono = _Clock(), [0.0]
    ut = UnixTime(clock, lambda: None, wall_s=lambda: 2e9, mono_s=lambda: mono[0])
    assert ut.offset() is None
    mono[0] = 6.0
    off = ut.offset()
    assert off is not None and off[1] == HOST and ut.now_ns() == round(2e9 * 1e9)
