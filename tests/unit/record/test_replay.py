"""Deterministic replay: lossless replay inputs in the recording, the same digest on every rerun,
a different tracker variant giving different estimates, and the live detections reproduced."""

from __future__ import annotations

import asyncio
import hashlib
import json
import math

import numpy as np
import pytest

from flightd.bus import Bus
from flightd.cli import main as flightd_main
from flightd.msgs import CameraFrame, Odometry, ToFFrame
from flightd.record.inputs import CAMERA, ODOMETRY, TOF, ReplayLogError, read_inputs
from flightd.record.mcap_log import McapRecorder, read_messages
from flightd.record.task import RecorderTask
from flightd.replay import Replay, replay_file
from flightd.sensors.sources import ReplaySource
from tests.unit.record.decode import decode_all

from . import replay_scene as scene

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return scene.record(tmp_path_factory.mktemp("replay") / "flight.mcap")


def test_replay_inputs_are_stored_losslessly_with_their_timestamps(tmp_path):
    # Given a frame with NaN holes and an image with full-range values
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    pts = rng.normal(0, 1, (6, 8, 3)).astype(np.float32)
    pts[1, 2] = np.nan
    path = tmp_path / "f.mcap"
    rec = McapRecorder(path, replay_inputs=True)
    rec.record("/camera", CameraFrame(1.2345678901234, 7, img, arm_angle_rad=0.25))
    rec.record("/tof", ToFFrame(1.3, 8, pts))
    rec.close()
    # When it is read back
    got = dict(read_inputs(path))
    # Then every value, NaN included, and the original stamps come back exactly
    cam, tof = got[CAMERA], got[TOF]
    assert cam.t_s == 1.2345678901234 and cam.frame_id == 7 and cam.arm_angle_rad == 0.25
    assert np.array_equal(cam.image, img) and cam.image.dtype == np.uint8
    assert np.array_equal(tof.points_m, pts, equal_nan=True) and tof.points_m.dtype == np.float32
    # and the Foxglove-viewable channels are still written beside them
    topics = {t for t, _, _ in decode_all(path)}
    assert {"/camera", "/tof", "/replay/camera", "/replay/tof"} <= topics


def test_without_replay_inputs_only_the_viewable_channels_are_written(tmp_path):
    path = tmp_path / "f.mcap"
    rec = McapRecorder(path)
    rec.record("/camera", CameraFrame(1.0, 1, np.zeros((8, 8, 3), np.uint8)))
    rec.close()
    assert list(read_inputs(path, (CAMERA, TOF))) == []
    assert flightd_main(["replay", str(path)]) == 2


