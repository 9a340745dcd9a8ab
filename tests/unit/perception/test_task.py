"""The perception task end to end on the bus: ToF -> depth history, camera -> detector -> 3D lift."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from flightd.app import make_perception
from flightd.bus import Bus
from flightd.config import load_profile
from flightd.harness import REPO_ROOT
from flightd.msgs import CameraFrame, Detections3D, ToFFrame
from flightd.perception.depth import synthetic_wall_cloud

pytestmark = pytest.mark.timeout(30)


@pytest.mark.parametrize("method", ["fusion", "plane"])
async def test_hole_in_front_of_a_wall_is_lifted_to_its_depth(method):
    # Given a wall 2 m ahead of the body (x forward), the default rig (ToF 0.18 m, camera 0.45 m ahead)
    profile = load_profile(
        REPO_ROOT / "profiles" / "sitl.yaml", {"perception": {"enabled": True, "depth": {"method": method}}}
    )
    bus = Bus()
    task = make_perception(profile, bus)
    runner = asyncio.create_task(task.run())
    try:
        cloud = synthetic_wall_cloud((0.0, 0.0, -1.0), 2.0 - 0.18, rng=np.random.default_rng(1))
        bus.topic("tof", ToFFrame).publish(ToFFrame(1.0, 1, cloud))
        async with asyncio.timeout(10):
            while task.depth_frames < 1:
                await asyncio.sleep(0.01)
        # and a dark 0.8 cm hole on a light wall at the image centre (6 px across at 1.55 m)
        img = np.full((1080, 1440, 3), 215, np.uint8)
        cv2.circle(img, (717, 486), 3, (30, 30, 30), -1, lineType=cv2.LINE_AA)
        sub = bus.topic("detections_3d", Detections3D).subscribe()
        # When a camera frame taken at the same time arrives
        bus.topic("camera", CameraFrame).publish(CameraFrame(1.01, 7, img))
        async with asyncio.timeout(10):
            d3 = await sub.next()
    finally:
        runner.cancel()
    # Then the hole is lifted to ~1.55 m straight ahead of the camera
    assert d3.frame_id == 7 and len(d3.points) >= 1
    p = min(d3.points, key=lambda q: abs(q.u_px - 717) + abs(q.v_px - 486))
    assert p.valid
    assert p.p_cam_m[2] == pytest.approx(1.55, abs=0.03)
    assert abs(p.p_cam_m[0]) < 0.02 and abs(p.p_cam_m[1]) < 0.02


async def test_camera_frame_far_from_any_tof_time_gets_no_depth():
    profile = load_profile(REPO_ROOT / "profiles" / "sitl.yaml", {"perception": {"enabled": True}})
    bus = Bus()
    task = make_perception(profile, bus)
    runner = asyncio.create_task(task.run())
    try:
        cloud = synthetic_wall_cloud((0.0, 0.0, -1.0), 1.82, rng=np.random.default_rng(2))
        bus.topic("tof", ToFFrame).publish(ToFFrame(1.0, 1, cloud))
        async with asyncio.timeout(10):
            while task.depth_frames < 1:
                await asyncio.sleep(0.01)
        img = np.full((1080, 1440, 3), 215, np.uint8)
        cv2.circle(img, (700, 500), 3, (30, 30, 30), -1, lineType=cv2.LINE_AA)
        sub = bus.topic("detections_3d", Detections3D).subscribe()
        bus.topic("camera", CameraFrame).publish(CameraFrame(5.0, 8, img))  # 4 s after the only ToF frame
        async with asyncio.timeout(10):
            d3 = await sub.next()
    finally:
        runner.cancel()
    assert d3.points and not any(p.valid for p in d3.points)
