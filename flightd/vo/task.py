"""The daemon's `vision_odometry` task: RGBD frames + the autopilot's IMU -> ODOMETRY (or
VISION_POSITION_ESTIMATE) to the autopilot at camera rate, for GPS-denied flight.

Subscribes: `rgbd` (RgbdCapture, from the `sim` or `replay` RGBD source), `odometry` (Odometry:
the autopilot's own estimate, used only to start the filter). Link listener: HIGHRES_IMU (every
sample, queued for the filter: a latest-value topic would drop samples the UKF needs) and
ATTITUDE_QUATERNION (the attitude to start from when the autopilot has no position yet).
Publishes: `vision_odometry` (VisionOdometry). Sends: ODOMETRY or VISION_POSITION_ESTIMATE.

The frame-to-frame estimator and the UKF (flightd.vo.vio.VioCore) run in one worker thread, never
in the event loop: OpenCV and numpy release the GIL, so the 200 Hz control loop keeps its period.
A frame that arrives while the worker is busy replaces the waiting one (latest value; counted as
`frames_skipped`).

On the wire (`odometry_message`): frame_id MAV_FRAME_LOCAL_FRD (the vision frame, see vio.py: its
axes are the autopilot's local NED at start, its origin the autopilot's position or the start
point), child_frame_id MAV_FRAME_BODY_FRD (velocity and rates in the body frame, as MAVLink
defines), pose covariance (x, y, z, roll, pitch, yaw) and velocity covariance as the upper-right
triangles of 6x6 matrices, row-major, `reset_counter` = filter restarts, estimator_type
MAV_ESTIMATOR_TYPE_VISION. time_usec is the frame's capture time on the autopilot clock. Nothing
non-finite is ever sent: such a state is counted, the filter restarts and the frame is skipped.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from flightd.bus import Bus
from flightd.link.codec import mavlink
from flightd.log import get_logger
from flightd.msgs import Imu, Odometry, RgbdCapture, VisionOdometry
from flightd.vo.config import VisionOdometryConfig
from flightd.vo.poses import euler_from_quat, quat_to_matrix
from flightd.vo.vio import VioCore, VioOutput

log = get_logger("flightd.vo")

HIGHRES_IMU_ID = 105
IMU_REQUEST_RETRY_S = 2.0  # ask for HIGHRES_IMU again until it arrives at half the rate
IMU_REQUEST_ATTEMPTS = 10
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_VISION = 2
WAIT_LINK_S = 3600.0  # the IMU request waits this long for the autopilot (the app gives up sooner)
RATE_WINDOW = 30  # frames in the output-rate and latency averages


def upper_triangle_21(C: np.ndarray) -> list[float]:
    """The 21 entries of a symmetric 6x6 matrix's upper-right triangle, row-major (MAVLink covariance)."""
    return [float(C[i, j]) for i in range(6) for j in range(i, 6)]


def odometry_message(out: VioOutput, *, var_rate_radps2: float, quality: int) -> Any:
    """ODOMETRY: vision frame (LOCAL_FRD) pose, body FRD velocity and rates, covariances."""
    R = quat_to_matrix(np.asarray(out.q_wxyz))
    v_body = R.T @ np.asarray(out.v_mps)
    vel6 = np.zeros((6, 6))
    vel6[:3, :3] = R.T @ out.vel_cov_3x3 @ R
    vel6[3:, 3:] = np.eye(3) * var_rate_radps2
    q = out.q_wxyz
    return mavlink.MAVLink_odometry_message(
        round(out.t_s * 1e6),
        MAV_FRAME_LOCAL_FRD,
        MAV_FRAME_BODY_FRD,
        out.p_m[0],
        out.p_m[1],
        out.p_m[2],
        [q[0], q[1], q[2], q[3]],
        float(v_body[0]),
        float(v_body[1]),
        float(v_body[2]),
        out.w_frd_radps[0],
        out.w_frd_radps[1],
        out.w_frd_radps[2],
        upper_triangle_21(out.pose_cov_6x6),
        upper_triangle_21(vel6),
        out.reset_counter & 0xFF,
        MAV_ESTIMATOR_TYPE_VISION,
        max(0, min(100, quality)),
    )


def vision_position_estimate_message(out: VioOutput) -> Any:
    """VISION_POSITION_ESTIMATE: position and Euler attitude (reporting only) with covariance."""
    roll, pitch, yaw = euler_from_quat(np.asarray(out.q_wxyz))
    return mavlink.MAVLink_vision_position_estimate_message(
        round(out.t_s * 1e6),
        out.p_m[0],
        out.p_m[1],
        out.p_m[2],
        roll,
        pitch,
        yaw,
        upper_triangle_21(out.pose_cov_6x6),
        out.reset_counter & 0xFF,
    )


def message_finite(msg: Any) -> bool:
    """Every float field (and list element) of a MAVLink message is finite."""
    for name in msg.get_fieldnames():
        v = getattr(msg, name)
        vals = v if isinstance(v, list | tuple) else [v]
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


def imu_from_mavlink(msg: Any) -> Imu | None:
    try:
        return Imu(
            msg.time_usec * 1e-6,
            (float(msg.xacc), float(msg.yacc), float(msg.zacc)),
            (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro)),
        )
    except (TypeError, ValueError):
        return None


