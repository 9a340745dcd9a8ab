"""Flight recorder: MCAP with Foxglove schemas that survives kill -9, and a standard .tlog."""

from __future__ import annotations

import asyncio
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from flightd.bus import Bus
from flightd.harness import REPO_ROOT
from flightd.link.codec import MavCodec, mavlink
from flightd.msgs import CameraFrame, ControlMode, ControlState, Odometry, ToFFrame
from flightd.record.mcap_log import McapRecorder, read_messages
from flightd.record.task import RecorderTask
from flightd.record.tlog import TlogWriter
from tests.unit.record.decode import decode_all

pytestmark = pytest.mark.timeout(60)

WRITER = """
import sys, time
sys.path.insert(0, {root!r})
from flightd.record.mcap_log import McapRecorder
from flightd.msgs import Odometry
r = McapRecorder({path!r})
t0 = time.monotonic()
print("started", flush=True)
while True:
    t = time.monotonic() - t0
    r.record("/odometry", Odometry(t, (t, 0.0, -1.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    time.sleep(0.005)
"""


def test_kill_9_loses_at_most_the_last_second_and_the_file_opens(tmp_path):
    path = str(tmp_path / "crash.mcap")
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER.format(root=str(REPO_ROOT), path=path)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "started"
        time.sleep(3.0)
        t_kill = 3.0
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    msgs = read_messages(path)
    odo = [m for topic, _t, m in msgs if topic == "/odometry/raw"]
    assert odo, "nothing readable after the crash"
    last_t = max(m["t_s"] for m in odo)
    # at most the flush period (1 s) plus start-up slack is lost
    assert last_t >= t_kill - 1.5, last_t
    ts = [m["t_s"] for m in odo]
    assert ts == sorted(ts)


def test_foxglove_schemas_and_every_message_kind(tmp_path):
    path = tmp_path / "f.mcap"
    r = McapRecorder(path)
    r.record("/camera", CameraFrame(1.0, 1, np.full((24, 32, 3), 128, np.uint8)))
    r.record("/tof", ToFFrame(1.0, 1, np.ones((6, 8, 3), np.float32)))
    r.record(
        "/odometry", Odometry(1.0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    )
    r.record(
        "/control_state",
        ControlState(1.0, ControlMode.HOLD, "odometry stale", hold_p_ned_m=(0.0, float("nan"), 1.0)),
    )
    r.close()
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name for s in reader.get_summary().schemas.values()}
    assert {
        "foxglove.CompressedImage",
        "foxglove.PointCloud",
        "foxglove.PoseInFrame",
        "flightd.ControlState",
    } <= schemas
    msgs = {t: m for t, _ns, m in decode_all(path)}
    assert msgs["/camera"]["format"] == "jpeg" and msgs["/odometry"]["pose"]["position"]["y"] == 2.0
    assert msgs["/control_state"]["mode"] == "hold" and msgs["/control_state"]["hold_p_ned_m"][1] is None


def test_tlog_is_timestamped_frames_that_pymavlink_reads_back(tmp_path):
    path = tmp_path / "f.tlog"
    w = TlogWriter(path)
    codec = MavCodec(1, 1)
    for i in range(5):
        w.write(codec.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, i, 3, 3)), 1_700_000_000.0 + i)
    w.close()
    data = path.read_bytes()
    t0 = struct.unpack(">Q", data[:8])[0]
    assert t0 == 1_700_000_000 * 10**6
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    got = []
    while (m := mlog.recv_match(type="HEARTBEAT")) is not None:
        got.append(m.custom_mode)
    assert got == [0, 1, 2, 3, 4]


async def test_recorder_task_follows_bus_topics(tmp_path):
    bus = Bus()
    odo = bus.topic("odometry", Odometry)
    rec = RecorderTask(bus, tmp_path)
    path = rec.start()
    for i in range(20):
        odo.publish(
            Odometry(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        )
        await asyncio.sleep(0.005)
    await asyncio.sleep(0.1)
    await rec.stop()
    got = [m for t, _ns, m in read_messages(path) if t == "/odometry/raw"]
    assert len(got) >= 15  # latest-value topic: a reader may skip a value under load, most arrive
