"""Depth for RGB detections from the ToF cloud: plane fit ("normal estimation") and full fusion.

Pure, vectorised cores (thesis 3.1.2 and A.3): no asyncio, clocks or files. The depth task feeds
`ToFFrame`s and the arm tilt at their capture time in, pushes the results into a `DepthLookup`,
and lifts each `Detections` with the result nearest its own timestamp.

Frames
- tof: ToF optical frame (x right, y down, z forward), the frame of `ToFFrame.points_m`;
- cam: RGB camera optical frame (same axes). `T_cam_tof` (4x4, flightd.perception.extrinsics) maps
  ToF points into it, p_cam = R p_tof + t; it depends on the arm tilt.
- "depth" Z is the z coordinate in cam (not the range along the ray); a pixel (u, v) lifts to
  p_cam = Z (x_n, y_n, 1), where (x_n, y_n) is its undistorted normalised coordinate.
- pixels: raw (distorted) RGB pixels at full resolution unless a name says otherwise.

Normal estimation (thesis 3.1.2, A.3.1). Fit a plane n . x + d = 0 (|n| = 1, n pointing from the
wall towards the sensor, so d > 0) to the central patch of the cloud: RANSAC over many 3-point
hypotheses at once (one (points x hypotheses) residual matrix), then least squares on the inliers,
reselecting them after each refit. The refit is ray-wise, not total least squares: the ToF's noise
lies along its rays, and with m = n / d each point obeys m . p = -1, which is linear in m with
exact ray directions (see PlaneFitter.fit_points). Moved into cam by n_c = R n_t,
d_c = d_t - n_c . t. A pixel's ray p = (x_n, y_n, 1) (Kannala-Brandt undistortion) meets the
plane where n_c . (Z p) + d_c = 0:

    Z = (n_c . t_p) / (n_c . p) = -d_c / (n_c . p)      t_p: any point of the plane (n_c . t_p = -d_c)

This is the thesis's A.3.1 result; its printed form -(n . t)/(n . p) carries a sign slip from
T_34^-1 = -(R^T t)_3 = -n . t. The ratio does not change when n flips. A ray is refused when it
meets the wall at a grazing angle (more than `max_incidence_deg` from the normal) or behind the
camera.

Full fusion (thesis A.3.2), `DepthFusion`:
1. keep every `stride`-th ToF point in both directions (auto: about `points_per_px` per output
   pixel); the cloud already holds x, y, z, so no ToF intrinsics are needed here;
2. p_cam = T_cam_tof p_tof; project through the Kannala-Brandt model of the RGB camera scaled to
   the output resolution; drop NaN, points outside [min_depth_m, max_depth_m], off-image or beyond
   the lens's field of view (the KB polynomial folds back past it);
3. bin to the nearest pixel, nearest surface wins: per pixel z_min by `np.minimum.at`; points
   within `surface_tol` behind z_min belong to the visible surface and are averaged (in inverse
   depth q = 1/Z, which is affine in normalised coordinates on a plane), hidden ones are dropped.
   Averaging, not the single nearest point, avoids the bias min() of noisy samples would add;
4. mask outliers: pixels whose depth differs from the count-weighted Gaussian mean of their
   neighbours (normalised convolution, the pixel itself left out) by more than
   max(outlier_abs_m, outlier_rel Z); checked twice, the second time against neighbourhoods
   without the first pass's outliers, so that good pixels beside a bad one survive;
5. smooth and fill small gaps without the outliers: q_s = G * (w q) / G * (w), w = points in the
   pixel (inverse-variance weights);
6. fill the remaining holes from a Gaussian pyramid of (G*(w q), G*(w)) (push-pull: a hole takes
   the value of the first coarser level that has data; cv2.inpaint is the slower alternative,
   `fill="inpaint"`). Pixels farther than `max_hole_px` from data, or outside the data's
   footprint (beyond the ToF's view) farther than `max_extrapolation_px`, stay NaN: there a fill
   would extrapolate the wall, and no depth is better than a wrong one.
The result is float32 Z in metres in the scaled RGB frame, NaN where unknown; lookups take
full-resolution pixels and interpolate bilinearly over the valid neighbours.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.msgs import Detection2D, Detections, Detections3D, TargetPoint, ToFFrame, WallPlane
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.extrinsics import RigExtrinsics, transform_plane
from flightd.schema import ConfigError, param, section

FloatArray = NDArray[np.float64]
F32Array = NDArray[np.float32]
BoolArray = NDArray[np.bool_]

THESIS_OUTPUT_PX = (59, 45)  # the thesis's artificial depth image (width, height)
FOV_MARGIN = 1.02  # projected points may lie this much (in tan of the ray angle) beyond the image border
FILL_EPS = 1e-3  # smoothed point weight below which a pixel counts as having no data near it


# --- config ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneFitConfig:
    """Normal estimation: a plane through the centre of the ToF cloud."""

    patch_fraction: float = param(
        0.4, "", 0.05, 1.0, "central patch (fraction of ToF width and height) the plane is fitted to"
    )
    stride: int = param(4, "px", 1, 32, "every stride-th ToF pixel of the patch is used (speed)")
    hypotheses: int = param(
        128, "", 8, 2048, "RANSAC 3-point hypotheses per frame (128 finds a plane among ~35 % inliers)"
    )
    inlier_abs_m: float = param(
        0.01, "m", 0.0005, 0.5, "inlier distance floor (ToF noise at short range)", tunable=True
    )
    inlier_rel: float = param(
        0.03, "", 0.0, 0.5, "inlier distance per metre of range (3 sigma of a 1 % ToF)", tunable=True
    )
    score_points: int = param(
        512, "", 16, 100000, "RANSAC scores hypotheses on about this many evenly spread points (speed)"
    )
    refine_iterations: int = param(
        2, "", 1, 10, "least-squares refits on all points, each reselecting inliers"
    )
    min_points: int = param(30, "", 3, 100000, "fewer valid points than this: no plane")
    min_inlier_ratio: float = param(
        0.5, "", 0.0, 1.0, "fewer inliers than this fraction: no plane", tunable=True
    )
    max_incidence_deg: float = param(
        80.0,
        "deg",
        1.0,
        89.9,
        "rays meeting the wall farther than this from its normal get no depth",
        tunable=True,
    )
    min_depth_m: float = param(0.1, "m", 0.0, 100.0, "nearest usable depth (ToF minimum range)", tunable=True)
    max_depth_m: float = param(
        10.0, "m", 0.1, 100.0, "farthest usable depth (ToF maximum range)", tunable=True
    )
    seed: int = param(0, "", 0, 2**31 - 1, "RANSAC sampling seed (fixed: replays are identical)")

    def validate(self) -> None:
        if self.max_depth_m <= self.min_depth_m:
            raise ConfigError(
                f"max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})"
            )


@dataclass(frozen=True)
class FusionConfig:
    """Full fusion: the ToF cloud reprojected into an artificial RGB-frame depth image."""

    width_px: int = param(160, "px", 8, 1440, "depth image width (RGB image scaled; thesis: 59)")
    height_px: int = param(120, "px", 6, 1080, "depth image height (thesis: 45)")
    stride: int = param(0, "px", 0, 32, "keep every stride-th ToF point per axis; 0 = from points_per_px")
    points_per_px: float = param(
        4.0, "", 0.5, 64.0, "auto stride aims at this many ToF points per output pixel (noise averaging)"
    )
    min_depth_m: float = param(
        0.1, "m", 0.0, 100.0, "points nearer than this are dropped (ToF min range)", tunable=True
    )
    max_depth_m: float = param(
        10.0, "m", 0.1, 100.0, "points farther than this are dropped (ToF max range)", tunable=True
    )
    surface_tol_rel: float = param(
        0.05,
        "",
        0.0,
        1.0,
        "points this fraction of Z behind a pixel's nearest point are hidden surface",
        tunable=True,
    )
    surface_tol_abs_m: float = param(0.02, "m", 0.0, 1.0, "... plus this much (noise floor)", tunable=True)
    smooth_sigma_px: float = param(
        1.5,
        "px",
        0.3,
        10.0,
        "Gaussian smoothing / gap-filling sigma in output pixels (noise averaging)",
        tunable=True,
    )
    outlier_rel: float = param(
        0.04,
        "",
        0.001,
        1.0,
        "pixels farther than this fraction of Z from the smoothed image are masked",
        tunable=True,
    )
    outlier_abs_m: float = param(0.02, "m", 0.0, 1.0, "... or farther than this (noise floor)", tunable=True)
    max_hole_px: float = param(
        100.0, "px", 0.0, 2000.0, "full-res RGB pixels farther than this from ToF data stay NaN", tunable=True
    )
    max_extrapolation_px: float = param(
        12.0,
        "px",
        0.0,
        2000.0,
        "... and, outside the ToF's footprint, farther than this (no extrapolation)",
        tunable=True,
    )
    fill: str = param(
        "pyramid",
        doc="hole filling: pyramid (push-pull) or cv2 inpaint (slow)",
        choices=("pyramid", "inpaint"),
    )
    min_coverage: float = param(
        0.1,
        "",
        0.0,
        1.0,
        "results with depth on less than this fraction of the image are invalid",
        tunable=True,
    )

    def validate(self) -> None:
        if self.max_depth_m <= self.min_depth_m:
            raise ConfigError(
                f"max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})"
            )


@dataclass(frozen=True)
class DepthLookupConfig:
    """History of depth results, looked up at a detection's own timestamp."""

    capacity: int = param(8, "", 1, 256, "results kept (0.8 s of ToF at 10 Hz)")
    tolerance_s: float = param(
        0.1, "s", 0.0, 2.0, "a detection further than this from every kept ToF time gets no depth"
    )


