"""Blob detector: OpenCV SimpleBlobDetector tuned for dark round holes on a light wall (thesis 3.1.1, A.1).

Pure core: `BlobDetector(config).find(image)` takes one RGB-camera image and returns its hits; it reads
no clock, socket or file. The daemon uses it through `flightd.perception.detector.make_detector`,
which adds frame ids, timing and counters and never raises on bad pixel data.

Frames and units: every coordinate in and out is in raw (distorted) pixels of the full-resolution RGB
image, pixel-index convention (the centre of the top-left pixel is (0, 0), as in OpenCV and
flightd.perception.camera). `roi_px`, the area and distance limits are also stated in full-resolution
pixels; with `downscale` < 1 the detector runs on a smaller copy and scales them, and its hits, itself.

How SimpleBlobDetector works (what the parameters mean): the grey image is binarised at every threshold
in [threshold_min, threshold_max) with step threshold_step; each binary image yields contours that are
filtered by colour, area, circularity 4πA/P², convexity A/A_hull and inertia ratio (minor/major second
moment); blobs whose centres agree within min_dist_between_blobs_px over at least min_repeatability
thresholds are merged into one keypoint (centre averaged, size = 2 x median radius).

Upper bounds are inclusive here. OpenCV rejects a blob when `value >= max`, so the thesis's literal
"max: 1.00" for circularity / convexity / inertia would reject every perfectly symmetric blob (a
rasterised circle has inertia ratio exactly 1.0: with max = 1.0 OpenCV finds no circle at all). flightd
passes the next float32 above each maximum to OpenCV so `min <= value <= max` holds as written.

Input contract: HxW or HxWx1 uint8 grey, or HxWx3 uint8 BGR (msgs.CameraFrame). `find()` raises
ValueError naming what is wrong (None, not an array, wrong dtype such as a float image with NaN, wrong
shape, zero size, ROI outside the image); the daemon-facing detector turns that into an empty result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from flightd.msgs import Detection2D
from flightd.perception.image import checked_u8
from flightd.perception.window import Rect, crop_with_guard, inside
from flightd.schema import ConfigError, param

_INF_F32 = np.float32(np.inf)
MAX_CELL_PX = 64  # downscale factors p/q with q up to this crop exactly; others crop approximately
MAX_CACHED_SCALES = 8  # one OpenCV detector per image-size/downscale combination seen; frames rarely vary


def _inclusive_max(x: float) -> float:
    """The next float32 above x: OpenCV's `value >= max` test then accepts value == x."""
    return float(np.nextafter(np.float32(x), _INF_F32))


