"""Shared interface of the frame-to-frame (relative) pose estimators of flightd.vo.

Every estimator (classical RGBD odometry in ``classical.py``, the learned network in ``learned.py``)
takes two consecutive RGBD frames and returns the pose of the current camera in the previous camera
frame, ``T_prev_curr`` (4x4, camera optical frame: x right, y down, z forward), so that
``T_world_curr = T_world_prev @ T_prev_curr``.

Two error regimes (STYLE §10): wrong dtypes or shapes are programmer errors and raise ValueError;
bad data (blank image, no valid depth, too few features, degenerate geometry) never raises, it
returns ``RelativePose(ok=False, reason=...)`` with the identity motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from flightd.vo.dataset import Intrinsics, RgbdFrame

__all__ = ["RelativePose", "RelativePoseEstimator", "failed_pose"]


@dataclass(frozen=True)
class RelativePose:
    """One frame-to-frame motion estimate.

    T_prev_curr: 4x4 rigid transform, pose of the current camera in the previous camera frame
        (p_prev = T_prev_curr @ p_curr), metres.
    covariance_6x6: covariance of the estimate, order (translation x y z [m²], rotation vector
        x y z [rad²]), both in the previous camera frame; ``None`` when the estimator gives none.
        The rotation part is the covariance of the small rotation δθ in
        ``R_prev_curr = exp([δθ]x) R_est``.
    inliers: number of correspondences (or 0) that support the estimate.
    ok: False when the estimate must not be used (then ``T_prev_curr`` is the identity).
    reason: why ``ok`` is False (empty when ok).
    keyframe_index: keyframe estimators (``flightd.vo.keyframe``) only: the frame index of the
        keyframe this frame was measured against (None for frame-to-frame estimators or when not ok).
    T_kf_curr, kf_covariance_6x6: the measured pose of the current camera in that keyframe's camera
        frame and its covariance (same conventions as ``T_prev_curr`` / ``covariance_6x6``).
    new_keyframe: the current frame is the keyframe of the frames that follow.
    """

    T_prev_curr: np.ndarray
    covariance_6x6: np.ndarray | None
    inliers: int
    ok: bool
    reason: str = ""
    debug: dict[str, float] = field(default_factory=dict, compare=False)
    keyframe_index: int | None = None
    T_kf_curr: np.ndarray | None = None
    kf_covariance_6x6: np.ndarray | None = None
    new_keyframe: bool = False


def failed_pose(reason: str, inliers: int = 0) -> RelativePose:
    """The result for a frame pair that gave no usable estimate."""
    return RelativePose(np.eye(4), None, inliers, False, reason)


@runtime_checkable
class RelativePoseEstimator(Protocol):
    """A frame-to-frame pose estimator; may keep state (cached features of ``prev``)."""

    name: str

    def reset(self) -> None:
        """Forget cached state (the next ``estimate`` call starts from scratch)."""
        ...

    def estimate(self, prev: RgbdFrame, curr: RgbdFrame, intrinsics: Intrinsics) -> RelativePose:
        """Pose of ``curr``'s camera in ``prev``'s camera frame."""
        ...