@dataclass(frozen=True)
class DepthConfig:
    """Depth for detections: which source, and the parameters of each."""

    method: str = param("fusion", doc="depth source for detections", choices=("fusion", "plane"))
    plane: PlaneFitConfig = section(PlaneFitConfig, "normal estimation (thesis 3.1.2)")
    fusion: FusionConfig = section(FusionConfig, "full sensor fusion (thesis A.3.2)")
    lookup: DepthLookupConfig = section(DepthLookupConfig, "time-matched lookup")


# --- cameras and helpers -----------------------------------------------------------------------------


def resized_camera(camera: KannalaBrandtCamera, width_px: int, height_px: int) -> KannalaBrandtCamera:
    """The same lens at another resolution, scaled per axis (59x45 is not one factor of 1440x1080).

    A pixel centre u maps to (u + 0.5) s - 0.5, as in KannalaBrandtCamera.scaled().
    """
    sx, sy = width_px / camera.width, height_px / camera.height
    return KannalaBrandtCamera(
        width_px,
        height_px,
        camera.fx * sx,
        camera.fy * sy,
        (camera.cx + 0.5) * sx - 0.5,
        (camera.cy + 0.5) * sy - 0.5,
        camera.k,
    )


def _f32(a: ArrayLike) -> F32Array:
    return np.asarray(a, dtype=np.float32)


def _as_uv(u_px: ArrayLike, v_px: ArrayLike | None) -> FloatArray:
    if v_px is None:
        return np.asarray(u_px, dtype=np.float64).reshape(-1, 2)
    return np.stack(
        [np.asarray(u_px, dtype=np.float64).ravel(), np.asarray(v_px, dtype=np.float64).ravel()], axis=1
    )


def _target_points(
    items: Sequence[Detection2D], p_cam_m: FloatArray, valid: BoolArray
) -> tuple[TargetPoint, ...]:
    # One message per detection (a handful per frame): the per-item loop builds messages only.
    return tuple(
        TargetPoint(
            p_cam_m=(float(p[0]), float(p[1]), float(p[2])) if ok else (math.nan, math.nan, math.nan),
            valid=bool(ok),
            u_px=det.u_px,
            v_px=det.v_px,
            confidence=det.confidence,
        )
        for det, p, ok in zip(items, p_cam_m, valid, strict=True)
    )


class DepthSource(Protocol):
    """A depth result that can lift pixels: `FusedDepth` or `PlaneDepth`."""

    @property
    def t_s(self) -> float: ...

    def lift_px(self, uv_px: ArrayLike) -> tuple[FloatArray, BoolArray]: ...


def lift_detections(source: DepthSource | None, detections: Detections) -> Detections3D:
    """Detections lifted with `source`; every point is invalid when there is no source."""
    items = detections.items
    if source is None or not items:
        n = len(items)
        p = np.full((n, 3), np.nan)
        return Detections3D(detections.t_s, detections.frame_id, _target_points(items, p, np.zeros(n, bool)))
    uv = np.array([(d.u_px, d.v_px) for d in items], dtype=np.float64)
    p, ok = source.lift_px(uv)
    return Detections3D(detections.t_s, detections.frame_id, _target_points(items, p, ok))