@dataclass(frozen=True)
class BlobConfig:
    """Every cv2.SimpleBlobDetector_Params field, thesis Table A.1 defaults, plus pre-processing options."""

    # --- thresholds (Table A.1 "Threshold min 50 max 200 stp 10") ---
    threshold_min: float = param(
        50.0, "grey level", 0.0, 255.0, "lowest binarisation threshold (Table A.1)", tunable=True
    )
    threshold_max: float = param(
        200.0,
        "grey level",
        0.0,
        256.0,
        "binarisation thresholds stop below this (exclusive, as in OpenCV; Table A.1: 200, OpenCV 220)",
        tunable=True,
    )
    threshold_step: float = param(
        10.0, "grey level", 0.5, 255.0, "spacing of the thresholds (Table A.1)", tunable=True
    )
    min_repeatability: int = param(
        2, "", 1, 255, "a blob must appear at this many thresholds (Table A.1 = OpenCV default)", tunable=True
    )
    min_dist_between_blobs_px: float = param(
        10.0,
        "px",
        0.0,
        10000.0,
        "blob centres closer than this (full-res px) are one blob (Table A.1 = OpenCV default)",
        tunable=True,
    )
    # --- colour (Table A.1 is silent: OpenCV defaults, which select dark blobs) ---
    filter_by_color: bool = param(
        True, doc="keep only blobs of blob_color (thesis silent: OpenCV default)", tunable=True
    )
    blob_color: int = param(
        0,
        "grey level",
        0,
        255,
        "0 = dark blobs (holes), 255 = light blobs (thesis silent: OpenCV default)",
        tunable=True,
    )
    # --- area (Table A.1 "min 12 max 500") ---
    filter_by_area: bool = param(True, doc="filter by blob area (Table A.1)", tunable=True)
    min_area_px2: float = param(
        12.0, "px^2", 0.0, 1e8, "smallest blob area, full-res px^2 (Table A.1)", tunable=True
    )
    max_area_px2: float = param(
        500.0, "px^2", 0.0, 1e8, "largest blob area, inclusive (Table A.1)", tunable=True
    )
    # --- circularity 4πA/P² (Table A.1 "min 0.70 max 1.00"; square 0.785, line 0) ---
    filter_by_circularity: bool = param(
        True, doc="filter by 4πA/P² (Table A.1; OpenCV default is off)", tunable=True
    )
    min_circularity: float = param(
        0.70, "", 0.0, 1.0, "lowest 4πA/P²; a square is 0.785 (Table A.1)", tunable=True
    )
    max_circularity: float = param(1.00, "", 0.0, 1.0, "highest 4πA/P², inclusive (Table A.1)", tunable=True)
    # --- convexity A / A_hull (Table A.1 "min 0.75 max 1.00") ---
    filter_by_convexity: bool = param(True, doc="filter by area / convex-hull area (Table A.1)", tunable=True)
    min_convexity: float = param(0.75, "", 0.0, 1.0, "lowest area / hull area (Table A.1)", tunable=True)
    max_convexity: float = param(
        1.00, "", 0.0, 1.0, "highest area / hull area, inclusive (Table A.1)", tunable=True
    )
    # --- inertia ratio (Table A.1 "min 0.40 max 1.00"; circle 1, line 0) ---
    filter_by_inertia: bool = param(True, doc="filter by elongation (Table A.1)", tunable=True)
    min_inertia_ratio: float = param(
        0.40,
        "",
        0.0,
        1.0,
        "lowest minor/major inertia; an ellipse of axes b/a has (b/a)^2 (Table A.1)",
        tunable=True,
    )
    max_inertia_ratio: float = param(
        1.00, "", 0.0, 1.0, "highest inertia ratio, inclusive (Table A.1)", tunable=True
    )
    # --- OpenCV >= 4.7 only; the thesis predates it ---
    collect_contours: bool = param(
        False, doc="OpenCV keeps each blob's contour; flightd never reads them (OpenCV default)"
    )
    # --- pre-processing (flightd; all off by default = the thesis's full-resolution grey image) ---
    downscale: float = param(
        1.0,
        "",
        0.05,
        1.0,
        "run on the image scaled by this factor for speed; limits and hits stay in full-res px; "
        "holes below ~4 px diameter after scaling are lost and more small texture blobs pass",
        tunable=True,
    )
    roi_px: tuple[int, int, int, int] = param(
        (0, 0, 0, 0),
        "px",
        0,
        100000,
        "search region (x, y, width, height) in full-res px, clipped to the image; width or height 0 = whole image",
    )
    blur_sigma_px: float = param(
        0.0,
        "px",
        0.0,
        20.0,
        "Gaussian pre-blur sigma in full-res px against sensor noise; 0 = off (thesis)",
        tunable=True,
    )

    def validate(self) -> None:
        if self.threshold_min >= self.threshold_max:
            raise ConfigError(
                f"threshold_min ({self.threshold_min:g}) must be below threshold_max ({self.threshold_max:g})"
            )
        levels = self.threshold_levels()
        if self.min_repeatability > levels:
            raise ConfigError(
                f"min_repeatability ({self.min_repeatability}) exceeds the {levels} thresholds in "
                f"[{self.threshold_min:g}, {self.threshold_max:g}) step {self.threshold_step:g}: nothing could pass"
            )
        if self.blob_color not in (0, 255):
            raise ConfigError(f"blob_color must be 0 (dark) or 255 (light), is {self.blob_color}")
        pairs = (
            ("area_px2", self.filter_by_area, self.min_area_px2, self.max_area_px2),
            ("circularity", self.filter_by_circularity, self.min_circularity, self.max_circularity),
            ("convexity", self.filter_by_convexity, self.min_convexity, self.max_convexity),
            ("inertia_ratio", self.filter_by_inertia, self.min_inertia_ratio, self.max_inertia_ratio),
        )
        for name, enabled, lo, hi in pairs:
            if enabled and lo > hi:
                raise ConfigError(f"min_{name} ({lo:g}) must not exceed max_{name} ({hi:g})")

    def threshold_levels(self) -> int:
        """How many binary images OpenCV makes: thresholds min, min+step, ... below max."""
        return max(0, math.ceil((self.threshold_max - self.threshold_min) / self.threshold_step))