def test_two_replays_of_one_flight_give_the_same_digest_and_bytes(flight, tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    sa = replay_file(scene.profile(), flight, str(a))
    sb = replay_file(scene.profile(), flight, str(b))
    assert sa.sha256 == sb.sha256
    assert a.read_bytes() == b.read_bytes()
    # the digest is the SHA-256 of the JSON lines written
    assert hashlib.sha256(a.read_bytes()).hexdigest() == sa.sha256
    # and there was something to be deterministic about: hits with depth and confirmed tracks
    assert sa.inputs[CAMERA] == 30 and sa.inputs[ODOMETRY] == 600
    assert sa.detections == 90 and sa.points_valid == 90
    assert sa.estimates_valid > 100 and sa.tracks_confirmed == 3


def test_a_different_tracker_update_gives_other_estimates_on_the_same_flight(flight):
    kde = replay_file(scene.profile(update="kde_average"), flight)
    kalman = replay_file(scene.profile(update="kalman"), flight)
    kalman_again = replay_file(scene.profile(update="kalman"), flight)
    assert kalman.sha256 == kalman_again.sha256
    assert kde.sha256 != kalman.sha256
    # same detections (same detector), only the estimates differ
    assert kde.detections == kalman.detections


def _estimates(profile, flight):
    out = []
    Replay(profile, flight).run(lambda topic, m: out.append(m) if topic == "target_estimate" else None)
    return [e for e in out if e.valid]


def test_the_variants_differ_in_the_estimates_themselves(flight):
    a = _estimates(scene.profile(update="replace"), flight)
    b = _estimates(scene.profile(update="average"), flight)
    assert a and b
    diff = max(math.dist(x.p_world_ned_m, y.p_world_ned_m) for x, y in zip(a, b, strict=False))
    assert diff > 1e-4  # replace follows each jittered hit, average smooths them


async def test_replay_reproduces_the_detections_the_live_pipeline_published(tmp_path):
    """A live run (async perception task, executor thread, recorder task) on the same frames, then
    a replay of its recording: every frame the live detector processed gets identical hits."""
    from flightd.app import make_perception

    profile = scene.profile()
    bus = Bus()
    perception = make_perception(profile, bus)
    recorder = RecorderTask(bus, tmp_path, ("camera", "tof", "odometry", "detections"), replay_inputs=True)
    odo = bus.topic("odometry", Odometry)
    cam, tof = bus.topic("camera", CameraFrame), bus.topic("tof", ToFFrame)
    task = asyncio.create_task(perception.run())
    path = recorder.start()
    rng = np.random.default_rng(11)
    try:
        for i in range(10):
            t = 5.0 + i * 0.1
            odo.publish(Odometry(t, (0.0, 0.0, -1.5), (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
            tof.publish(ToFFrame(t, i, scene.cloud()))
            await asyncio.sleep(0.05)
            cam.publish(CameraFrame(t + 0.001, i, scene.image(rng), arm_angle_rad=0.0))
            await asyncio.sleep(0.1)
    finally:
        task.cancel()
        await recorder.stop()
    live = {m["frame_id"]: m["items"] for topic, _, m in read_messages(path) if topic == "/detections"}
    replayed: dict[int, list] = {}

    def keep(topic, msg):
        if topic == "detections":
            replayed[msg.frame_id] = json.loads(json.dumps([vars_of(d) for d in msg.items]))

    summary = Replay(profile, path).run(keep)
    assert summary.inputs[CAMERA] == 10
    assert len(live) >= 8  # the live recorder may skip a value it was too slow for, never most
    for fid, items in live.items():
        assert replayed[fid] == items, fid


def vars_of(d):
    return {k: getattr(d, k) for k in ("u_px", "v_px", "size_px", "confidence", "class_id")}


def test_a_file_that_is_no_recording_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ReplayLogError, match="not an MCAP"):
        list(read_inputs(bad))
    assert flightd_main(["replay", str(bad)]) == 2
    assert "not an MCAP" in capsys.readouterr().err
    assert flightd_main(["replay", str(tmp_path / "missing.mcap")]) == 2


def test_the_cli_prints_a_json_summary(flight, capsys, tmp_path):
    prof = tmp_path / "p.yaml"
    prof.write_text(json.dumps(_profile_dict()))
    assert flightd_main(["replay", str(flight), "--profile", str(prof), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sha256"] == replay_file(scene.profile(), flight).sha256
    assert summary["frames"] == 30


def test_replay_source_plays_an_mcap_recording_through_the_bus(flight):
    bus = Bus()
    src = ReplaySource(bus, flight, now_s=lambda: 0.0, speed=0)
    asyncio.run(src.run())
    assert src.rgb.received == 30 and src.tof.received == 30 and src.rgb.ended


async def test_a_slow_frame_write_does_not_make_the_recorder_miss_odometry(tmp_path, monkeypatch):
    """Replay needs every odometry sample: the readers queue to the writer thread and never wait on
    a frame's encoding (which takes tens of ms at full resolution)."""
    import time as _time

    real = McapRecorder.record

    def slow(self, topic, msg, packed=None, log_time_ns=None):
        if topic == "/camera":
            _time.sleep(0.05)
        real(self, topic, msg, packed, log_time_ns)

    monkeypatch.setattr(McapRecorder, "record", slow)
    bus = Bus()
    rec = RecorderTask(bus, tmp_path, ("odometry", "camera"), replay_inputs=True)
    odo, cam = bus.topic("odometry", Odometry), bus.topic("camera", CameraFrame)
    path = rec.start()
    for i in range(200):  # 1 s at 200 Hz with a camera frame every 10th sample
        odo.publish(Odometry(i / 200, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
        if i % 10 == 0:
            cam.publish(CameraFrame(i / 200, i, np.zeros((8, 8, 3), np.uint8)))
        await asyncio.sleep(0.005)
    await rec.stop()
    kinds = [k for k, _ in read_inputs(path, (CAMERA, ODOMETRY))]
    assert kinds.count(ODOMETRY) == 200
    assert kinds.count(CAMERA) == 20 - rec.write_dropped and rec.write_errors == 0
    assert odo.stats.dropped == 0


def test_outputs_to_mcap_hold_every_output_message(flight, tmp_path):
    out = tmp_path / "out.mcap"
    summary = replay_file(scene.profile(), flight, str(out))
    outputs = read_messages(out)
    topics = [t for t, _, _ in outputs]
    assert topics.count("/detections") == topics.count("/detections_3d") == summary.inputs[CAMERA]
    assert topics.count("/target_estimate") == summary.estimates == 600
    # each output is logged at the recording's log time of the input that produced it
    recorded = {
        t: [ns for topic, ns, _ in decode_all(flight) if topic == t]
        for t in ("/odometry/raw", "/replay/camera")
    }
    assert [ns for t, ns, _ in outputs if t == "/target_estimate"] == recorded["/odometry/raw"]
    assert [ns for t, ns, _ in outputs if t == "/detections"] == recorded["/replay/camera"]


def test_the_text_summary_names_frames_detections_estimates_and_digest(flight, capsys, tmp_path):
    prof = tmp_path / "p.yaml"
    prof.write_text(json.dumps(_profile_dict()))
    assert flightd_main(["replay", str(flight), "--profile", str(prof)]) == 0
    out = capsys.readouterr().out
    for word in ("frames", "detections", "estimates", "sha256"):
        assert word in out


def _profile_dict():
    return {
        "camera": {
            "width_px": 320,
            "height_px": 240,
            "fx": 300.0,
            "fy": 300.0,
            "cx": 159.5,
            "cy": 119.5,
            "k": [0, 0, 0, 0],
        },
        "perception": {
            "enabled": True,
            "detector": {"blob": {"min_area_px2": 20, "max_area_px2": 400}},
            "depth": {"method": "plane"},
            "tracking": {"init_min_points": 3, "new_track_min_hits": 3},
        },
    }


def test_the_cli_compares_tracker_variants_by_profile(flight, capsys, tmp_path):
    digests = {}
    for update in ("kde_average", "kalman", "kalman"):
        d = _profile_dict()
        d["perception"]["tracking"]["update"] = update
        prof = tmp_path / f"{update}.yaml"
        prof.write_text(json.dumps(d))
        assert flightd_main(["replay", str(flight), "--profile", str(prof), "--json"]) == 0
        digests.setdefault(update, set()).add(json.loads(capsys.readouterr().out)["sha256"])
    assert len(digests["kalman"]) == 1  # same profile, same digest
    assert digests["kalman"] != digests["kde_average"]
    # --set gives the same variant as the file
    base = tmp_path / "base.yaml"
    base.write_text(json.dumps(_profile_dict()))
    args = [
        "replay",
        str(flight),
        "--profile",
        str(base),
        "--set",
        "perception.tracking.update=kalman",
        "--json",
    ]
    assert flightd_main(args) == 0
    assert {json.loads(capsys.readouterr().out)["sha256"]} == digests["kalman"]


def test_a_bad_profile_is_a_clear_error(flight, capsys, tmp_path):
    prof = tmp_path / "bad.yaml"
    prof.write_text(json.dumps({"perception": {"tracking": {"update": "magic"}}}))
    assert flightd_main(["replay", str(flight), "--profile", str(prof)]) == 2
    err = capsys.readouterr().err
    assert "perception.tracking.update" in err and "Traceback" not in err
    prof.write_text(json.dumps({"perception": {"enabled": False}}))
    assert flightd_main(["replay", str(flight), "--profile", str(prof)]) == 2
    assert "perception.enabled" in capsys.readouterr().err


def test_a_recording_cut_short_by_a_crash_replays_what_was_complete(flight, tmp_path):
    data = flight.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # what a kill -9 mid-chunk leaves
    full, half = replay_file(scene.profile(), flight), replay_file(scene.profile(), cut)
    assert 0 < half.inputs[CAMERA] < full.inputs[CAMERA]
    assert replay_file(scene.profile(), cut).sha256 == half.sha256


def test_frames_packed_with_zstd_round_trip_and_bad_records_are_refused():
    from flightd.record.frames import FrameCodecError, decode_frame, encode_frame

    rng = np.random.default_rng(5)
    arr = rng.normal(0, 1, (30, 40, 3)).astype(np.float32)
    arr[3, 4] = np.nan
    for level in (None, 1):
        header, back = decode_frame(encode_frame({"t_s": 1.5, "frame_id": 2}, arr, zstd_level=level))
        assert np.array_equal(back, arr, equal_nan=True) and header["t_s"] == 1.5
    good = encode_frame({"t_s": 1.0}, arr, zstd_level=1)
    for bad, why in (
        (good[:3], "shorter"),
        (good[:40], "unreadable"),
        (b"\xff\xff\xff\x7f" + good[4:], "length"),
    ):
        with pytest.raises(FrameCodecError, match=why):
            decode_frame(bad)
    odd = encode_frame({"t_s": 1.0, "compression": "brotli"}, arr)
    with pytest.raises(FrameCodecError, match="brotli"):
        decode_frame(odd)
