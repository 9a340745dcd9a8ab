"""The simulator's vision-odometry camera: a forward-looking RGBD camera in a textured room.

Every `1 / rate_hz` of sim time the streamer takes the TRUE vehicle pose, renders colour and z-depth
(uint16 mm, 65535 invalid) of `flightd.vo.synth.RoomScene` from the camera on the vehicle, in a
worker thread (320x240 costs ~3 ms), and streams it as one `FrameKind.RGBD` frame (flightd.sensors.wire)
on its own TCP port, stamped with the capture's sim time (the autopilot clock the daemon runs on).
A render still busy when the next is due drops that frame (counted); a slow client loses frames.

Frames: sim world local NED; the room is the box [0, Lx] x [0, Ly] x [-H, 0] of its own NED frame,
whose origin sits at `room_origin_ned_m` in the sim's NED (same axes), so
    T_room_cam = T_room_ned @ T_ned_body @ T_body_cam,   T_body_cam = synth.T_body_cam_forward()
(camera optical frame: z along body x), at `camera_offset_frd_m` on the body.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightd.log import get_logger
from flightd.perception.extrinsics import make_T, rot_from_quat
from flightd.schema import ConfigError, param
from flightd.sensors.wire import FrameKind, encode_frame, pack_rgbd
from flightd.sim.sensors import FrameServer

log = get_logger("flightd.sim.vo_camera")

MAX_CLIENT_BUFFER_BYTES = 8 * 1024 * 1024  # ~20 RGBD frames of 320x240 queued: the client is too slow


@dataclass(frozen=True)
class VoCameraConfig:
    """Forward RGBD camera for vision odometry (defaults: 7-Scenes optics at half resolution)."""

    enabled: bool = param(False, doc="render and stream RGBD frames of the textured room (vision odometry)")
    port: int = param(14610, "", 0, 65535, "TCP port of the RGBD stream (0: any free port)")
    rate_hz: float = param(30.0, "Hz", 1.0, 120.0, "frame rate in sim time")
    width: int = param(320, "px", 16, 2048, "image width")
    height: int = param(240, "px", 16, 2048, "image height")
    fx: float = param(292.5, "px", 1.0, 1e4, "focal length x")
    fy: float = param(292.5, "px", 1.0, 1e4, "focal length y")
    cx: float = param(159.5, "px", -1e4, 1e4, "principal point x")
    cy: float = param(119.5, "px", -1e4, 1e4, "principal point y")
    room_seed: int = param(7, "", 0, 2**32 - 1, "texture and layout seed of the room")
    room_size_m: tuple[float, float, float] = param(
        (6.0, 8.0, 3.0), "m", 1.0, 100.0, "room extent north, east, height"
    )
    room_origin_ned_m: tuple[float, float, float] = param(
        (-2.0, -3.0, 0.0),
        "m",
        -1000.0,
        1000.0,
        "the room's south-west floor corner (min north, min east) in sim NED",
    )
    camera_offset_frd_m: tuple[float, float, float] = param(
        (0.1, 0.0, -0.12),
        "m",
        -2.0,
        2.0,
        "camera position on the body, FRD (must match the daemon's profile)",
    )
    n_crates: int = param(0, "", 0, 10, "obstacle crates on the floor (keep the flight path clear)")
    depth_sigma_mm_at_1m: float = param(1.5, "mm", 0.0, 50.0, "depth noise sigma at 1 m (grows with z^2)")
    depth_invalid_fraction: float = param(0.02, "", 0.0, 0.9, "random depth dropouts")

    def validate(self) -> None:
        lo = np.asarray(self.room_origin_ned_m)
        if lo[2] != 0.0:
            raise ConfigError(
                f"vo_camera.room_origin_ned_m[2] = {lo[2]:g}: the room's floor is the ground (0)"
            )


@dataclass(frozen=True, slots=True)
class _Snap:
    t_s: float
    frame_id: int
    p_ned_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]


class VoCameraStreamer(FrameServer):
    """Renders the room from the true pose at camera rate and serves it to TCP clients."""

    client_label = "vo camera client connected"
    max_client_buffer_bytes = MAX_CLIENT_BUFFER_BYTES

    def __init__(self, cfg: VoCameraConfig, seed: int, host: str = "127.0.0.1") -> None:
        from flightd.vo.dataset import Intrinsics
        from flightd.vo.synth import DepthNoise, RoomScene, T_body_cam_forward

        super().__init__(cfg, host, "vo-render")
        self.intrinsics = Intrinsics(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy)
        self.scene = RoomScene(cfg.room_seed, size_m=cfg.room_size_m, n_crates=cfg.n_crates, n_pillars=0)
        self.noise = DepthNoise(seed, cfg.depth_sigma_mm_at_1m, cfg.depth_invalid_fraction)
        self.T_body_cam = T_body_cam_forward()
        self.T_body_cam[:3, 3] = cfg.camera_offset_frd_m
        self.T_room_ned = make_T(np.eye(3), -np.asarray(cfg.room_origin_ned_m, dtype=np.float64))
        self._pending: Future[tuple[_Snap, np.ndarray]] | None = None
        self._next_s = 0.0
        self._frame_id = 0

    def T_room_cam(self, p_ned_m: Any, q_wxyz: Any) -> np.ndarray:
        return self.T_room_ned @ make_T(rot_from_quat(tuple(q_wxyz)), p_ned_m) @ self.T_body_cam

    def tick(self, t_s: float, vehicle: Any, tilt_rad: float = 0.0) -> None:
        """Called every physics step with the TRUE state; schedules the render when due."""
        if self._pending is not None and self._pending.done():
            self._deliver(self._pending)
            self._pending = None
        if t_s < self._next_s - 1e-9:
            return
        self._next_s += 1.0 / self.cfg.rate_hz
        self._frame_id += 1
        if self._pending is not None:
            self.dropped += 1
            return
        snap = _Snap(t_s, self._frame_id, tuple(vehicle.p_ned_m), tuple(vehicle.q))
        self._pending = self._pool.submit(self._render, snap)

    def render(self, snap: _Snap) -> tuple[np.ndarray, np.ndarray]:
        color, depth = self.scene.render(
            self.T_room_cam(snap.p_ned_m, snap.q_wxyz),
            self.intrinsics,
            depth_noise=self.noise,
            noise_key=snap.frame_id,
        )
        return color, depth

    def _render(self, snap: _Snap) -> tuple[_Snap, np.ndarray]:
        color, depth = self.render(snap)
        return snap, pack_rgbd(color, depth)

    def _deliver(self, fut: Future[tuple[_Snap, np.ndarray]]) -> None:
        try:
            snap, arr = fut.result()
        except Exception:  # a render bug must not stop the autopilot
            log.exception("vo camera render failed")
            return
        self.rendered += 1
        extra = {
            "intrinsics": [
                self.cfg.width,
                self.cfg.height,
                self.cfg.fx,
                self.cfg.fy,
                self.cfg.cx,
                self.cfg.cy,
            ]
        }
        self.broadcast(encode_frame(FrameKind.RGBD, snap.frame_id, snap.t_s, arr, extra))