def opencv_params(config: BlobConfig, scale: float = 1.0) -> Any:
    """cv2.SimpleBlobDetector_Params for `config` on an image scaled by `scale` (areas x scale², distances x scale)."""
    p = cv2.SimpleBlobDetector_Params()  # type: ignore[attr-defined]
    p.minThreshold = config.threshold_min
    p.maxThreshold = config.threshold_max
    p.thresholdStep = config.threshold_step
    p.minRepeatability = config.min_repeatability
    p.minDistBetweenBlobs = config.min_dist_between_blobs_px * scale
    p.filterByColor = config.filter_by_color
    p.blobColor = config.blob_color
    p.filterByArea = config.filter_by_area
    p.minArea = config.min_area_px2 * scale * scale
    p.maxArea = _inclusive_max(config.max_area_px2 * scale * scale)
    p.filterByCircularity = config.filter_by_circularity
    p.minCircularity = config.min_circularity
    p.maxCircularity = _inclusive_max(config.max_circularity)
    p.filterByConvexity = config.filter_by_convexity
    p.minConvexity = config.min_convexity
    p.maxConvexity = _inclusive_max(config.max_convexity)
    p.filterByInertia = config.filter_by_inertia
    p.minInertiaRatio = config.min_inertia_ratio
    p.maxInertiaRatio = _inclusive_max(config.max_inertia_ratio)
    p.collectContours = config.collect_contours
    return p


def grey_u8(image: Any) -> NDArray[np.uint8]:
    """The image as a contiguous HxW uint8 grey array, or ValueError saying what the image is instead."""
    image = checked_u8(image)
    if image.ndim == 3:
        # BGR weights of cv2 (ITU-R BT.601); SimpleBlobDetector would convert the same way internally.
        return cast(NDArray[np.uint8], cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY))
    return np.ascontiguousarray(image)


def clip_roi(roi_px: tuple[int, int, int, int], width_px: int, height_px: int) -> tuple[int, int, int, int]:
    """`roi_px` (x, y, w, h) clipped to a width x height image; w or h 0 means the whole image."""
    x, y, w, h = roi_px
    if w == 0 or h == 0:
        return 0, 0, width_px, height_px
    x0, y0 = min(max(x, 0), width_px), min(max(y, 0), height_px)
    x1, y1 = min(max(x + w, 0), width_px), min(max(y + h, 0), height_px)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"roi_px {roi_px} lies outside the {width_px}x{height_px} image")
    return x0, y0, x1 - x0, y1 - y0