# --- normal estimation (plane fit) ---------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class PlaneFit:
    """A plane n . x + d = 0 in the ToF frame; n points from the wall towards the sensor (d > 0)."""

    n_tof: FloatArray
    d_m: float
    centroid_tof_m: FloatArray
    inlier_ratio: float
    n_points: int
    n_inliers: int
    rms_m: float
    valid: bool
    reason: str = ""


def _invalid_fit(n_points: int, reason: str) -> PlaneFit:
    nan3 = np.full(3, np.nan)
    return PlaneFit(nan3, math.nan, nan3, 0.0, n_points, 0, math.nan, False, reason)


class PlaneFitter:
    """RANSAC + ray-wise least-squares plane through the central patch of a structured ToF cloud."""

    def __init__(self, config: PlaneFitConfig | None = None) -> None:
        self.config = c = config or PlaneFitConfig()
        c.validate()
        # Hypotheses are fixed fractions of the point count, drawn once: deterministic, and no
        # random-number generation per frame. Triples with repeated points are degenerate and skipped.
        self._u_hyp = np.random.default_rng(c.seed).random((c.hypotheses, 3))

    def patch(self, points_m: ArrayLike) -> FloatArray:
        """Valid points (N, 3) of the central patch, every `stride`-th pixel, as float64."""
        pts = np.asarray(points_m)
        if pts.ndim != 3 or pts.shape[-1] != 3 or pts.shape[0] == 0 or pts.shape[1] == 0:
            return np.empty((0, 3))
        h, w = pts.shape[:2]
        f, s = self.config.patch_fraction, self.config.stride
        ph, pw = max(1, round(h * f)), max(1, round(w * f))
        r0, c0 = (h - ph) // 2, (w - pw) // 2
        p = pts[r0 : r0 + ph : s, c0 : c0 + pw : s].reshape(-1, 3).astype(np.float64)
        z = p[:, 2]
        keep = np.isfinite(p).all(axis=1) & (z >= self.config.min_depth_m) & (z <= self.config.max_depth_m)
        return p[keep]

    def fit(self, points_m: ArrayLike) -> PlaneFit:
        """Plane through the central patch of `points_m` (H, W, 3); invalid (never raises) on bad data."""
        return self.fit_points(self.patch(points_m))

    def fit_points(self, p: FloatArray) -> PlaneFit:
        """Plane through unstructured points (N, 3) in the ToF frame."""
        c = self.config
        m = len(p)
        need = max(3, c.min_points)
        if m < need:
            return _invalid_fit(m, f"{m} valid points, need {need}")
        # Inlier distance grows with range: ToF noise is proportional to distance.
        thr_m = np.maximum(c.inlier_abs_m, c.inlier_rel * np.linalg.norm(p, axis=1))
        best_h = self._ransac(p, thr_m)
        if best_h is None:
            return _invalid_fit(m, "all RANSAC samples degenerate")
        n_b, d_b = best_h
        inliers = np.abs(p @ n_b + d_b) < thr_m
        for _ in range(c.refine_iterations):
            if inliers.sum() < 3:
                break
            q = p[inliers]
            # The ToF measures range along exact rays: p = rho r with rho noisy. With m = n / d the
            # plane is m . p = -1, so 1/rho = -m . r is linear in m with exact regressors r. Its
            # inverse-variance weights (rho^2, noise proportional to range) turn the weighted
            # regression into plain least squares of m . p = -1 over the points (normal equations,
            # 3x3). Total least squares (SVD of the centred points) would be biased here: its
            # noise is along the rays, not isotropic, and tilts the fitted normal by ~0.3 deg.
            m_vec = np.linalg.solve(q.T @ q, -q.sum(axis=0))
            inv_d = float(np.linalg.norm(m_vec))
            if not math.isfinite(inv_d) or inv_d < 1e-9:
                break
            n_b, d_b = m_vec / inv_d, 1.0 / inv_d
            inliers = np.abs(p @ n_b + d_b) < thr_m
        centroid = p[inliers].mean(axis=0) if inliers.any() else p.mean(axis=0)
        if d_b < 0.0:  # orient towards the sensor (origin of the ToF frame): n . 0 + d > 0
            n_b, d_b = -n_b, -d_b
        n_in = int(inliers.sum())
        ratio = n_in / m
        res = p[inliers] @ n_b + d_b
        rms = float(np.sqrt(np.mean(res * res))) if n_in else math.nan
        if not (np.isfinite(n_b).all() and math.isfinite(d_b)):
            return _invalid_fit(m, "non-finite plane")
        valid = ratio >= c.min_inlier_ratio and n_in >= need
        reason = "" if valid else f"inlier ratio {ratio:.2f} < {c.min_inlier_ratio:.2f}"
        return PlaneFit(n_b, d_b, centroid, ratio, m, n_in, rms, valid, reason)

    def _ransac(self, p: FloatArray, thr_m: FloatArray) -> tuple[FloatArray, float] | None:
        """Best of all 3-point hypotheses at once, scored on an evenly spread subset of the points."""
        m = len(p)
        step = max(1, m // self.config.score_points)
        ps, thr_s = p[::step], thr_m[::step]
        ms = len(ps)
        idx = np.minimum((self._u_hyp * ms).astype(np.intp), ms - 1)
        p0, p1, p2 = ps[idx[:, 0]], ps[idx[:, 1]], ps[idx[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-9
        if not ok.any():
            return None
        n = n[ok] / norm[ok, None]
        d = -np.einsum("ij,ij->i", n, p0[ok])
        # |[p, 1] . [n, d]| / thr for every (point, hypothesis) in one float32 matmul: rows are
        # pre-divided by their threshold, so inliers are the entries below 1.
        a = (np.concatenate([ps, np.ones((ms, 1))], axis=1) / thr_s[:, None]).astype(np.float32)
        r = a @ np.concatenate([n, d[:, None]], axis=1).T.astype(np.float32)
        np.abs(r, out=r)
        best = int(np.argmax(np.count_nonzero(r < 1.0, axis=0)))
        return n[best], float(d[best])


def plane_to_camera(fit: PlaneFit, T_cam_tof: ArrayLike, t_s: float) -> WallPlane:
    """The fitted ToF-frame plane in the RGB camera frame (n_c = R n_t, d_c = d_t - n_c . t)."""
    if not fit.valid:
        return WallPlane(t_s, (math.nan, math.nan, math.nan), math.nan, fit.inlier_ratio, False)
    n_c, d_c = transform_plane(fit.n_tof, fit.d_m, T_cam_tof)
    # d_c <= 0: the camera is not on the side of the wall the ToF sees; nothing it sees lies on it.
    valid = bool(np.isfinite(n_c).all() and math.isfinite(d_c) and d_c > 0.0)
    return WallPlane(t_s, (float(n_c[0]), float(n_c[1]), float(n_c[2])), d_c, fit.inlier_ratio, valid)


def lift_on_plane(
    plane: WallPlane,
    camera: KannalaBrandtCamera,
    uv_px: ArrayLike,
    *,
    max_incidence_deg: float = 80.0,
    max_depth_m: float = math.inf,
) -> tuple[FloatArray, BoolArray]:
    """Pixels (N, 2) -> points on the wall (N, 3) in the camera frame and a validity mask.

    Rays come from Kannala-Brandt undistortion; Z = -d / (n . p) with p = (x_n, y_n, 1) (A.3.1),
    evaluated with unit rays r as range = -d / (n . r), p_cam = range r (no division by a ray's z,
    which nears 0 at the edge of a wide lens). Invalid: plane invalid, grazing ray (-n . r < cos(max_incidence)), wall behind the
    camera, or Z beyond `max_depth_m`.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    n_pts = len(uv)
    if not plane.valid or n_pts == 0:
        return np.full((n_pts, 3), np.nan), np.zeros(n_pts, dtype=bool)
    n = np.asarray(plane.n_cam, dtype=np.float64)
    rays = camera.unproject(uv)
    cos_inc = -(rays @ n)  # n points at the camera, a ray that meets the wall points against it
    ok = np.isfinite(cos_inc) & (cos_inc >= math.cos(math.radians(max_incidence_deg)))
    range_m = np.where(ok, plane.d_m / np.where(ok, cos_inc, 1.0), np.nan)
    p = range_m[:, None] * rays
    ok &= (p[:, 2] > 0.0) & (p[:, 2] <= max_depth_m)
    p[~ok] = np.nan
    return p, ok


@dataclass(frozen=True, slots=True, eq=False)
class PlaneDepth:
    """A wall plane with the camera that lifts pixels onto it; a `DepthSource`."""

    plane: WallPlane
    fit: PlaneFit
    camera: KannalaBrandtCamera
    max_incidence_deg: float = 80.0
    max_depth_m: float = math.inf

    @property
    def t_s(self) -> float:
        return self.plane.t_s

    @property
    def valid(self) -> bool:
        return self.plane.valid

    def lift_px(self, uv_px: ArrayLike) -> tuple[FloatArray, BoolArray]:
        return lift_on_plane(
            self.plane,
            self.camera,
            uv_px,
            max_incidence_deg=self.max_incidence_deg,
            max_depth_m=self.max_depth_m,
        )

    def depth_at(self, u_px: ArrayLike, v_px: ArrayLike | None = None) -> tuple[FloatArray, BoolArray]:
        p, ok = self.lift_px(_as_uv(u_px, v_px))
        return p[:, 2], ok

    def lift(self, items: Sequence[Detection2D]) -> tuple[TargetPoint, ...]:
        uv = np.array([(d.u_px, d.v_px) for d in items], dtype=np.float64).reshape(-1, 2)
        p, ok = self.lift_px(uv)
        return _target_points(items, p, ok)


class NormalEstimation:
    """Plane fit in the ToF frame, moved into the RGB frame at the arm tilt of the capture."""

    def __init__(
        self,
        config: PlaneFitConfig | None,
        camera: KannalaBrandtCamera,
        extrinsics: RigExtrinsics | None = None,
    ) -> None:
        self.config = config or PlaneFitConfig()
        self.fitter = PlaneFitter(self.config)
        self.camera = camera
        self.extrinsics = extrinsics or RigExtrinsics()

    def estimate(self, tof: ToFFrame, arm_angle_rad: float) -> PlaneDepth:
        if not math.isfinite(arm_angle_rad):
            return self._wrap(_invalid_fit(0, "arm angle unknown"), np.eye(4), tof.t_s)
        return self.estimate_points(tof.points_m, self.extrinsics.T_cam_tof(arm_angle_rad), tof.t_s)

    def estimate_points(self, points_m: ArrayLike, T_cam_tof: ArrayLike, t_s: float) -> PlaneDepth:
        return self._wrap(self.fitter.fit(points_m), T_cam_tof, t_s)

    def _wrap(self, fit: PlaneFit, T_cam_tof: ArrayLike, t_s: float) -> PlaneDepth:
        return PlaneDepth(
            plane_to_camera(fit, T_cam_tof, t_s),
            fit,
            self.camera,
            self.config.max_incidence_deg,
            self.config.max_depth_m,
        )


# --- full fusion -------------------------------------------------------------------------------------


def bilinear_nan(
    img: F32Array, x: FloatArray, y: FloatArray, min_weight: float = 0.5
) -> tuple[FloatArray, BoolArray]:
    """Bilinear sample of `img` at pixel coordinates (x, y) using only its finite neighbours.

    The weights of NaN neighbours are dropped and the rest renormalised; a sample needs at least
    `min_weight` of the bilinear support to be valid. Outside [-0.5, size - 0.5] it is invalid.
    """
    h, w = img.shape
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    xc = np.clip(np.where(inside, x, 0.0), 0.0, w - 1.0)
    yc = np.clip(np.where(inside, y, 0.0), 0.0, h - 1.0)
    x0 = np.minimum(np.floor(xc).astype(np.intp), max(w - 2, 0))
    y0 = np.minimum(np.floor(yc).astype(np.intp), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = xc - x0, yc - y0
    acc = np.zeros(len(x))
    wsum = np.zeros(len(x))
    for yi, xi, wi in (
        (y0, x0, (1 - fx) * (1 - fy)),
        (y0, x1, fx * (1 - fy)),
        (y1, x0, (1 - fx) * fy),
        (y1, x1, fx * fy),
    ):
        v = img[yi, xi].astype(np.float64)
        good = np.isfinite(v)
        acc += np.where(good, v, 0.0) * np.where(good, wi, 0.0)
        wsum += np.where(good, wi, 0.0)
    ok = inside & (wsum >= min_weight - 1e-12)
    return np.where(ok, acc / np.where(ok, wsum, 1.0), np.nan), ok


@dataclass(frozen=True, slots=True, eq=False)
class FusedDepth:
    """An artificial depth image in the (scaled) RGB camera frame; a `DepthSource`.

    `depth_m` is (height, width) float32 Z in metres, NaN where unknown. `camera` is the scaled
    model the image lives in, `camera_full` the RGB camera whose pixels the lookups take.
    """

    t_s: float
    arm_angle_rad: float
    depth_m: F32Array
    camera: KannalaBrandtCamera
    camera_full: KannalaBrandtCamera
    valid: bool
    coverage: float  # fraction of output pixels with depth
    coverage_raw: float  # ... with at least one ToF point before filling
    n_points: int  # ToF points binned into the image
    n_outliers: int  # pixels masked as outliers
    stride: int
    reason: str = ""
    min_depth_m: float = 0.0

    def to_output_px(self, uv_px: FloatArray) -> FloatArray:
        """Full-resolution pixels -> pixel coordinates of the depth image."""
        sx = self.camera.width / self.camera_full.width
        sy = self.camera.height / self.camera_full.height
        return np.stack([(uv_px[:, 0] + 0.5) * sx - 0.5, (uv_px[:, 1] + 0.5) * sy - 0.5], axis=1)

    def depth_at(self, u_px: ArrayLike, v_px: ArrayLike | None = None) -> tuple[FloatArray, BoolArray]:
        """Z (N,) at full-resolution RGB pixels (bilinear over valid neighbours) and validity."""
        uv = _as_uv(u_px, v_px)
        if not self.valid or len(uv) == 0:
            return np.full(len(uv), np.nan), np.zeros(len(uv), dtype=bool)
        q = self.to_output_px(uv)
        z, ok = bilinear_nan(self.depth_m, q[:, 0], q[:, 1])
        ok &= z > self.min_depth_m
        return np.where(ok, z, np.nan), ok

    def lift_px(self, uv_px: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Full-resolution pixels (N, 2) -> p_cam_m (N, 3) = Z (x_n, y_n, 1) and validity."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        z, ok = self.depth_at(uv)
        xy_n = self.camera_full.undistort_normalized(uv)
        p = np.concatenate([xy_n, np.ones((len(uv), 1))], axis=1) * z[:, None]
        return p, ok

    def lift(self, items: Sequence[Detection2D]) -> tuple[TargetPoint, ...]:
        uv = np.array([(d.u_px, d.v_px) for d in items], dtype=np.float64).reshape(-1, 2)
        p, ok = self.lift_px(uv)
        return _target_points(items, p, ok)


@dataclass(slots=True)
class _Plan:
    """What depends only on the ToF image size: stride, subsampling route, excluded points."""

    stride: int
    sub_hw: tuple[int, int]
    exact_resize: bool  # cv2.resize(INTER_NEAREST) picks exactly every stride-th pixel (and is 3x faster)
    excluded: NDArray[np.intp] | None  # flat indices of the kept points that `tof_exclude` masks


class DepthFusion:
    """Full ToF -> RGB fusion (thesis A.3.2), configured once; `fuse` is pure apart from caches.

    `camera` is the full-resolution RGB camera; the depth image lives in it scaled to
    (config.width_px, config.height_px). `tof_exclude` (H, W) bool marks ToF pixels never to use
    (a rotor arm in view, as in the thesis's early mounting). Caches depend only on the ToF image
    size; one instance per task.
    """

    def __init__(
        self,
        config: FusionConfig | None,
        camera: KannalaBrandtCamera,
        extrinsics: RigExtrinsics | None = None,
        *,
        tof_exclude: ArrayLike | None = None,
    ) -> None:
        self.config = c = config or FusionConfig()
        c.validate()
        self._tof_exclude = None if tof_exclude is None else np.asarray(tof_exclude, dtype=bool)
        if self._tof_exclude is not None and self._tof_exclude.ndim != 2:
            raise ValueError(f"tof_exclude must be an (H, W) mask, is {self._tof_exclude.shape}")
        self.camera_full = camera
        self.camera = resized_camera(camera, c.width_px, c.height_px)
        self.extrinsics = extrinsics or RigExtrinsics()
        cam = self.camera
        self._hw = (cam.height, cam.width)
        self._n_px = cam.height * cam.width
        # Field of view: the largest tan(ray angle) of any border pixel. Points beyond it are dropped
        # before the KB polynomial, which may fold them back into the image.
        u = np.arange(cam.width, dtype=np.float64)
        v = np.arange(cam.height, dtype=np.float64)
        border = np.concatenate(
            [
                np.stack([u, np.full_like(u, -0.5)], 1),
                np.stack([u, np.full_like(u, cam.height - 0.5)], 1),
                np.stack([np.full_like(v, -0.5), v], 1),
                np.stack([np.full_like(v, cam.width - 0.5), v], 1),
            ]
        )
        xy = cam.undistort_normalized(border)
        self._r2_max = float(np.max(np.sum(xy * xy, axis=1)) * FOV_MARGIN**2)
        self._k = tuple(np.float32(k) for k in cam.k)
        self._sigma = c.smooth_sigma_px
        self._ksize = 2 * math.ceil(3.0 * c.smooth_sigma_px) + 1
        g = cv2.getGaussianKernel(self._ksize, c.smooth_sigma_px, cv2.CV_32F)
        self._g0 = np.float32(g[self._ksize // 2, 0] ** 2)  # centre weight of the 2D kernel
        self._max_hole_out_px = c.max_hole_px * cam.width / camera.width
        self._max_extrap_out_px = c.max_extrapolation_px * cam.width / camera.width
        self._grid_y, self._grid_x = np.mgrid[0 : cam.height, 0 : cam.width]
        # Level l of the pyramid reaches about 3 sigma 2^l output pixels: enough levels to bridge
        # the largest hole that is filled at all.
        reach = max(self._max_hole_out_px / (3.0 * c.smooth_sigma_px), 1.0)
        self._max_levels = math.ceil(math.log2(reach)) + 1
        self._plans: dict[tuple[int, int], _Plan] = {}

    # -- per ToF size -------------------------------------------------------------------------------

    def stride_for(self, tof_hw: tuple[int, int]) -> int:
        return self._plan(tof_hw).stride

    def _plan(self, tof_hw: tuple[int, int]) -> _Plan:
        plan = self._plans.get(tof_hw)
        if plan is None:
            h, w = tof_hw
            s = self.config.stride
            if s == 0:
                s = max(1, int(math.sqrt(h * w / (self._n_px * self.config.points_per_px))))
            sub_hw = (-(-h // s), -(-w // s))
            excluded = None
            if self._tof_exclude is not None:
                if self._tof_exclude.shape != tof_hw:
                    raise ValueError(f"tof_exclude is {self._tof_exclude.shape}, the ToF cloud {tof_hw}")
                excluded = np.flatnonzero(self._tof_exclude[::s, ::s])
            plan = _Plan(s, sub_hw, h % s == 0 and w % s == 0, excluded)
            self._plans[tof_hw] = plan
        return plan

    # -- entry points ------------------------------------------------------------------------------

    def fuse(self, tof: ToFFrame, arm_angle_rad: float) -> FusedDepth:
        """Fuse one ToF frame taken at arm tilt `arm_angle_rad`; invalid (never raises) on bad data."""
        if not math.isfinite(arm_angle_rad):
            return self._invalid(tof.t_s, arm_angle_rad, 0, "arm angle unknown")
        return self.fuse_points(
            tof.points_m, self.extrinsics.T_cam_tof(arm_angle_rad), tof.t_s, arm_angle_rad
        )

    def fuse_points(
        self, points_m: ArrayLike, T_cam_tof: ArrayLike, t_s: float, arm_angle_rad: float = math.nan
    ) -> FusedDepth:
        """Fuse a structured cloud (H, W, 3) in the ToF frame given T_cam_tof (4x4)."""
        pts = np.asarray(points_m)
        T = np.asarray(T_cam_tof, dtype=np.float64)
        if pts.ndim != 3 or pts.shape[-1] != 3 or pts.shape[0] == 0 or pts.shape[1] == 0:
            return self._invalid(t_s, arm_angle_rad, 0, f"cloud shape {pts.shape} is not (H, W, 3)")
        if T.shape != (4, 4) or not np.isfinite(T).all():
            return self._invalid(t_s, arm_angle_rad, 0, "T_cam_tof is not a finite 4x4 transform")
        try:
            plan = self._plan(pts.shape[:2])
        except ValueError as e:  # a cloud of another size than the exclusion mask: no result, no raise
            return self._invalid(t_s, arm_angle_rad, 0, str(e))
        idx, z = self._bin_points(self._subsample(pts, plan), T)
        if len(idx) == 0:
            return self._invalid(t_s, arm_angle_rad, plan.stride, "no ToF point lands in the image")
        depth, cov_raw, n_out = self._image(idx, z)
        coverage = float(np.count_nonzero(np.isfinite(depth))) / self._n_px
        c = self.config
        valid = coverage >= c.min_coverage and coverage > 0.0
        return FusedDepth(
            t_s,
            arm_angle_rad,
            depth,
            self.camera,
            self.camera_full,
            valid,
            coverage,
            cov_raw,
            len(idx),
            n_out,
            plan.stride,
            "" if valid else f"coverage {coverage:.2f} < {c.min_coverage:.2f}",
            c.min_depth_m,
        )

    # -- stages --------------------------------------------------------------------------------------

    def _invalid(self, t_s: float, angle: float, stride: int, reason: str) -> FusedDepth:
        nan_img = np.full(self._hw, np.nan, dtype=np.float32)
        return FusedDepth(
            t_s, angle, nan_img, self.camera, self.camera_full, False, 0.0, 0.0, 0, 0, stride, reason
        )

    @staticmethod
    def _subsample(pts: NDArray[np.generic], plan: _Plan) -> F32Array:
        s = plan.stride
        if s == 1:
            sub = pts
        elif plan.exact_resize and pts.flags.c_contiguous and pts.dtype in (np.float32, np.float64):
            src = cast(NDArray[np.floating[Any]], pts)
            sub = cv2.resize(src, (plan.sub_hw[1], plan.sub_hw[0]), interpolation=cv2.INTER_NEAREST)
        else:
            sub = pts[::s, ::s]
        out = np.ascontiguousarray(sub, dtype=np.float32).reshape(-1, 1, 3)
        if plan.excluded is not None and len(plan.excluded):
            if np.shares_memory(out, pts):  # never write into the caller's frame
                out = out.copy()
            out[plan.excluded] = np.nan
        return out

    def _bin_points(self, p_tof: F32Array, T_cam_tof: FloatArray) -> tuple[NDArray[np.intp], F32Array]:
        """ToF points (N, 1, 3) -> flat output-pixel index and Z of each point that lands in the image.

        Every array op here runs over all points (NaN ones included, they fail the final test) and
        the survivors are gathered once at the end: one gather is cheaper than compacting early.
        """
        c, cam = self.config, self.camera
        q = cv2.transform(p_tof, T_cam_tof[:3, :].astype(np.float32))
        x, y, z = np.ascontiguousarray(q.reshape(-1, 3).T)  # rows: contiguous ops are 2x faster
        with np.errstate(divide="ignore", invalid="ignore"):
            # Kannala-Brandt projection (flightd.perception.camera) in float32
            iz = np.float32(1.0) / z
            a = x * iz
            b = y * iz
            r2 = a * a + b * b
            r = np.sqrt(r2)
            th = np.arctan(r)
            t2 = th * th
            k1, k2, k3, k4 = self._k
            th_d = th * (np.float32(1.0) + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            scale = th_d / np.maximum(r, np.float32(1e-9))  # -> 1 on the axis, where th_d / r -> 1
            # +0.5: truncating a coordinate >= 0 then rounds to the nearest pixel centre
            u = a * (scale * np.float32(cam.fx)) + np.float32(cam.cx + 0.5)
            v = b * (scale * np.float32(cam.fy)) + np.float32(cam.cy + 0.5)
            w, h = cam.width, cam.height
            inside = (u >= 0.0) & (u < w) & (v >= 0.0) & (v < h)
            inside &= (r2 <= self._r2_max) & (z >= c.min_depth_m) & (z <= c.max_depth_m)
        sel = np.flatnonzero(inside)
        idx = v[sel].astype(np.intp) * w + u[sel].astype(np.intp)
        return idx, z[sel]

    def _image(self, idx: NDArray[np.intp], z: F32Array) -> tuple[F32Array, float, int]:
        c = self.config
        n_px = self._n_px
        # nearest surface wins: only points close behind the pixel's nearest one are averaged
        z_min = np.full(n_px, np.inf, dtype=np.float32)
        np.minimum.at(z_min, idx, z)
        front = z <= z_min[idx] * np.float32(1.0 + c.surface_tol_rel) + np.float32(c.surface_tol_abs_m)
        if not front.all():  # a wall hides nothing: skip the gather then
            keep = np.flatnonzero(front)
            idx, z = idx[keep], z[keep]
        w = np.bincount(idx, minlength=n_px).astype(np.float32).reshape(self._hw)
        q_sum = _f32(np.bincount(idx, weights=np.float32(1.0) / z, minlength=n_px)).reshape(self._hw)
        has = w > 0
        cov_raw = float(np.count_nonzero(has)) / n_px
        z_raw = _f32(w / np.where(has, q_sum, np.float32(1.0)))  # harmonic mean of the pixel's points
        # Outliers: pixels far from the smoothed depth of their neighbours (the pixel itself left
        # out, so a lone wrong pixel cannot vouch for itself; one with no neighbour at all cannot
        # be checked and goes too). Pass 1 flags against all data, pass 2 re-checks every pixel
        # against the neighbourhood without the flagged ones, so good pixels next to a bad one
        # are kept; the image is then smoothed without the outliers.
        num2, den2, out = self._outliers(q_sum, w, z_raw, has)
        if out.any():
            num_c, den_c, out2 = self._outliers(
                np.where(out, np.float32(0.0), q_sum), np.where(out, np.float32(0.0), w), z_raw, has
            )
            if np.array_equal(out2, out):
                num2, den2 = num_c, den_c
            else:
                num2 = self._blur(np.where(out2, np.float32(0.0), q_sum))
                den2 = self._blur(np.where(out2, np.float32(0.0), w))
            out = out2
            has = has & ~out
        n_out = int(np.count_nonzero(out))
        far = None
        if not has.all():
            # Unknown stays unknown: pixels farther than max_hole from data, and pixels outside
            # the data's footprint (beyond the ToF's field of view) farther than max_extrapolation,
            # where a fill would extrapolate the wall rather than interpolate it.
            dist = cv2.distanceTransform((~has).view(np.uint8), cv2.DIST_L2, 3)
            far = (dist > self._max_hole_out_px) | ((dist > self._max_extrap_out_px) & ~self._footprint(has))
        gap = den2 <= FILL_EPS
        if far is not None:
            gap &= ~far
        with np.errstate(divide="ignore", invalid="ignore"):
            if gap.any():
                fill = self._fill_inpaint if c.fill == "inpaint" else self._fill_pyramid
                depth = np.float32(1.0) / fill(num2, den2)
            else:
                depth = den2 / num2
        if far is not None:
            depth[far] = np.nan
        depth[~((depth >= c.min_depth_m) & (depth <= c.max_depth_m))] = np.nan
        return depth, cov_raw, n_out

    def _footprint(self, has: BoolArray) -> BoolArray:
        """Pixels between the first and last data pixel of both their row and their column.

        An orthogonally convex hull of the data, from a few vectorised argmax calls: holes inside
        it are interior (interpolated), everything outside lies beyond the ToF's view.
        """
        h, w = self._hw
        row_any, col_any = np.asarray(has.any(axis=1)), np.asarray(has.any(axis=0))
        c0 = np.argmax(has, axis=1)
        c1 = w - 1 - np.argmax(has[:, ::-1], axis=1)
        r0 = np.argmax(has, axis=0)
        r1 = h - 1 - np.argmax(has[::-1, :], axis=0)
        xs, ys = self._grid_x, self._grid_y
        in_row = (xs >= c0[:, None]) & (xs <= c1[:, None]) & row_any[:, None]
        in_col = (ys >= r0[None, :]) & (ys <= r1[None, :]) & col_any[None, :]
        return in_row & in_col

    def _outliers(
        self, q_sum: F32Array, w: F32Array, z_raw: F32Array, has: BoolArray
    ) -> tuple[F32Array, F32Array, BoolArray]:
        """Blurred (w q, w) and the pixels of `has` that disagree with their neighbours' mean depth.

        Leave-one-out: the pixel's own share (the kernel centre weight g0 times its data) is taken
        off the blurred sums; pixels already zeroed in `w` are compared with the full sums.
        """
        c = self.config
        num, den = self._blur(q_sum), self._blur(w)
        g0 = self._g0
        den_l = den - g0 * w
        num_l = num - g0 * q_sum
        alone = den_l <= FILL_EPS
        z_ref = den_l / np.where(alone, np.float32(1.0), num_l)
        thr = np.maximum(np.float32(c.outlier_abs_m), np.float32(c.outlier_rel) * z_ref)
        out = has & (alone | (np.abs(z_raw - z_ref) > thr))
        return num, den, out

    def _blur(self, img: F32Array) -> F32Array:
        k = self._ksize
        return _f32(cv2.GaussianBlur(img, (k, k), self._sigma, borderType=cv2.BORDER_CONSTANT))

    def _fill_pyramid(self, num: F32Array, den: F32Array) -> F32Array:
        """Push-pull: weighted means on a Gaussian pyramid; holes take the first coarser level's value.

        Returns inverse depth; NaN where even the coarsest level has no data.
        """
        nums, dens = [num], [den]
        while len(nums) <= self._max_levels and (dens[-1] <= FILL_EPS).any() and min(dens[-1].shape) > 2:
            nums.append(_f32(cv2.pyrDown(nums[-1])))
            dens.append(_f32(cv2.pyrDown(dens[-1])))
        good = dens[-1] > FILL_EPS
        q = np.where(good, nums[-1] / np.where(good, dens[-1], 1.0), np.nan).astype(np.float32)
        for n_l, d_l in zip(reversed(nums[:-1]), reversed(dens[:-1]), strict=True):
            up = cv2.resize(q, (n_l.shape[1], n_l.shape[0]), interpolation=cv2.INTER_LINEAR)
            good = d_l > FILL_EPS
            q = np.where(good, n_l / np.where(good, d_l, 1.0), up).astype(np.float32)
        return q

    @staticmethod
    def _fill_inpaint(num: F32Array, den: F32Array) -> F32Array:
        """cv2.inpaint (Telea) of the inverse-depth gaps; kept to compare with push-pull (bench_fusion)."""
        good = den > FILL_EPS
        q = np.where(good, num / np.where(good, den, 1.0), 0.0).astype(np.float32)
        if good.all():
            return q
        if not good.any():
            return np.full_like(q, np.nan)
        return _f32(cv2.inpaint(q, (~good).astype(np.uint8), 3, cv2.INPAINT_TELEA))


# --- time-matched lookup -----------------------------------------------------------------------------


@dataclass
class DepthLookup:
    """The last few depth results keyed by their ToF time; `nearest(t_s)` is the one closest to a
    camera frame's time within the tolerance, else None. Pure: time comes only from the data."""

    config: DepthLookupConfig = field(default_factory=DepthLookupConfig)
    _t_s: list[float] = field(default_factory=list, repr=False)
    _items: list[DepthSource] = field(default_factory=list, repr=False)

    def push(self, item: DepthSource) -> None:
        """Keep `item` (sorted by t_s; a result with the same t_s replaces the old one)."""
        t = float(item.t_s)
        if not math.isfinite(t):
            return
        i = bisect.bisect_left(self._t_s, t)
        if i < len(self._t_s) and self._t_s[i] == t:
            self._items[i] = item
            return
        self._t_s.insert(i, t)
        self._items.insert(i, item)
        while len(self._t_s) > self.config.capacity:  # drop the oldest
            del self._t_s[0]
            del self._items[0]

    def nearest(self, t_s: float) -> DepthSource | None:
        if not self._t_s or not math.isfinite(t_s):
            return None
        i = bisect.bisect_left(self._t_s, t_s)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._t_s)), key=lambda j: abs(self._t_s[j] - t_s))
        if abs(self._t_s[best] - t_s) > self.config.tolerance_s:
            return None
        return self._items[best]

    def lift(self, detections: Detections) -> Detections3D:
        """Detections lifted with the result nearest their own time (all invalid if none)."""
        return lift_detections(self.nearest(detections.t_s), detections)

    def __len__(self) -> int:
        return len(self._t_s)

    def clear(self) -> None:
        self._t_s.clear()
        self._items.clear()


# --- ToF intrinsics from the cloud itself, synthetic clouds ------------------------------------------


@dataclass(frozen=True, slots=True)
class PinholeFit:
    """Pinhole intrinsics of a structured cloud: u = fx x/z + cx, v = fy y/z + cy."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    rms_px: float
    n_points: int


def fit_pinhole_intrinsics(points_m: ArrayLike, outlier_sigmas: float = 5.0) -> PinholeFit:
    """ToF intrinsics from the cloud itself (thesis A.3.2): a linear fit per axis.

    Each valid point (x, y, z) at pixel (u, v) satisfies x/z = (u - cx) / fx. The pixel index is
    exact and x/z carries the noise, so x/z is regressed on u (not u on x/z, which would bias fx
    towards zero through the noise in the regressor): x/z = alpha u + beta, fx = 1/alpha,
    cx = -beta/alpha; likewise for v. Points off by more than `outlier_sigmas` robust sigmas
    are dropped and the fit repeated once. Raises ValueError when the cloud cannot determine it.
    """
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"cloud must be (H, W, 3), is {pts.shape}")
    h, w = pts.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    z = pts[..., 2]
    ok = np.isfinite(pts).all(axis=-1) & (z > 1e-6)
    if np.count_nonzero(ok) < 10:
        raise ValueError(f"cloud has {np.count_nonzero(ok)} valid points, need at least 10")
    u, v = uu[ok].astype(np.float64), vv[ok].astype(np.float64)
    a, b = pts[..., 0][ok] / z[ok], pts[..., 1][ok] / z[ok]
    if np.ptp(u) < 1 or np.ptp(v) < 1:
        raise ValueError("valid points span a single row or column; intrinsics are undetermined")

    def line(x: FloatArray, y: FloatArray) -> tuple[float, float]:
        A = np.stack([x, np.ones_like(x)], axis=1)
        (alpha, beta), *_ = np.linalg.lstsq(A, y, rcond=None)
        return float(alpha), float(beta)

    keep = np.ones(len(u), dtype=bool)
    for _ in range(2):
        au, bu = line(u[keep], a[keep])
        av, bv = line(v[keep], b[keep])
        # residuals in pixels (x/z residual times f); robust sigma from the median absolute deviation
        res_px = np.hypot((a - (au * u + bu)) / au, (b - (av * v + bv)) / av)
        sigma = 1.4826 * float(np.median(np.abs(res_px[keep]))) + 1e-12
        keep = res_px <= outlier_sigmas * max(sigma, 1e-9)
        if np.count_nonzero(keep) < 10:
            raise ValueError("too few points agree on one pinhole model")
    if abs(au) < 1e-12 or abs(av) < 1e-12:
        raise ValueError("degenerate fit (x/z or y/z does not vary with the pixel)")
    rms = float(np.sqrt(np.mean(res_px[keep] ** 2)))
    return PinholeFit(w, h, 1.0 / au, 1.0 / av, -bu / au, -bv / av, rms, int(np.count_nonzero(keep)))


TOF_PINHOLE = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}


def synthetic_wall_cloud(
    n_tof: ArrayLike,
    d_m: float,
    *,
    rng: np.random.Generator,
    noise_rel: float = 0.01,
    nan_fraction: float = 0.15,
    nan_blobs: bool = False,
    outlier_fraction: float = 0.0,
    width: int = 640,
    height: int = 480,
    fx: float = 525.0,
    fy: float = 525.0,
    cx: float = 319.5,
    cy: float = 239.5,
) -> F32Array:
    """A structured ToF cloud (height, width, 3) float32 of the plane n . x + d = 0 (ToF frame).

    Pinhole ToF; range noise along each ray with sigma = noise_rel x range; `nan_fraction` of the
    pixels NaN, either scattered or (`nan_blobs`) in clumps like real ToF dropouts; optional
    `outlier_fraction` of points pulled towards the sensor (clutter). Rays that miss the plane are NaN.
    """
    n = np.asarray(n_tof, dtype=np.float64)
    n = n / np.linalg.norm(n)
    if d_m < 0:
        n, d_m = -n, -d_m
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    cos_inc = -(rays @ n)
    with np.errstate(divide="ignore", invalid="ignore"):
        range_m = np.where(cos_inc > 1e-6, d_m / cos_inc, np.nan)
    range_m = range_m * (1.0 + noise_rel * rng.standard_normal(range_m.shape))
    if outlier_fraction > 0:
        out = rng.random(range_m.shape) < outlier_fraction
        range_m = np.where(out, range_m * rng.uniform(0.3, 0.8, range_m.shape), range_m)
    if nan_fraction > 0:
        if nan_blobs:
            field_ = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), 6.0)
            hole = field_ > np.quantile(field_, 1.0 - nan_fraction)
        else:
            hole = rng.random((height, width)) < nan_fraction
        range_m[hole] = np.nan
    return (rays * range_m[..., None]).astype(np.float32)
