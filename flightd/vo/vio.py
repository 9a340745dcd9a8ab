"""Vision-inertial odometry core of the daemon: frame-to-frame RGBD motion fused with the body IMU
(pure: no asyncio, no clock, no socket; the task feeds it IMU samples and frames in time order).

Inputs: `Imu` samples (HIGHRES_IMU, each holding since the previous one), `RgbdCapture` frames, and
hints of the autopilot's own estimate (attitude, and position / velocity when it has them).
Output per frame: `VioOutput`, the filter state at the frame's capture time.

World frame ("vision frame"): chosen when the filter starts. Its axes are the autopilot's local NED
(the initial attitude is the autopilot's, whose yaw is north-referenced by its compass) and its
origin is the autopilot's position when it reports one, else the vehicle's position at the start
(0, 0, 0). So with an autopilot that has a position the two frames coincide; GPS-denied, the
autopilot aligns its local frame to this one (PX4 EKF2 does that with EV in MAV_FRAME_LOCAL_FRD).

Fusion "ukf" (flightd.vo.ukf.VisualInertialUkf, stochastic cloning): the IMU propagates the state
to each frame's time; the relative camera motion between the previous and this frame updates it.
With a keyframe odometry (``keyframe.KeyframeOdometry``, estimator ``classical_kf``) the clone
is held at the keyframe instead (``ukf.KeyframeFusion``): each frame's pose against the keyframe
updates the filter, so the error grows per keyframe switch instead of per frame.
A frame without a usable motion estimate propagates on the IMU only; after `max_failures` such
frames in a row, or any non-finite state, the filter restarts from its last finite pose with wide
covariance and `reset_counter` grows (what ODOMETRY.reset_counter tells the autopilot). Fusion
"none": the relative poses are chained (velocity by finite differences), for sources without IMU.

Frames: world NED (as above), body FRD, camera optical (x right, y down, z forward); camera on
the body by `T_body_cam` (default: forward-looking, at the body origin).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightd.msgs import Imu, Quat, RgbdCapture, Vec3
from flightd.vo.dataset import Intrinsics, RgbdFrame
from flightd.vo.estimator import RelativePoseEstimator
from flightd.vo.poses import matrix_to_quat, quat_to_matrix
from flightd.vo.ukf import T_BODY_CAM_FORWARD, ImuNoise, KeyframeFusion, VisualInertialUkf

F64 = NDArray[np.float64]

HINT_MAX_AGE_S = 0.5  # an autopilot estimate older than this (vs the frame) is not used to start
MAX_PREDICT_S = 0.5  # an IMU gap longer than this is bridged in one step of this length (counted)
IMU_BUFFER = 4096  # ~20 s of 200 Hz IMU; older samples are dropped (counted)
RESTART_SIGMA_P_M = 0.05  # a restart keeps the last pose, with this much doubt
RESTART_SIGMA_V_MPS = 0.2


@dataclass(frozen=True, slots=True)
class VioOutput:
    """Filter state at `t_s` (world = vision frame, see the module docstring)."""

    t_s: float
    p_m: Vec3
    v_mps: Vec3  # world frame
    q_wxyz: Quat  # body -> world
    w_frd_radps: Vec3  # bias-corrected body rates of the latest IMU sample
    pose_cov_6x6: F64  # (x, y, z, roll, pitch, yaw): position [m²], small world-frame rotation [rad²]
    vel_cov_3x3: F64  # world-frame velocity [m²/s²]
    vo_ok: bool
    reset_counter: int


def _finite(*arrs: Any) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a, dtype=np.float64)))) for a in arrs)


class VioCore:
    """See the module docstring. Not thread-safe except `add_imu` (one producer, one consumer)."""

    def __init__(
        self,
        estimator: RelativePoseEstimator,
        *,
        fusion: str = "ukf",
        imu_noise: ImuNoise | None = None,
        T_body_cam: F64 | None = None,
        max_failures: int = 15,
    ) -> None:
        if fusion not in ("ukf", "none"):
            raise ValueError(f"fusion must be 'ukf' or 'none', is {fusion!r}")
        self.estimator = estimator
        self.fusion = fusion
        self.noise = imu_noise or ImuNoise()
        self.T_body_cam = (
            T_BODY_CAM_FORWARD.copy() if T_body_cam is None else np.asarray(T_body_cam, dtype=np.float64)
        )
        self.max_failures = max_failures
        self.ukf: VisualInertialUkf | None = None
        self._kf_fusion: KeyframeFusion | None = None  # keyframe odometry: clone held at the keyframe
        self._imu: collections.deque[Imu] = collections.deque()
        self._last_imu: Imu | None = None
        self._t_state = math.nan
        self._prev: RgbdFrame | None = None
        self._prev_t_s = math.nan
        self._intr: dict[tuple[int, int, float, float, float, float], Intrinsics] = {}
        self._att_hint: tuple[float, Quat] | None = None
        self._pose_hint: tuple[float, Vec3, Vec3, Quat] | None = None
        self._T_world_body = np.eye(4)  # fusion "none": chained pose
        self._v_none = np.zeros(3)
        self._consecutive_fail = 0
        self.reset_counter = 0
        self.started = False
        self._last_output: VioOutput | None = None  # the restart point
        # counters
        self.frames = 0
        self.vo_ok = 0
        self.vo_failures = 0
        self.ukf_rejected = 0
        self.restarts = 0
        self.waiting_attitude = 0
        self.nonfinite = 0
        self.imu_samples = 0
        self.imu_dropped = 0
        self.imu_late = 0
        self.imu_gaps = 0
        self.last_reason = ""

    # -- inputs -------------------------------------------------------------------------------------

    def add_imu(self, s: Imu) -> None:
        if not (_finite(s.accel_frd_mps2, s.gyro_frd_radps) and math.isfinite(s.t_s)):
            self.imu_dropped += 1
            return
        if len(self._imu) >= IMU_BUFFER:
            self._imu.popleft()
            self.imu_dropped += 1
        self._imu.append(s)
        self.imu_samples += 1

    def set_attitude_hint(self, t_s: float, q_wxyz: Quat) -> None:
        if _finite(q_wxyz) and abs(float(np.linalg.norm(q_wxyz)) - 1.0) < 0.01:
            self._att_hint = (t_s, q_wxyz)

    def set_pose_hint(self, t_s: float, p_m: Vec3, v_mps: Vec3, q_wxyz: Quat) -> None:
        if _finite(p_m, v_mps, q_wxyz):
            self._pose_hint = (t_s, p_m, v_mps, q_wxyz)
            self.set_attitude_hint(t_s, q_wxyz)

    # -- frames -------------------------------------------------------------------------------------

    def _intrinsics(self, k: tuple[int, int, float, float, float, float]) -> Intrinsics:
        intr = self._intr.get(k)
        if intr is None:
            intr = self._intr[k] = Intrinsics(
                int(k[0]), int(k[1]), float(k[2]), float(k[3]), float(k[4]), float(k[5])
            )
        return intr

    def process(self, cap: RgbdCapture) -> VioOutput | None:
        """One frame: the state at its capture time, or None (not started yet, or bad data)."""
        self.frames += 1
        frame = RgbdFrame(cap.frame_id, cap.color, cap.depth_mm, np.eye(4))
        if not self.started:
            if not self._start(cap.t_s, None):
                return None
            self._keyframe_start(frame.index)
            self._prev, self._prev_t_s = frame, cap.t_s
            return self._output(cap.t_s, vo_ok=False)
        if cap.t_s <= self._prev_t_s:
            self.last_reason = "frame older than the previous one"
            self.vo_failures += 1
            return None
        assert self._prev is not None
        r = self.estimator.estimate(self._prev, frame, self._intrinsics(cap.intrinsics))
        usable = r.ok and r.covariance_6x6 is not None and _finite(r.T_prev_curr, r.covariance_6x6)
        if usable:
            self.vo_ok += 1
        else:
            self.vo_failures += 1
            self.last_reason = r.reason or "no covariance"
        accepted = False
        if self.fusion == "ukf":
            assert self.ukf is not None
            self._advance(cap.t_s)
            if self._kf_fusion is not None:
                fused = self._kf_fusion.update(frame.index, r) if usable else None
                accepted = fused is True
                if fused is False:
                    self.ukf_rejected += 1
                    self.last_reason = "update gated out"
            elif usable:
                assert r.covariance_6x6 is not None
                accepted = self.ukf.update_relative(r.T_prev_curr, r.covariance_6x6)
                if not accepted:
                    self.ukf_rejected += 1
                    self.last_reason = "update gated out"
            else:
                self.ukf.skip_relative()
        else:
            accepted = usable
            dt = cap.t_s - self._prev_t_s
            if usable:
                T_body_cam = self.T_body_cam
                T_prev_curr_body = T_body_cam @ r.T_prev_curr @ np.linalg.inv(T_body_cam)
                p_old = self._T_world_body[:3, 3].copy()
                self._T_world_body = self._T_world_body @ T_prev_curr_body
                self._v_none = (self._T_world_body[:3, 3] - p_old) / dt
        self._consecutive_fail = 0 if accepted else self._consecutive_fail + 1
        self._prev, self._prev_t_s = frame, cap.t_s
        out = self._output(cap.t_s, vo_ok=accepted)
        if out is None or self._consecutive_fail >= self.max_failures:
            self._restart(cap.t_s)
            self._keyframe_start(frame.index)  # the estimator restarts with this frame as keyframe
            out = self._output(cap.t_s, vo_ok=False) if out is not None else None
        return out

    # -- filter management --------------------------------------------------------------------------

    def _start(self, t_s: float, last: VioOutput | None) -> bool:
        """Start (or restart from `last`) at t_s; False while no attitude is known."""
        if last is not None:
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix(np.asarray(last.q_wxyz))
            T[:3, 3] = last.p_m
            v = np.asarray(last.v_mps)
            sig_p, sig_v = RESTART_SIGMA_P_M, RESTART_SIGMA_V_MPS
        else:
            hint = self._pose_hint
            att = self._att_hint
            p = np.zeros(3)
            v = np.zeros(3)
            if hint is not None and abs(t_s - hint[0]) <= HINT_MAX_AGE_S:
                p, v = np.asarray(hint[1], dtype=np.float64), np.asarray(hint[2], dtype=np.float64)
                q: Quat | None = hint[3]
            elif att is not None and abs(t_s - att[0]) <= HINT_MAX_AGE_S:
                q = att[1]
            elif self.fusion == "none":
                q = (1.0, 0.0, 0.0, 0.0)
            else:
                q = None
            if q is None:
                self.waiting_attitude += 1
                self.last_reason = "waiting for the autopilot's attitude"
                return False
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix(np.asarray(q, dtype=np.float64))
            T[:3, 3] = p
            sig_p, sig_v = 0.01, 0.05
        self._T_world_body = T
        self._v_none = v.copy()
        if self.fusion == "ukf":
            if self.ukf is None:
                self.ukf = VisualInertialUkf(self.T_body_cam, self.noise)
            self.ukf.initialize(T, v, sigma_p_m=sig_p, sigma_v_mps=sig_v)
            self.reset_counter = self.ukf.resets
        else:
            self.reset_counter += int(self.started)
        while self._imu and self._imu[0].t_s <= t_s:
            self._last_imu = self._imu.popleft()
        self._t_state = t_s
        self.started = True
        self._consecutive_fail = 0
        self.estimator.reset()
        return True

    def _keyframe_start(self, frame_index: int) -> None:
        if self.fusion == "ukf" and self.ukf is not None and getattr(self.estimator, "keyframes", False):
            self._kf_fusion = KeyframeFusion(self.ukf)
            self._kf_fusion.start(frame_index)
        else:
            self._kf_fusion = None

    def _restart(self, t_s: float) -> None:
        self.restarts += 1
        last = self._last_output
        self.started = False
        self._start(t_s, last)

    def _advance(self, t_s: float) -> None:
        """Propagate the UKF on the IMU samples up to t_s (the one covering t_s is split)."""
        ukf = self.ukf
        assert ukf is not None
        while self._imu and self._imu[0].t_s <= t_s:
            s = self._imu.popleft()
            dt = s.t_s - self._t_state
            if dt <= 0.0:
                self.imu_late += 1
                continue
            self._predict(s, dt)
            self._t_state = s.t_s
            self._last_imu = s
        if t_s > self._t_state:
            s2 = self._imu[0] if self._imu else self._last_imu
            if s2 is None:
                self.imu_gaps += 1  # no IMU at all yet: the filter stands still
            else:
                self._predict(s2, t_s - self._t_state)
            self._t_state = t_s

    def _predict(self, s: Imu, dt: float) -> None:
        assert self.ukf is not None
        if dt > MAX_PREDICT_S:
            self.imu_gaps += 1
            dt = MAX_PREDICT_S
        self.ukf.predict_imu(np.asarray(s.gyro_frd_radps), np.asarray(s.accel_frd_mps2), dt)

    # -- output -------------------------------------------------------------------------------------

    def _output(self, t_s: float, *, vo_ok: bool) -> VioOutput | None:
        if self.fusion == "ukf":
            assert self.ukf is not None
            st = self.ukf.state()
            R = st.T_world_body[:3, :3]
            P = st.covariance_15x15
            G = np.zeros((6, 15))
            G[:3, :3] = np.eye(3)
            G[3:, 6:9] = R  # body-frame δθ -> world-frame small rotation
            pose_cov = G @ P @ G.T
            vel_cov = P[3:6, 3:6]
            p, v, q = st.p_world_m, st.v_world_mps, st.q_world_body
            bg = st.gyro_bias_radps
        else:
            R = self._T_world_body[:3, :3]
            p, v = self._T_world_body[:3, 3], self._v_none
            q = matrix_to_quat(R)
            pose_cov = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4]) * (1 + self.frames)  # chained: grows
            vel_cov = np.eye(3) * 0.01
            bg = np.zeros(3)
        w = np.zeros(3) if self._last_imu is None else np.asarray(self._last_imu.gyro_frd_radps) - bg
        if not _finite(p, v, q, w, pose_cov, vel_cov):
            self.nonfinite += 1
            self.last_reason = "non-finite state"
            return None
        out = VioOutput(
            t_s,
            (float(p[0]), float(p[1]), float(p[2])),
            (float(v[0]), float(v[1]), float(v[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            (float(w[0]), float(w[1]), float(w[2])),
            0.5 * (pose_cov + pose_cov.T),
            0.5 * (vel_cov + vel_cov.T),
            vo_ok,
            self.reset_counter,
        )
        self._last_output = out
        return out

    def status(self) -> dict[str, Any]:
        return {
            "started": self.started,
            "fusion": self.fusion,
            "frames": self.frames,
            "vo_ok": self.vo_ok,
            "vo_failures": self.vo_failures,
            "ukf_rejected": self.ukf_rejected,
            "restarts": self.restarts,
            "reset_counter": self.reset_counter,
            "waiting_attitude": self.waiting_attitude,
            "nonfinite": self.nonfinite,
            "imu_samples": self.imu_samples,
            "imu_dropped": self.imu_dropped,
            "imu_late": self.imu_late,
            "imu_gaps": self.imu_gaps,
            "last_reason": self.last_reason,
        }
