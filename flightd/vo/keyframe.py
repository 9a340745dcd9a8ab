"""Keyframe-based classical RGBD odometry: every frame is measured against a retained keyframe.

Frame-to-frame odometry (``classical.ClassicalOdometry``) chains one relative pose per frame, so its
error grows with the number of frames (a random walk, plus any per-pair bias times the count). Here
the corners of a keyframe are tracked into each following frame and PnP gives T_kf_curr directly; a
new keyframe is taken only when the old one stops supporting a good estimate (``switch_reason``:
too few inliers, too small a share of the keyframe's corners, inliers bunched in a corner, too large
a rotation or baseline), so the error accumulates per keyframe switch instead of per frame. A camera
hovering with jitter keeps one keyframe and its pose error stays bounded.

In flight the gain is smaller: measured against an older keyframe the KLT templates deform and the
pose error grows with the baseline, so keyframes switch every 2-3 frames at 7.5 fps, and much of
the frame-to-frame drift grows with the distance flown rather than with the frame count. On the
3 held-out 10-minute flights (docs/vo_eval.json, flight_level) the visual-only yaw error drops from
0.94 to 0.69 deg, roll / pitch rise from 0.35 / 0.35 to 0.36 / 0.41 deg, and fused with the IMU the
yaw error is larger than with frame-to-frame odometry (1.04 against 0.70 deg).

Per frame the work is one KLT (forward + backward) against the keyframe and one PnP, as
frame-to-frame; corners are detected only when a keyframe is taken (frame-to-frame detects on every
frame), so it costs no more per frame than the frame-to-frame odometry.

Output (a ``RelativePoseEstimator``): ``T_prev_curr = inv(T_kf_prev) T_kf_curr`` with T_kf_prev the
previous output against the same keyframe, so a consumer that chains T_prev_curr holds exactly
T_world_kf T_kf_curr (no per-frame accumulation). The keyframe measurement itself is in
``keyframe_index`` / ``T_kf_curr`` / ``kf_covariance_6x6`` for a filter
(``ukf.KeyframeFusion``); ``new_keyframe`` marks a frame that becomes the next keyframe.

Losing the keyframe (the measurement against it fails): the previous frame becomes the keyframe (its
pose in the old keyframe is the last output, which is what the consumer chained) and the current
frame is measured against it, one frame-to-frame step. A frame that fails against both keeps the
keyframe and the previous pose: the consumer added no motion for it, so the next output stays
consistent with what it holds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from flightd.vo.classical import (
    ClassicalConfig,
    ClassicalOdometry,
    _check_frame,
    _inv,
    _Keyframe,
    rotvec_from_matrix,
)
from flightd.vo.estimator import RelativePose, failed_pose

if TYPE_CHECKING:
    from flightd.vo.dataset import Intrinsics, RgbdFrame

__all__ = ["KeyframeConfig", "KeyframeOdometry", "switch_reason"]


@dataclass(frozen=True)
class KeyframeConfig:
    """When the current frame replaces the keyframe (after it was measured against it)."""

    # A switch costs one chained step of error, so keep the keyframe while the estimate is still
    # well supported; these thresholds are well above ClassicalConfig's failure limits (20 / 15) so
    # the switch happens while the measurement against the old keyframe is still good.
    min_inliers: int = 120
    min_inlier_frac: float = 0.3  # inliers / the keyframe's corners: the overlap left
    min_spread_frac: float = 0.15  # inlier bounding box / image area
    max_rotation_deg: float = 30.0  # KLT templates do not survive large viewpoint changes
    max_translation_m: float = 1.5
    max_age_frames: int = 0  # 0: no limit
    # Measured against an older keyframe the pose gets less accurate (the KLT templates of the
    # keyframe deform with the viewpoint). Switch once the rotation variance against the keyframe
    # grew in one frame by more than this times what one fresh frame pair has (its first
    # measurement): from then on, chaining one more pair would add less error. 0 disables.
    max_variance_growth: float = 1.0


def switch_reason(
    cfg: KeyframeConfig,
    inliers: int,
    keyframe_corners: int,
    spread_frac: float,
    T_kf_curr: np.ndarray,
    age_frames: int,
    rot_var: tuple[float, float, float] | None = None,
) -> str:
    """Why the current frame must become the keyframe ('' to keep the old one).

    rot_var: rotation variance (trace, rad²) of the first measurement against this keyframe, of the
    previous one and of this one.
    """
    if inliers < cfg.min_inliers:
        return f"inliers {inliers} < {cfg.min_inliers}"
    if keyframe_corners > 0 and inliers < cfg.min_inlier_frac * keyframe_corners:
        return f"inliers {inliers} < {cfg.min_inlier_frac:g} of {keyframe_corners} keyframe corners"
    if spread_frac < cfg.min_spread_frac:
        return f"inlier spread {spread_frac:.3f} < {cfg.min_spread_frac:g}"
    ang = math.degrees(float(np.linalg.norm(rotvec_from_matrix(T_kf_curr[:3, :3]))))
    if ang > cfg.max_rotation_deg:
        return f"rotation {ang:.1f} deg > {cfg.max_rotation_deg:g}"
    dist = float(np.linalg.norm(T_kf_curr[:3, 3]))
    if dist > cfg.max_translation_m:
        return f"baseline {dist:.2f} m > {cfg.max_translation_m:g}"
    if cfg.max_age_frames > 0 and age_frames >= cfg.max_age_frames:
        return f"age {age_frames} frames"
    if cfg.max_variance_growth > 0 and rot_var is not None and age_frames >= 2:
        first, prev, now = rot_var
        if now - prev > cfg.max_variance_growth * first:
            return f"rotation variance grew {now / max(prev, 1e-30):.2f}x in one frame"
    return ""


class KeyframeOdometry(ClassicalOdometry):
    """GFTT + KLT + PnP against a retained keyframe (a ``RelativePoseEstimator``, see the module)."""

    name = "classical_kf"
    keyframes = True  # consumers feed kf measurements to the UKF (ukf.KeyframeFusion)

    def __init__(self, config: ClassicalConfig | None = None, keyframe: KeyframeConfig | None = None) -> None:
        self.step_config = config or ClassicalConfig()
        # The per-frame plausibility limits apply to the step between frames (checked here); the
        # pose against the keyframe may legitimately be larger.
        super().__init__(replace(self.step_config, max_translation_m=10.0, max_rotation_rad=math.pi))
        self.keyframe_config = keyframe or KeyframeConfig()
        self.switches = 0  # keyframes taken after a good measurement
        self.reanchors = 0  # keyframe lost: the previous frame became the keyframe
        self._reset_state()

    def _reset_state(self) -> None:
        self._kf: _Keyframe | None = None
        self._kf_age = 0
        self._var_first = 0.0
        self._last: tuple[np.ndarray, int] | None = None  # identity of the last curr
        self._last_gray: np.ndarray | None = None
        self._T_kf_prev = np.eye(4)  # the last output's pose in the keyframe (what the consumer holds)
        self._cov_kf_prev = np.zeros((6, 6))
        self._step: np.ndarray | None = None  # last T_prev_curr, for the constant-velocity seed

    def reset(self) -> None:
        super().reset()
        self._reset_state()

    def _measure(
        self, kf: _Keyframe, curr_gray: np.ndarray, intrinsics: Intrinsics, T_kf_pred: np.ndarray | None
    ) -> RelativePose:
        self._T_curr_prev_last = None if T_kf_pred is None else _inv(T_kf_pred)
        try:
            return self._solve(kf, curr_gray, intrinsics)
        except cv2.error as exc:  # degenerate input: bad data, as in ClassicalOdometry
            return failed_pose(f"opencv error: {str(exc).strip().splitlines()[-1][:120]}")

    def _implausible(self, T_step: np.ndarray) -> str:
        c = self.step_config
        ang = float(np.linalg.norm(rotvec_from_matrix(T_step[:3, :3])))
        dist = float(np.linalg.norm(T_step[:3, 3]))
        if ang > c.max_rotation_rad or dist > c.max_translation_m:
            return f"implausible motion ({math.degrees(ang):.1f} deg, {dist:.3f} m per frame)"
        return ""

    def estimate(self, prev: RgbdFrame, curr: RgbdFrame, intrinsics: Intrinsics) -> RelativePose:
        _check_frame(prev, intrinsics, "prev")
        _check_frame(curr, intrinsics, "curr")
        t0 = time.perf_counter()
        follows = (
            self._kf is not None
            and self._last is not None
            and self._last[0] is prev.color
            and self._last[1] == int(prev.index)
        )
        if not follows:  # first call, or the caller skipped frames: prev is the keyframe
            self._reset_state()
            self._kf = self._keyframe(prev, intrinsics, None)
        assert self._kf is not None
        curr_gray = self._gray(curr)
        kf = self._kf
        T_kf_prev, cov_kf_prev = self._T_kf_prev, self._cov_kf_prev
        pred = T_kf_prev if self._step is None else T_kf_prev @ self._step
        r = self._measure(kf, curr_gray, intrinsics, pred)
        reason = r.reason
        if r.ok and (why := self._implausible(_inv(T_kf_prev) @ r.T_prev_curr)):
            r, reason = failed_pose(why, r.inliers), why
        lost = False
        if not r.ok and kf.index != int(prev.index):
            # Keyframe lost: measure one step from prev, whose pose in the keyframe is the last
            # output (what the consumer chained); the result is still stated against the old
            # keyframe (T_kf_prev T_prev_curr), and curr becomes the keyframe.
            anchor = self._keyframe(prev, intrinsics, self._last_gray)
            r2 = self._measure(anchor, curr_gray, intrinsics, self._step)
            if r2.ok and r2.covariance_6x6 is not None and not (why := self._implausible(r2.T_prev_curr)):
                T_kf_curr = T_kf_prev @ r2.T_prev_curr
                cov_kf_curr = _compose_cov(T_kf_prev, cov_kf_prev, r2.T_prev_curr, r2.covariance_6x6)
                r = replace(r2, T_prev_curr=T_kf_curr, covariance_6x6=cov_kf_curr)
                lost = True
                self.reanchors += 1
            else:
                reason = f"{reason}; against the previous frame: {r2.reason or why}"
        self._last = (curr.color, int(curr.index))
        self._last_gray = curr_gray
        if not r.ok or r.covariance_6x6 is None:
            self._step = None  # keep the keyframe and T_kf_prev: the consumer added no motion
            out = failed_pose(reason or r.reason or "no covariance", r.inliers)
            out.debug["ms"] = (time.perf_counter() - t0) * 1e3
            return out
        T_kf_curr = r.T_prev_curr
        cov_kf_curr = r.covariance_6x6
        T_step = _inv(T_kf_prev) @ T_kf_curr
        self._kf_age += 1
        var_now = float(np.trace(cov_kf_curr[3:, 3:]))
        if self._kf_age == 1:
            self._var_first = var_now
        var_prev = float(np.trace(cov_kf_prev[3:, 3:])) if self._kf_age > 1 else var_now
        why_switch = "keyframe lost"
        if not lost:
            why_switch = switch_reason(
                self.keyframe_config,
                r.inliers,
                len(kf.corners_px),
                float(r.debug.get("spread", 1.0)),
                T_kf_curr,
                self._kf_age,
                (self._var_first, var_prev, var_now),
            )
        kf_index = kf.index
        if why_switch:
            self._kf = self._keyframe(curr, intrinsics, curr_gray)
            self._kf_age = 0
            self._T_kf_prev, self._cov_kf_prev = np.eye(4), np.zeros((6, 6))
            self.switches += 0 if lost else 1
        else:
            self._T_kf_prev, self._cov_kf_prev = T_kf_curr, cov_kf_curr
        self._step = T_step
        # The step's error is the difference of two errors against the same keyframe, whose shared
        # part (the keyframe's depth and corners) cancels: their sum over-states it, the safe side.
        cov_step = cov_kf_curr + cov_kf_prev
        debug = dict(r.debug)
        debug["keyframe"] = float(kf_index)
        debug["ms"] = (time.perf_counter() - t0) * 1e3
        return RelativePose(
            T_step,
            0.5 * (cov_step + cov_step.T),
            r.inliers,
            True,
            "",
            debug=debug,
            keyframe_index=kf_index,
            T_kf_curr=T_kf_curr.copy(),
            kf_covariance_6x6=cov_kf_curr.copy(),
            new_keyframe=bool(why_switch),
        )


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _compose_cov(T_a: np.ndarray, C_a: np.ndarray, T_b: np.ndarray, C_b: np.ndarray) -> np.ndarray:
    """Covariance of T_a T_b from independent (t, left δθ) covariances of T_a and of T_b.

    t = t_a + R_a t_b, R = R_a R_b: a left δθ_a moves t by δθ_a x (R_a t_b) and R by δθ_a; the
    errors of T_b enter rotated by R_a.
    """
    R_a = T_a[:3, :3]
    G_a = np.eye(6)
    G_a[:3, 3:] = -_skew(R_a @ T_b[:3, 3])
    G_b = np.zeros((6, 6))
    G_b[:3, :3] = R_a
    G_b[3:, 3:] = R_a
    C = G_a @ C_a @ G_a.T + G_b @ C_b @ G_b.T
    return 0.5 * (C + C.T)
