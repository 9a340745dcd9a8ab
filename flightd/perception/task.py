"""Perception tasks: detector on camera frames, depth (fusion or plane) on ToF frames, 3D lift.

Subscribes: camera (CameraFrame), tof (ToFFrame), servo_state (ServoState).
Publishes: detections (Detections), detections_3d (Detections3D), wall_plane (WallPlane, plane mode).

The numeric work runs in one single-thread executor per stage (OpenCV and onnxruntime release the
GIL), so the 200 Hz control loop keeps its period. Each stage takes the newest frame when it is
free and skips older ones (latest-value topics count what was skipped). Depth is looked up at the
camera frame's own timestamp in a short history of ToF results, never "the latest".

Latency trace (live loop, with a clock): each frame's FrameTrace gains the stamps of this task
(taken from the loop, dispatched to the detector thread, detected, lifted) and rides on the
Detections and Detections3D it produces; the stamps are read on the daemon clock, and the
detector's thread CPU time is kept beside its wall time to tell waiting from computing.
"""

from __future__ import annotations

import asyncio
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from flightd.bus import Bus
from flightd.clock import Clock
from flightd.log import get_logger
from flightd.msgs import (
    CameraFrame,
    Detections,
    Detections3D,
    FrameTrace,
    MissionStatus,
    ServoState,
    ToFFrame,
    WallPlane,
)
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import DepthConfig, DepthFusion, DepthLookup, NormalEstimation
from flightd.perception.detector import DetectorConfig, MeteredDetector
from flightd.perception.window import WindowPlan, WindowPolicy
from flightd.priority import raise_thread_priority
from flightd.tracking.core import TrackEstimate

log = get_logger("flightd.perception")