class VisionOdometryTask:
    """See the module docstring."""

    INPUTS = (RgbdCapture, Odometry, Imu)
    OUTPUTS = (VisionOdometry,)

    def __init__(
        self,
        cfg: VisionOdometryConfig,
        bus: Bus,
        link: Any,
        core: VioCore,
        *,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.link = link
        self.core = core
        self.timer = timer
        self.t_rgbd = bus.topic("rgbd", RgbdCapture)
        self.t_odometry = bus.topic("odometry", Odometry)
        self.t_out = bus.topic("vision_odometry", VisionOdometry)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vision-odometry")
        self._var_rate = (cfg.gyro_noise_radps_sqrthz**2) * cfg.imu_rate_hz
        self.sent = 0
        self.not_sent_nonfinite = 0
        self.frames_skipped = 0
        self._latency_s: list[float] = []
        self._out_t: list[float] = []
        self._last_log_vo_ok = 0

    # -- link listener (event loop thread) ----------------------------------------------------------

    def on_mavlink(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HIGHRES_IMU":
            s = imu_from_mavlink(msg)
            if s is not None:
                self.core.add_imu(s)
        elif kind == "ATTITUDE_QUATERNION":
            self.core.set_attitude_hint(
                msg.time_boot_ms * 1e-3, (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
            )

    async def _request_imu(self) -> None:
        """Ask the autopilot for HIGHRES_IMU at imu_rate_hz until it comes (PX4 streams it slowly)."""
        for _ in range(IMU_REQUEST_ATTEMPTS):
            await self.link.wait_heartbeat(WAIT_LINK_S)
            before = self.core.imu_samples
            try:
                await self.link.command(
                    self.link.flavour.set_message_interval(HIGHRES_IMU_ID, self.cfg.imu_rate_hz), retries=1
                )
            except Exception as e:  # LinkError or a closed link: try again later
                log.warning("HIGHRES_IMU request refused", error=str(e))
            await self.link.clock.sleep(IMU_REQUEST_RETRY_S)
            got = (self.core.imu_samples - before) / IMU_REQUEST_RETRY_S
            if got >= 0.5 * self.cfg.imu_rate_hz:
                log.info("imu streaming", rate_hz=round(got, 1))
                return

    # -- frames ---------------------------------------------------------------------------------------

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        requester = (
            asyncio.create_task(self._request_imu(), name="vo imu request")
            if self.cfg.fusion == "ukf"
            else None
        )
        sub = self.t_rgbd.subscribe()
        try:
            while True:
                cap = await sub.next()
                self.frames_skipped = sub.missed
                odo = self.t_odometry.latest()
                if odo is not None and not self.core.started:
                    self.core.set_pose_hint(odo.t_s, odo.p_ned_m, odo.v_ned_mps, odo.q_wxyz)
                t0 = self.timer()
                out = await loop.run_in_executor(self._pool, self.core.process, cap)
                self._latency_s = [*self._latency_s[-RATE_WINDOW + 1 :], self.timer() - t0]
                if out is not None:
                    self._emit(out)
        finally:
            if requester is not None:
                requester.cancel()
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _emit(self, out: VioOutput) -> None:
        var_p = (float(out.pose_cov_6x6[0, 0]), float(out.pose_cov_6x6[1, 1]), float(out.pose_cov_6x6[2, 2]))
        self.t_out.publish(
            VisionOdometry(
                out.t_s, out.p_m, out.v_mps, out.q_wxyz, out.w_frd_radps, var_p, out.vo_ok, out.reset_counter
            )
        )
        self._out_t = [*self._out_t[-RATE_WINDOW + 1 :], out.t_s]
        if self.cfg.send == "none":
            return
        if self.cfg.send == "odometry":
            msg = odometry_message(out, var_rate_radps2=self._var_rate, quality=100 if out.vo_ok else 10)
        else:
            msg = vision_position_estimate_message(out)
        if not message_finite(msg):  # belt and braces: the core already refuses non-finite states
            self.not_sent_nonfinite += 1
            return
        self.link.send(msg)
        self.sent += 1

    def status(self) -> dict[str, Any]:
        lat = sorted(self._latency_s)
        ts = self._out_t
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) >= 2 and ts[-1] > ts[0] else 0.0
        return {
            **self.core.status(),
            "sent": self.sent,
            "send": self.cfg.send,
            "not_sent_nonfinite": self.not_sent_nonfinite,
            "frames_skipped": self.frames_skipped,
            "rate_hz": round(rate, 2),
            "latency_ms_p50": round(1e3 * lat[len(lat) // 2], 2) if lat else None,
            "latency_ms_max": round(1e3 * lat[-1], 2) if lat else None,
        }


def make_vision_odometry(cfg: VisionOdometryConfig, bus: Bus, link: Any) -> VisionOdometryTask:
    """The task with its estimator (classical or learned) and fusion from the profile section."""
    from flightd.vo.ukf import T_BODY_CAM_FORWARD, ImuNoise

    est: Any
    if cfg.estimator == "learned":
        from flightd.vo.learned import LearnedOdometry

        est = LearnedOdometry(cfg.model_path) if cfg.model_path else LearnedOdometry()
    elif cfg.estimator == "classical_kf":
        from flightd.vo.keyframe import KeyframeOdometry

        est = KeyframeOdometry()
    else:
        from flightd.vo.classical import ClassicalOdometry

        est = ClassicalOdometry()
    noise = ImuNoise(
        cfg.gyro_noise_radps_sqrthz, cfg.accel_noise_mps2_sqrthz, cfg.gyro_bias_rw, cfg.accel_bias_rw
    )
    T_body_cam = T_BODY_CAM_FORWARD.copy()
    T_body_cam[:3, 3] = cfg.camera_offset_frd_m
    core = VioCore(
        est, fusion=cfg.fusion, imu_noise=noise, T_body_cam=T_body_cam, max_failures=cfg.max_failures
    )
    task = VisionOdometryTask(cfg, bus, link, core)
    if hasattr(link, "add_listener"):
        link.add_listener(task.on_mavlink)
    return task