class BlobDetector:
    """SimpleBlobDetector with flightd's pre-processing. Not thread-safe: one instance per worker thread."""

    name = "blob"

    def __init__(self, config: BlobConfig | None = None) -> None:
        self.config = config or BlobConfig()
        self.config.validate()
        self._detectors: dict[float, Any] = {}  # by effective scale: scaled limits need their own detector

    def _detector(self, scale: float) -> Any:
        key = round(scale, 6)
        det = self._detectors.get(key)
        if det is None:
            if len(self._detectors) >= MAX_CACHED_SCALES:
                self._detectors.clear()
            det = cv2.SimpleBlobDetector_create(opencv_params(self.config, scale))  # type: ignore[attr-defined]
            self._detectors[key] = det
        return det

    def guard_px(self) -> int | None:
        """How far round a window the crop must reach for every hit inside the window to come out
        exactly as in the full frame; None when no bound exists (area unfiltered: a blob may be any size).

        A blob that passes lies within its radius r_max = sqrt(max_area / pi) of its centre; a region
        cut by the crop edge and passing the filters lies within ~2 r_max of its centre; its centre may
        join a group within min_dist_between_blobs_px; the pre-blur reaches 4 sigma. With downscale the
        crop also moves by whole resize cells."""
        cfg = self.config
        if not cfg.filter_by_area:
            return None
        r_max = math.sqrt(cfg.max_area_px2 / math.pi)
        guard = 2.0 * r_max + cfg.min_dist_between_blobs_px + 4.0 * cfg.blur_sigma_px + 4.0
        return math.ceil(guard + 2.0 * self._cell_px())

    def _cell_px(self) -> int:
        """Source pixels per whole resize cell: a crop origin on a multiple of this is resized exactly
        as the same pixels of the full frame (downscale p/q: q pixels become p)."""
        if self.config.downscale >= 1.0:
            return 1
        frac = Fraction(self.config.downscale).limit_denominator(MAX_CELL_PX)
        return frac.denominator if abs(float(frac) - self.config.downscale) < 1e-12 else 1

    def find(self, image: Any, window: Rect | None = None) -> tuple[Detection2D, ...]:
        """Blobs in `image` (raw pixels, see module docstring); ValueError on an unusable image.

        With `window` (x, y, w, h, full-res px), only the hits whose centres lie in it, found in a crop
        of the window plus `guard_px()`: the same hits, to float rounding, as the full frame has there
        (flightd.perception.window). The grey conversion, too, covers only the crop."""
        cfg = self.config
        image = checked_u8(image)
        height_px, width_px = image.shape[:2]
        x0, y0, w, h = clip_roi(cfg.roi_px, width_px, height_px)
        guard = self.guard_px()
        if window is not None and guard is not None:
            cell = self._cell_px()
            cx, cy, cw, ch = crop_with_guard(window, guard, width_px, height_px)
            # The crop starts on a whole resize cell of the ROI, so its pixels resize as in the full frame.
            cx0 = max(x0, x0 + (cx - x0) // cell * cell)
            cy0 = max(y0, y0 + (cy - y0) // cell * cell)
            cx1, cy1 = min(x0 + w, cx + cw), min(y0 + h, cy + ch)
            if cell > 1:  # whole cells too, unless the ROI's edge ends it
                cx1 = min(x0 + w, cx0 + -(-(cx1 - cx0) // cell) * cell)
                cy1 = min(y0 + h, cy0 + -(-(cy1 - cy0) // cell) * cell)
            if cx1 <= cx0 or cy1 <= cy0:
                return ()
            hits = self._find_in(image[cy0:cy1, cx0:cx1], cx0, cy0, roi_wh=(w, h))
            return tuple(d for d in hits if inside(window, d.u_px, d.v_px))
        return self._find_in(image[y0 : y0 + h, x0 : x0 + w], x0, y0, roi_wh=(w, h))

    def _find_in(
        self, region: NDArray[np.uint8], x0: int, y0: int, roi_wh: tuple[int, int]
    ) -> tuple[Detection2D, ...]:
        """Hits of the region (BGR or grey) whose top-left pixel is (x0, y0) of the full frame; the
        resize factor is the ROI's (`roi_wh`), so a crop of it scales exactly as the whole."""
        cfg = self.config
        work: NDArray[Any] = grey_u8(region)
        h, w = work.shape
        sx = sy = 1.0
        if cfg.downscale < 1.0:
            roi_w, roi_h = roi_wh
            rw, rh = max(1, round(roi_w * cfg.downscale)), max(1, round(roi_h * cfg.downscale))
            sx, sy = rw / roi_w, rh / roi_h
            w_s, h_s = max(1, round(w * sx)), max(1, round(h * sy))
            # INTER_AREA averages the source pixels: no aliasing of the wall texture into fake blobs.
            work = cv2.resize(work, (w_s, h_s), interpolation=cv2.INTER_AREA)
            sx, sy = w_s / w, h_s / h
        scale = math.sqrt(sx * sy)
        if cfg.blur_sigma_px > 0.0:
            work = cv2.GaussianBlur(work, (0, 0), cfg.blur_sigma_px * scale)
        keypoints = self._detector(scale).detect(work)
        # Pixel centres map as (u_s + 0.5) = (u + 0.5) * s, the convention of cv2.resize.
        return tuple(
            Detection2D(
                u_px=(kp.pt[0] + 0.5) / sx - 0.5 + x0,
                v_px=(kp.pt[1] + 0.5) / sy - 0.5 + y0,
                size_px=kp.size / scale,
                confidence=1.0,
            )
            for kp in keypoints
        )

    def twin(self) -> BlobDetector:
        """A detector with the same settings for another thread (OpenCV detectors are per thread)."""
        return BlobDetector(self.config)