class PerceptionTask:
    INPUTS = (CameraFrame, ToFFrame, ServoState)
    OUTPUTS = (Detections, Detections3D, WallPlane)

    def __init__(
        self,
        bus: Bus,
        detector: MeteredDetector,
        depth: DepthFusion | NormalEstimation,
        depth_config: DepthConfig,
        default_arm_angle_rad: float = 0.0,
        detector_config: DetectorConfig | None = None,
        wall: NormalEstimation | None = None,
        clock: Clock | None = None,
        camera: KannalaBrandtCamera | None = None,
    ) -> None:
        self.detector = detector
        self.clock = clock  # None: no latency trace (replay, tests of the numbers only)
        self.depth = depth
        # The wall plane for the mission (normal keeping, distance): with full fusion as the depth
        # source, a plane fit runs on the same ToF frame besides it.
        self.wall = wall
        # What the running objects were built from; retune() compares against these.
        self._detector_config = detector_config or DetectorConfig()
        self._depth_config = depth_config
        self.lookup = DepthLookup(depth_config.lookup)
        self.camera = bus.topic("camera", CameraFrame)
        self.tof = bus.topic("tof", ToFFrame)
        self.servo = bus.topic("servo_state", ServoState)
        self.t_det = bus.topic("detections", Detections)
        self.t_det3 = bus.topic("detections_3d", Detections3D)
        self.t_plane = bus.topic("wall_plane", WallPlane)
        self.default_arm_angle_rad = default_arm_angle_rad
        # Subscribed at construction: a frame published before run() starts is still seen.
        self._camera_sub = self.camera.subscribe()
        self._tof_sub = self.tof.subscribe()
        # Both workers run at the latency path's priority (flightd.priority): background load on
        # the machine otherwise takes their CPU and every frame waits for it.
        self._det_pool = ThreadPoolExecutor(1, "detector", initializer=raise_thread_priority)
        self._depth_pool = ThreadPoolExecutor(1, "depth", initializer=raise_thread_priority)
        # Track-guided window (flightd.perception.window): the followed target's estimate and the
        # mission's state say where to look. The rest-of-frame search runs on a thread of its own at
        # the default priority, behind the latency path.
        self.t_target = bus.topic("target_estimate", TrackEstimate)
        self.t_mission = bus.topic("mission_status", MissionStatus)
        full_camera = camera or getattr(depth, "camera_full", None) or getattr(depth, "camera", None)
        self._camera = full_camera
        self.window: WindowPolicy | None = None
        self._make_window_policy()
        self._rest_pool = ThreadPoolExecutor(1, "detector-rest")
        self._rest_busy = False
        self.rest_batches = 0
        self.depth_frames = 0
        self.depth_errors = 0
        self.points_total = 0
        self.points_valid = 0

    def arm_angle_for(self, frame_angle: float | None) -> float:
        """The frame's own arm angle if the backend knew it, else the servo's latest feedback."""
        if frame_angle is not None and math.isfinite(frame_angle):
            return frame_angle
        s = self.servo.latest()
        return s.angle_rad if s is not None else self.default_arm_angle_rad

    async def run(self) -> None:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._camera_loop(), name="detector")
                tg.create_task(self._tof_loop(), name="depth")
        finally:
            self._det_pool.shutdown(wait=False, cancel_futures=True)
            self._depth_pool.shutdown(wait=False, cancel_futures=True)
            self._rest_pool.shutdown(wait=False, cancel_futures=True)

    def _make_window_policy(self) -> None:
        cfg = self._detector_config.window
        cam = self._camera
        ok = cfg.enabled and cam is not None and self.detector.supports_window()
        self.window = WindowPolicy(cfg, cam) if ok and cam is not None else None

    def plan(self, frame: CameraFrame, *, rest_possible: bool = True) -> WindowPlan:
        """Where to search this frame (on the loop's thread: reads the latest estimate and state)."""
        policy, cam = self.window, self._camera
        shape = getattr(frame.image, "shape", None)
        if policy is None or cam is None or shape is None or tuple(shape[:2]) != (cam.height, cam.width):
            return WindowPlan(None, False, "off")
        mission = self.t_mission.latest()
        return policy.plan(
            frame.t_s,
            self.t_target.latest(),
            mission.state if mission is not None else None,
            rest_possible=rest_possible,
        )

    def _detect_planned(self, frame: CameraFrame, plan: WindowPlan) -> Detections:
        """The window's hits and, when a rest-of-frame search is due, the rest's, as one batch (lockstep
        and replay: the same hits as the full frame, in a deterministic order)."""
        dets, _ = self._detect_searched(frame, plan)
        return dets

    def _detect_searched(self, frame: CameraFrame, plan: WindowPlan) -> tuple[Detections, str]:
        """_detect_planned and what was searched: full, window, window+full (the window had nothing)."""
        misses = self.detector.window_misses
        dets = self.detector.detect(frame.image, frame.t_s, frame.frame_id, plan.window)
        if plan.window is None:
            return dets, "full"
        if self.detector.window_misses != misses:
            return dets, "window+full"
        if plan.rest:
            rest = self.detector.detect_rest(frame.image, frame.t_s, frame.frame_id, plan.window)
            return replace(dets, items=dets.items + rest.items), "window+rest"
        return dets, "window"

    async def _rest_of(self, frame: CameraFrame, window: tuple[int, int, int, int]) -> None:
        """The rest of a windowed frame, published as a second batch of the same frame (no trace)."""
        loop = asyncio.get_running_loop()
        try:
            rest = await loop.run_in_executor(
                self._rest_pool, self.detector.detect_rest, frame.image, frame.t_s, frame.frame_id, window
            )
            self.rest_batches += 1
            self._publish_detections(rest)
        finally:
            self._rest_busy = False

    async def _camera_loop(self) -> None:
        loop = asyncio.get_running_loop()
        sub = self._camera_sub
        background = self._detector_config.window.background_rest
        rest_tasks: set[asyncio.Task[None]] = set()
        while True:
            frame = await sub.next()
            plan = self.plan(frame, rest_possible=not self._rest_busy)
            if not background:
                plan_now, rest_later = plan, False
            else:
                plan_now, rest_later = replace(plan, rest=False), plan.rest and plan.window is not None
            misses = self.detector.window_misses
            if self.clock is None or not getattr(getattr(self.clock, "sync", None), "synced", True):
                # Not traced before the link clock follows the autopilot: the capture stamp is
                # autopilot time, the others would still be host time.
                dets = await loop.run_in_executor(self._det_pool, self._detect_planned, frame, plan_now)
            else:
                trace = FrameTrace(
                    frame.frame_id, frame.t_s, frame.received_t_s, dequeued_t_s=self.clock.now_s()
                )
                dets = await loop.run_in_executor(self._det_pool, self._detect_traced, frame, trace, plan_now)
            self._publish_detections(dets)
            # A window that found nothing searched the whole frame already: no rest to do.
            if rest_later and self.detector.window_misses == misses and plan.window is not None:
                self._rest_busy = True
                task = asyncio.create_task(self._rest_of(frame, plan.window), name="detector rest")
                rest_tasks.add(task)
                task.add_done_callback(rest_tasks.discard)

    def submit_camera(self, frame: CameraFrame) -> Future[Detections]:
        """The detector on its worker thread; `publish_detections(result)` later, on the loop's
        thread (lockstep: at a fixed later tick, whatever the thread's pace). A due rest-of-frame
        search is merged into the same batch."""
        return self._det_pool.submit(self._detect_planned, frame, self.plan(frame))

    def submit_tof(self, tof: ToFFrame) -> Future[tuple[Any, WallPlane | None]]:
        """Depth on its worker thread; `publish_depth_result(future)` later, on the loop's thread."""
        return self._depth_pool.submit(self._depth_of, tof, self.arm_angle_for(None))

    def publish_detections(self, dets: Detections) -> Detections3D:
        return self._publish_detections(dets)

    def publish_depth_result(self, fut: Future[tuple[Any, WallPlane | None]], frame_id: int) -> bool:
        """A submitted depth frame's result published; False when depth failed for it (counted)."""
        try:
            result = fut.result()
        except Exception:  # as in the live loop: a bad cloud must not stop depth for the next one
            self.depth_errors += 1
            log.exception("depth failed", frame_id=frame_id)
            return False
        self._publish_depth(result)
        return True

    def _detect_traced(self, frame: CameraFrame, trace: FrameTrace, plan: WindowPlan) -> Detections:
        """detect() with its stamps, on the detector thread."""
        assert self.clock is not None
        now_s = self.clock.now_s
        t0_s, cpu0_s = now_s(), time.thread_time()
        dets, search = self._detect_searched(frame, plan)
        cpu_s = (time.thread_time() - cpu0_s) * getattr(self.clock, "rate", 1.0)  # in autopilot seconds
        trace = replace(
            trace,
            detect_start_t_s=t0_s,
            detect_end_t_s=now_s(),
            detect_cpu_s=cpu_s,
            detector=dets.detector,
            search=search,
        )
        return replace(dets, trace=trace)

    def process_camera(self, frame: CameraFrame) -> Detections3D:
        """One camera frame on the calling thread (replay: no executor, nothing reordered)."""
        return self._publish_detections(self._detect_planned(frame, self.plan(frame)))

    def process_tof(self, tof: ToFFrame) -> bool:
        """One ToF frame on the calling thread (replay); False when depth failed for it."""
        try:
            result = self._depth_of(tof, self.arm_angle_for(None))
        except Exception:  # as in the live loop: a bad cloud must not stop depth for the next one
            self.depth_errors += 1
            log.exception("depth failed", frame_id=tof.frame_id)
            return False
        self._publish_depth(result)
        return True

    def _publish_detections(self, dets: Detections) -> Detections3D:
        self.t_det.publish(dets)
        d3 = self.lookup.lift(dets)
        if dets.trace is not None and self.clock is not None:
            d3 = replace(d3, trace=replace(dets.trace, lifted_t_s=self.clock.now_s()))
        self.points_total += len(d3.points)
        self.points_valid += sum(1 for p in d3.points if p.valid)
        self.t_det3.publish(d3)
        return d3

    async def _tof_loop(self) -> None:
        loop = asyncio.get_running_loop()
        sub = self._tof_sub
        while True:
            tof = await sub.next()
            angle = self.arm_angle_for(None)
            try:
                result = await loop.run_in_executor(self._depth_pool, self._depth_of, tof, angle)
            except Exception:  # a bad cloud must not stop depth for the next one
                self.depth_errors += 1
                log.exception("depth failed", frame_id=tof.frame_id)
                continue
            self._publish_depth(result)

    def _publish_depth(self, result: Any) -> None:
        self.depth_frames += 1
        depth, plane = result
        self.lookup.push(depth)
        if plane is not None:
            self.t_plane.publish(plane)

    def _depth_of(self, tof: ToFFrame, angle: float) -> tuple[Any, WallPlane | None]:
        depth = self.depth  # one read per frame: retune() swaps whole objects between frames
        if isinstance(depth, DepthFusion):
            fused = depth.fuse(tof, angle)
            wall = self.wall.estimate(tof, angle).plane if self.wall is not None else None
            return fused, wall
        est = depth.estimate(tof, angle)
        return est, est.plane

    def retune(self, detector: DetectorConfig, depth: DepthConfig) -> None:
        """Live tuning (operator PARAM_SET): new detector and depth objects are built here first, and
        only when both could be built are they handed over, each as one reference swap that the
        worker thread picks up before its next frame; a frame in flight finishes on the old ones.
        Raises (ConfigError / ValueError) with nothing changed when a setting cannot apply."""
        new_core = None
        if detector != self._detector_config:
            new_core = self.detector.retuned_core(detector)
        new_depth: DepthFusion | NormalEstimation | None = None
        if depth.fusion != self._depth_config.fusion or depth.plane != self._depth_config.plane:
            old = self.depth
            if isinstance(old, DepthFusion):
                new_depth = DepthFusion(depth.fusion, old.camera_full, old.extrinsics)
            else:
                new_depth = NormalEstimation(depth.plane, old.camera, old.extrinsics)
        if new_core is not None:
            self.detector.swap_core(new_core)
        if new_depth is not None:
            self.depth = new_depth
        if self.wall is not None and depth.plane != self._depth_config.plane:
            self.wall = NormalEstimation(depth.plane, self.wall.camera, self.wall.extrinsics)
        window_changed = detector.window != self._detector_config.window
        self._detector_config, self._depth_config = detector, depth
        if window_changed or new_core is not None:
            self._make_window_policy()
        log.info("perception retuned", detector=new_core is not None, depth=new_depth is not None)

    def status(self) -> dict[str, Any]:
        last = self.t_det3.latest()
        latest = (
            [] if last is None else [[round(c, 3) for c in p.p_cam_m] for p in last.points if p.valid][:20]
        )
        return {
            "detector": self.detector.status(),
            "depth_frames": self.depth_frames,
            "depth_errors": self.depth_errors,
            "points_total": self.points_total,
            "points_valid": self.points_valid,
            "latest_valid_p_cam_m": latest,
            "window": None if self.window is None else dict(self.window.reasons),
            "rest_batches": self.rest_batches,
        }
