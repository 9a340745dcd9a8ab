"""Backends: the sim socket client, replay from a directory, an OpenCV video file; bad frames are dropped."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from flightd.bus import Bus
from flightd.msgs import CameraFrame, ToFFrame
from flightd.sensors.sources import OpenCVCamera, ReplaySource, SimSensorClient
from flightd.sensors.wire import FrameKind, encode_frame

pytestmark = pytest.mark.timeout(30)


async def test_sim_client_delivers_frames_with_their_timestamps_and_rejects_bad_ones():
    rgb = np.full((12, 16, 3), 200, np.uint8)
    cloud = np.full((6, 8, 3), 1.5, np.float32)
    bad_cloud = np.full((6, 8, 3), np.nan, np.float32)

    async def serve(reader, writer):
        for i in range(1, 4):
            writer.writelines(encode_frame(FrameKind.RGB, i, i / 30, rgb, {"arm_angle_rad": 0.1}))
            writer.writelines(encode_frame(FrameKind.TOF, i, i / 30 + 0.001, cloud if i != 2 else bad_cloud))
        await writer.drain()
        await asyncio.sleep(2)
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    bus = Bus()
    client = SimSensorClient(bus, "127.0.0.1", port, now_s=lambda: 0.1)
    cam = bus.topic("camera", CameraFrame).subscribe()
    task = asyncio.create_task(client.run())
    try:
        frames = [await asyncio.wait_for(cam.next(), 5) for _ in range(1)]
        await asyncio.sleep(0.3)
    finally:
        task.cancel()
        server.close()
    assert frames[0].frame_id >= 1 and frames[0].arm_angle_rad == pytest.approx(0.1)
    tof = bus.topic("tof", ToFFrame).latest()
    assert tof is not None and tof.frame_id == 3 and tof.t_s == pytest.approx(0.101)
    assert client.rgb.received == 3 and client.tof.received == 2 and client.tof.rejected == 1


async def test_replay_plays_a_recorded_directory_in_order(tmp_path):
    rows = []
    for i in range(5):
        img = np.full((8, 8, 3), i * 10, np.uint8)
        cv2.imwrite(str(tmp_path / f"rgb{i}.png"), img)
        rows.append({"kind": "rgb", "frame_id": i + 1, "t_s": 10 + i / 30, "file": f"rgb{i}.png"})
    (tmp_path / "missing.npy").write_bytes(b"not an array")
    rows.append({"kind": "tof", "frame_id": 1, "t_s": 10.2, "file": "missing.npy"})
    (tmp_path / "frames.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    bus = Bus()
    src = ReplaySource(bus, tmp_path, now_s=lambda: 10.0, speed=0)
    seen: list[int] = []
    sub = bus.topic("camera", CameraFrame).subscribe()

    async def collect():
        while True:
            f = await sub.next()
            seen.append(f.frame_id)

    c = asyncio.create_task(collect())
    await src.run()
    await asyncio.sleep(0.05)
    c.cancel()
    assert seen == [1, 2, 3, 4, 5]
    assert src.tof.rejected == 1 and src.rgb.ended


async def test_opencv_backend_reads_a_video_file(tmp_path):
    path = str(tmp_path / "v.avi")
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(10):
        vw.write(np.full((48, 64, 3), i * 20, np.uint8))
    vw.release()
    bus = Bus()
    cam = OpenCVCamera(bus, path, now_s=lambda: 0.0, local_to_daemon=lambda t: t + 100.0)
    await asyncio.wait_for(cam.run(), 10)
    await asyncio.sleep(0.05)
    last = bus.topic("camera", CameraFrame).latest()
    assert cam.rgb.received == 10 and last is not None and last.image.shape == (48, 64, 3)
    assert last.t_s > 100.0 and cam.rgb.ended
