"""A tiny synthetic flight for replay tests: a hovering vehicle in front of a wall with dark round
holes (blob-detector targets) and a flat ToF return, recorded with the lossless replay inputs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flightd.config import Profile
from flightd.msgs import CameraFrame, Odometry, ServoState, ToFFrame
from flightd.record.mcap_log import McapRecorder
from flightd.schema import load

W, H, F = 320, 240, 300.0
WALL_M = 2.0  # camera-to-wall distance
HOLES_PX = ((160.0, 120.0), (90.0, 70.0), (240.0, 180.0))


def profile(**tracking: Any) -> Profile:
    return load(
        Profile,
        {
            "camera": {
                "width_px": W,
                "height_px": H,
                "fx": F,
                "fy": F,
                "cx": 159.5,
                "cy": 119.5,
                "k": [0, 0, 0, 0],
            },
            "perception": {
                "enabled": True,
                "detector": {"type": "blob", "blob": {"min_area_px2": 20, "max_area_px2": 400}},
                "depth": {"method": "plane"},
                "tracking": {"init_min_points": 3, "new_track_min_hits": 3, **tracking},
            },
        },
    )


def image(rng: np.random.Generator) -> np.ndarray:
    img = np.full((H, W, 3), 200, np.uint8)
    for u, v in HOLES_PX:
        du, dv = rng.normal(0.0, 0.7, 2)  # detector jitter that the update methods weigh differently
        cv2.circle(
            img, (round((u + du) * 16), round((v + dv) * 16)), 6 * 16, (30, 30, 30), -1, cv2.LINE_AA, 4
        )
    return img


def cloud() -> np.ndarray:
    u, v = np.meshgrid(np.arange(80) - 39.5, np.arange(60) - 29.5)
    z = np.full(u.shape, WALL_M, np.float32)
    pts = np.stack([u / 40.0 * z, v / 40.0 * z, z], axis=-1).astype(np.float32)
    pts[::7, ::5] = np.nan  # some pixels without a return, as a real ToF has
    return pts


def record(path: Path, seconds: float = 3.0, seed: int = 7) -> Path:
    """Odometry at 200 Hz, camera and ToF at 10 Hz (5 ms apart), servo feedback at 1 Hz."""
    rng = np.random.default_rng(seed)
    rec = McapRecorder(path, replay_inputs=True)
    n = int(seconds * 200)
    for i in range(n):
        t = 10.0 + i / 200.0
        rec.record(
            "/odometry",
            Odometry(t, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        )
        if i % 200 == 0:
            rec.record("/servo_state", ServoState(t, 0.0))
        if i % 20 == 5:
            rec.record("/tof", ToFFrame(t, i // 20, cloud()))
        if i % 20 == 6:
            rec.record("/camera", CameraFrame(t, i // 20, image(rng), arm_angle_rad=0.0))
    rec.close()
    return path
