"""Classical RGBD frame-to-frame odometry: GFTT corners + pyramidal KLT + PnP-RANSAC + LM refinement.

Pipeline for a frame pair (prev, curr), camera optical frame (x right, y down, z forward):

1. Corners of ``prev`` (Shi-Tomasi, on integer pixels where the depth is valid and locally smooth)
   are back-projected with ``prev``'s depth: X_prev = z K^-1 (u, v, 1). Integer pixels make the depth
   lookup exact (no interpolation across edges).
2. The corners are tracked into ``curr`` with pyramidal Lucas-Kanade (sub-pixel), seeded by the
   constant-velocity prediction of the last accepted motion, and kept only if tracking back from
   ``curr`` lands within ``fb_max_px`` of the start (forward-backward check).
3. ``cv2.solvePnPRansac`` on (X_prev, x_curr) gives T_curr_prev; ``cv2.solvePnPRefineLM`` refines it
   on the inliers, the inlier set is re-selected with the refined pose and refined once more.
4. Covariance: Σ_(rvec,tvec) = σ² (JᵀJ)⁻¹ with J the reprojection Jacobian on the inliers and σ² the
   residual variance, then mapped to T_prev_curr's (translation, left rotation vector) by a numerical
   Jacobian.

Per frame the work is one KLT matching (forward + backward) and one corner detection: the detection
on ``curr`` and its grey image are cached and reused when ``curr`` comes back as the next
``prev``.

Bad data (blank image, no valid depth, too few tracks, degenerate or implausible geometry) returns
``RelativePose(ok=False, reason=...)``; wrong dtypes or shapes raise ValueError.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from flightd.vo.estimator import RelativePose, failed_pose

if TYPE_CHECKING:
    from flightd.vo.dataset import Intrinsics, RgbdFrame

__all__ = ["ClassicalConfig", "ClassicalOdometry", "rotvec_from_matrix"]

F64 = NDArray[np.float64]

DEPTH_INVALID_MM = (0, 65535)  # 7-Scenes marks missing depth with either value


@dataclass(frozen=True)
class ClassicalConfig:
    max_corners: int = 800  # more corners average the KLT noise down; cost grows linearly
    corner_quality: float = 0.003  # Shi-Tomasi quality level relative to the strongest corner
    corner_min_distance_px: int = 7  # spreads corners over the image (PnP conditioning)
    corner_block_size: int = 5
    # Gaussian pre-blur: aliased high-frequency texture pulls KLT toward integer displacements
    # ("pixel locking"), which biases slow lateral motion short; 0 disables.
    # σ = 1 px halves that drift (0.56 % -> 0.28 % short on 1 m of lateral motion, flight max deviation
    # 3.4 -> 2.1 cm) for a little more frame-to-frame noise (pitch 0.0012 -> 0.0020 deg mean).
    pre_blur_sigma_px: float = 1.0
    klt_win_px: int = 15  # smaller windows straddle fewer depth edges: more accurate and 2x faster than 21
    klt_levels: int = 3  # pyramid levels above the base: tracks motions of ~ 2^3 * win / 2 px
    klt_iters: int = 30
    klt_eps_px: float = 0.01  # stop LK when the update is below this (0.003 costs 2x for no gain)
    fb_max_px: float = 0.25  # forward-backward consistency; rejects occlusions and drifting tracks
    min_depth_m: float = 0.15
    max_depth_m: float = 10.0
    depth_edge_rel: float = 0.02  # reject corners whose 3x3 depth spread exceeds this fraction of z
    ransac_reproj_px: float = 1.0
    ransac_iters: int = 150
    ransac_confidence: float = 0.999
    inlier_px: float = 0.6  # final inlier threshold after LM refinement
    min_tracks: int = 20
    min_inliers: int = 15
    min_spread_frac: float = 0.02  # inlier bounding box / image area below this -> degenerate
    max_translation_m: float = 0.5  # per frame; larger is a failure at drone speeds and 30 fps
    max_rotation_rad: float = 0.6  # per frame (34 deg)
    pixel_sigma_floor_px: float = 0.05  # covariance never claims better than this image noise
    # σ²(JᵀJ)⁻¹ treats X_prev as exact; the depth error of X_prev (mm quantisation, sensor noise)
    # adds about as much again per axis. Calibrated on rendered sequences (translation NEES ≈ 4 unscaled).
    covariance_scale: float = 4.0


def rotvec_from_matrix(R: F64) -> F64:
    """log(R) as a rotation vector; exact to ~1e-12 rad also near the identity (cv2.Rodrigues
    rounds angles below ~1e-5 rad to zero, which breaks finite differences)."""
    R = np.asarray(R, dtype=np.float64)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = float(np.linalg.norm(w))  # sin(angle)
    cos = float(np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0))
    if s < 1e-9 and cos > 0.0:
        return w  # angle ≈ sin(angle)
    if cos < -0.99:  # near pi: sin is ill-conditioned, use OpenCV's symmetric-part solution
        rv, _ = cv2.Rodrigues(R)
        return np.asarray(rv, dtype=np.float64).reshape(3)
    return np.asarray(w * (np.arctan2(s, cos) / s), dtype=np.float64)


def _matrix_from_rotvec(rv: F64) -> F64:
    R, _ = cv2.Rodrigues(np.asarray(rv, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def _pose_from_rt(rvec: F64, tvec: F64) -> F64:
    T = np.eye(4)
    T[:3, :3] = _matrix_from_rotvec(rvec)
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def _inv(T: F64) -> F64:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass
class _Keyframe:
    """What the next call needs from a frame: its pyramid, corners and their 3D points."""

    color_ref: np.ndarray  # identity key: the frame's colour array
    index: int
    gray: np.ndarray  # OpenCV 5's Python binding takes no prebuilt pyramid, so the image is kept
    corners_px: NDArray[np.float32]  # (N, 1, 2)
    points_cam_m: F64  # (N, 3) in this frame's camera frame


def _check_frame(frame: RgbdFrame, intrinsics: Intrinsics, name: str) -> None:
    color = frame.color
    depth = frame.depth_mm
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8:
        raise ValueError(f"{name}.color: expected a uint8 array, got {getattr(color, 'dtype', type(color))}")
    if color.ndim not in (2, 3) or (color.ndim == 3 and color.shape[2] != 3):
        raise ValueError(f"{name}.color: expected HxWx3 (RGB) or HxW, got shape {color.shape}")
    if not isinstance(depth, np.ndarray) or depth.dtype != np.uint16:
        raise ValueError(
            f"{name}.depth_mm: expected a uint16 array, got {getattr(depth, 'dtype', type(depth))}"
        )
    expected = (int(intrinsics.height), int(intrinsics.width))
    if depth.shape != expected or color.shape[:2] != expected:
        raise ValueError(
            f"{name}: expected color and depth of {expected[0]}x{expected[1]} (intrinsics), "
            f"got color {color.shape[:2]} and depth {depth.shape}"
        )


class ClassicalOdometry:
    """GFTT + KLT + PnP RGBD odometry (a ``RelativePoseEstimator``)."""

    name = "classical"

    def __init__(self, config: ClassicalConfig | None = None) -> None:
        self.config = config or ClassicalConfig()
        c = self.config
        self._win = (c.klt_win_px, c.klt_win_px)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.klt_iters, c.klt_eps_px)
        self._cache: _Keyframe | None = None
        self._T_curr_prev_last: F64 | None = None  # last accepted motion, for the KLT seed
        self.detections = 0  # corner detections run (tests check the cache works)

    def reset(self) -> None:
        self._cache = None
        self._T_curr_prev_last = None

    # -- per-frame work -------------------------------------------------------------------------

    def _gray(self, frame: RgbdFrame) -> np.ndarray:
        c = frame.color
        g = c if c.ndim == 2 else cv2.cvtColor(c, cv2.COLOR_RGB2GRAY)
        sigma = self.config.pre_blur_sigma_px
        return cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g

    def _keyframe(self, frame: RgbdFrame, intrinsics: Intrinsics, gray: np.ndarray | None) -> _Keyframe:
        """Detect corners on ``frame`` and back-project them with its depth."""
        c = self.config
        if gray is None:
            gray = self._gray(frame)
        depth_mm = frame.depth_mm
        valid = (depth_mm != DEPTH_INVALID_MM[0]) & (depth_mm != DEPTH_INVALID_MM[1])
        depth_m = depth_mm.astype(np.float32) * 1e-3
        valid &= (depth_m >= c.min_depth_m) & (depth_m <= c.max_depth_m)
        # Corners on depth edges get the depth of one side and the texture of both: drop them.
        zmax = cv2.dilate(np.where(valid, depth_m, 0.0).astype(np.float32), np.ones((3, 3), np.uint8))
        zmin = cv2.erode(np.where(valid, depth_m, np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
        valid &= (zmax - zmin) <= c.depth_edge_rel * depth_m
        mask = valid.astype(np.uint8) * 255
        self.detections += 1
        corners = cv2.goodFeaturesToTrack(
            gray,
            c.max_corners,
            c.corner_quality,
            c.corner_min_distance_px,
            mask=mask,
            blockSize=c.corner_block_size,
        )
        if corners is None:
            corners = np.zeros((0, 1, 2), np.float32)
        corners = np.round(corners).astype(np.float32)  # integer pixels: exact depth lookup
        u = corners[:, 0, 0].astype(np.intp)
        v = corners[:, 0, 1].astype(np.intp)
        z = depth_m[v, u].astype(np.float64)
        K = intrinsics.K
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1).astype(np.float64)
        return _Keyframe(frame.color, int(frame.index), gray, corners.astype(np.float32), pts)

    def estimate(self, prev: RgbdFrame, curr: RgbdFrame, intrinsics: Intrinsics) -> RelativePose:
        _check_frame(prev, intrinsics, "prev")
        _check_frame(curr, intrinsics, "curr")
        t0 = time.perf_counter()
        kf = self._cache
        if kf is None or kf.color_ref is not prev.color or kf.index != int(prev.index):
            kf = self._keyframe(prev, intrinsics, None)
            self._T_curr_prev_last = None  # the prior belongs to another frame pair
        curr_gray = self._gray(curr)
        try:
            result = self._solve(kf, curr_gray, intrinsics)
        except cv2.error as exc:  # OpenCV rejects degenerate inputs by raising; that is bad data here
            result = failed_pose(f"opencv error: {str(exc).strip().splitlines()[-1][:120]}")
        # Cache curr for the next call, whatever the outcome of this pair.
        self._cache = self._keyframe(curr, intrinsics, curr_gray)
        if result.ok:
            self._T_curr_prev_last = _inv(result.T_prev_curr)
        else:
            self._T_curr_prev_last = None
        result.debug["ms"] = (time.perf_counter() - t0) * 1e3
        return result

    def _track(
        self, kf: _Keyframe, curr_gray: np.ndarray, K: F64, prior: F64 | None
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        c = self.config
        p0 = kf.corners_px
        flags = 0
        p1_init = None
        if prior is not None:
            # Constant-velocity seed: x_curr ≈ π(K (R_cp X_prev + t_cp)).
            Xc = kf.points_cam_m @ prior[:3, :3].T + prior[:3, 3]
            if np.all(Xc[:, 2] > 1e-3):
                uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
                p1_init = uv.reshape(-1, 1, 2).astype(np.float32)
                flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(
            kf.gray,
            curr_gray,
            p0,
            p1_init,
            winSize=self._win,
            maxLevel=c.klt_levels,
            criteria=self._criteria,
            flags=flags,
        )
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
            curr_gray,
            kf.gray,
            p1,
            p0.copy(),
            winSize=self._win,
            maxLevel=c.klt_levels,
            criteria=self._criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        h, w = curr_gray.shape[:2]
        q = p1.reshape(-1, 2)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        good = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < c.fb_max_px) & inside
        return np.asarray(p1, dtype=np.float32), good

    def _solve(self, kf: _Keyframe, curr_gray: np.ndarray, intrinsics: Intrinsics) -> RelativePose:
        c = self.config
        n_corners = len(kf.corners_px)
        if n_corners < c.min_tracks:
            return failed_pose(f"too few corners with valid depth in prev ({n_corners} < {c.min_tracks})")
        K = np.asarray(intrinsics.K, dtype=np.float64)
        p1, good = self._track(kf, curr_gray, K, self._T_curr_prev_last)
        if self._T_curr_prev_last is not None and int(good.sum()) < c.min_tracks:
            p1, good = self._track(kf, curr_gray, K, None)  # the prior may have been wrong
        n_tracks = int(good.sum())
        if n_tracks < c.min_tracks:
            return failed_pose(f"too few KLT tracks ({n_tracks} < {c.min_tracks})", n_tracks)
        X = np.ascontiguousarray(kf.points_cam_m[good])
        x = np.ascontiguousarray(p1.reshape(-1, 2)[good].astype(np.float64))
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X,
            x,
            K,
            None,
            iterationsCount=c.ransac_iters,
            reprojectionError=c.ransac_reproj_px,
            confidence=c.ransac_confidence,
            flags=cv2.SOLVEPNP_SQPNP,
        )
        if not ok or inl is None or len(inl) < c.min_inliers:
            n = 0 if inl is None else len(inl)
            return failed_pose(f"PnP RANSAC found too few inliers ({n} < {c.min_inliers})", n)
        idx = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], x[idx], K, None, rvec, tvec)
        # Re-select inliers with the refined pose and a tighter threshold, refine again.
        proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - x, axis=1)
        sel = err < c.inlier_px
        if int(sel.sum()) < c.min_inliers:
            return failed_pose(
                f"too few inliers after refinement ({int(sel.sum())} < {c.min_inliers})", int(sel.sum())
            )
        Xi, xi = X[sel], x[sel]
        rvec, tvec = cv2.solvePnPRefineLM(Xi, xi, K, None, rvec, tvec)
        n_in = len(Xi)

        # Degenerate geometry: inliers bunched in a corner of the image constrain the pose poorly.
        span = xi.max(axis=0) - xi.min(axis=0)
        spread = float(span[0] * span[1]) / float(intrinsics.width * intrinsics.height)
        if spread < c.min_spread_frac:
            return failed_pose(f"degenerate geometry: inliers cover {spread:.3f} of the image", n_in)

        rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
        tvec = np.asarray(tvec, dtype=np.float64).reshape(3)
        T_curr_prev = _pose_from_rt(rvec, tvec)
        T_prev_curr = _inv(T_curr_prev)
        ang = float(np.linalg.norm(rvec))
        dist = float(np.linalg.norm(T_prev_curr[:3, 3]))
        if ang > c.max_rotation_rad or dist > c.max_translation_m:
            return failed_pose(
                f"implausible motion ({np.degrees(ang):.1f} deg, {dist:.3f} m per frame)", n_in
            )

        # Σ_(r,t) = σ² (JᵀJ)⁻¹ on the inliers (Gauss-Newton covariance of the LM solution).
        proj, jac = cv2.projectPoints(Xi, rvec, tvec, K, None)
        res = proj.reshape(-1) - xi.reshape(-1)
        dof = max(res.size - 6, 1)
        sigma2 = max(float(res @ res) / dof, c.pixel_sigma_floor_px**2)
        J = jac[:, :6]
        JtJ = J.T @ J
        if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e12:
            return failed_pose("degenerate geometry: reprojection Jacobian is singular", n_in)
        cov_rt = c.covariance_scale * sigma2 * np.linalg.inv(JtJ)
        cov = _cov_prev_curr(rvec.reshape(3), tvec.reshape(3), cov_rt)
        rms = float(np.sqrt(float(res @ res) / max(len(xi), 1)))
        return RelativePose(
            T_prev_curr,
            cov,
            n_in,
            True,
            "",
            debug={
                "tracks": float(n_tracks),
                "corners": float(n_corners),
                "rms_px": rms,
                "spread": spread,
            },
        )


def _params_prev_curr(rvec: F64, tvec: F64) -> tuple[F64, F64]:
    T = _inv(_pose_from_rt(rvec, tvec))
    return T[:3, 3], T[:3, :3]


def _cov_prev_curr(rvec: F64, tvec: F64, cov_rt: F64) -> F64:
    """Map the covariance of (rvec, tvec) of T_curr_prev to (t, δθ) of T_prev_curr.

    δθ is the left rotation perturbation R_prev_curr = exp([δθ]x) R̂, as ``RelativePose`` documents.
    The map is smooth and the covariance small, so a central-difference Jacobian is exact enough.
    """
    t0, R0 = _params_prev_curr(rvec, tvec)
    G = np.zeros((6, 6))
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        cols = []
        for s in (1.0, -1.0):
            t, R = _params_prev_curr(rvec + s * d[:3], tvec + s * d[3:])
            cols.append(np.concatenate([t - t0, rotvec_from_matrix(R @ R0.T)]))
        G[:, k] = (cols[0] - cols[1]) / (2 * eps)
    cov = G @ cov_rt @ G.T
    return 0.5 * (cov + cov.T)
