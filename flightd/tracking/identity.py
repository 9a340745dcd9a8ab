"""What identifies the target: the block around the hole (pure).

The target is an 8 mm hole in a light 3 x 3 cm block standing 1 cm proud of the wall; the hole
look-alikes (ink dots, plug remnants, screw holes, markers) are flat marks on the board. What the
block adds to the image is its outline: the side faces and the hard shadow make a square of strong
brightness gradient round the hole, at a distance from it that only depends on the block's size in
pixels. Nothing flat on the board has that square; a straight edge through a spot (the board's
border beside a look-alike) lights its sides too, but carries on past its corners, which a block's
outline does not. `block_evidence` measures it: the mean gradient
on a square outline centred on the detection, over the mean gradient inside and outside it, at
the best of a range of sizes (the distance, hence the block's size in pixels, is not known yet
when an image is searched; perspective on a wall at an angle narrows the square, so narrower
outlines are tried too). The ratio maps to [0, 1]: 0 for a flat spot, 1 for a clear block.

Measured on flightd sim renders of drawn scenes (hover views 1-3.5 m from the wall, blob detector
hits): the target's ratio 1.5-5.4, look-alikes' mostly below 1.3, the highest 2.5 (a countersink
1 m away); the target scored highest of all hits in every view tried.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from flightd.schema import param

# A side's line is looked at past the outline's corners from here (in block sides from the centre;
# the corner is at 0.5, the block's hard shadow may carry a side's line a little past it).
EDGE_FROM_SIDES = 0.65


@dataclass(frozen=True)
class BlockEvidenceConfig:
    """How the block outline round a detection is measured (profile perception.detector.block)."""

    enabled: bool = param(False, doc="score each detection by the block outline round it (its confidence)")
    min_side_px: float = param(8.0, "px", 2.0, 500.0, "smallest block side tried (farthest view)")
    max_side_px: float = param(96.0, "px", 2.0, 1000.0, "largest block side tried (closest view)")
    side_per_size: tuple[float, float] = param(
        (2.2, 5.0),
        "",
        1.0,
        20.0,
        "block sides tried, in blob diameters (8 mm hole in a 30 mm block: 3.75; the blob of a small "
        "hole reads large through the blur): the outline lies well clear of the spot's own edge",
    )
    scales: int = param(9, "", 1, 64, "block sides tried, geometrically spaced")
    aspects: tuple[float, ...] = param(
        (1.0, 0.85), "", 0.3, 1.0, "width / height of the outline tried (a wall at an angle narrows it)"
    )
    band_px: float = param(1.5, "px", 0.5, 10.0, "half-width of the outline band")
    ratio_none: float = param(1.2, "", 0.5, 10.0, "gradient ratio of a flat spot: evidence 0")
    ratio_full: float = param(2.4, "", 0.6, 20.0, "gradient ratio of a clear block: evidence 1")


def _grey(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image.reshape(image.shape[0], image.shape[1])


def block_ratio(
    grey: NDArray[np.uint8], u_px: float, v_px: float, size_px: float, cfg: BlockEvidenceConfig
) -> float:
    """Best outline-to-surroundings gradient ratio round a spot of diameter size_px at (u, v), over
    the sizes and aspects tried; NaN when no size fits in the image."""
    h, w = grey.shape[:2]
    best = math.nan
    size = max(1.0, size_px) if math.isfinite(size_px) else 1.0
    lo = min(cfg.max_side_px, max(cfg.min_side_px, cfg.side_per_size[0] * size))
    hi = min(cfg.max_side_px, max(lo, cfg.side_per_size[1] * size))
    sides = np.geomspace(lo, hi, cfg.scales)
    R = math.ceil(0.9 * sides[-1]) + 2
    uc, vc = round(u_px), round(v_px)
    x0, x1, y0, y1 = max(0, uc - R), min(w, uc + R + 1), max(0, vc - R), min(h, vc + R + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return best
    patch = grey[y0:y1, x0:x1].astype(np.float32)
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = np.abs(xx - u_px), np.abs(yy - v_px)
    for a in cfg.aspects:
        cheb = np.maximum(dx / a, dy)  # square (or narrowed) distance from the centre
        for s in sides:
            half = 0.5 * s
            reach = 0.9 * s
            if uc - reach < 0 or vc - reach < 0 or uc + reach >= w or vc + reach >= h:
                continue
            on = np.abs(cheb - half) <= cfg.band_px
            # the spot's own edge is left out of the surroundings
            inner = (cheb >= max(0.22 * s, 0.8 * size)) & (cheb <= half - cfg.band_px - 1.0)
            outer = (cheb >= half + cfg.band_px + 1.0) & (cheb <= reach)
            off = mag[inner | outer]
            # square, not round: a ring (plug remnant, countersink, marker base) round a dark centre
            # lights either the outline's corners or its edge midpoints, a block's outline both
            corner = on & (dx > 0.5 * half * a) & (dy > 0.5 * half)
            c_on, m_on = mag[corner], mag[on & ~corner]
            if c_on.size < 4 or m_on.size < 4 or off.size < 8:
                continue
            # a square, not a straight edge through the spot (a board's border beside a look-alike,
            # with the spot's own rim in the band): a side's line carries on past the outline's
            # corners only for an edge, so the strongest such extension counts as surroundings
            ext = 0.0
            for along, across in ((dx, yy - v_px), (dx, v_px - yy), (dy, xx - u_px), (dy, u_px - xx)):
                line = (
                    (np.abs(across - half) <= cfg.band_px) & (along >= EDGE_FROM_SIDES * s) & (along <= reach)
                )
                if np.count_nonzero(line) >= 4:
                    ext = max(ext, _median(mag[line]))
            # medians: a neighbouring spot covers a few band pixels, an outline most of them
            r = min(_median(c_on), _median(m_on)) / (max(_median(off), ext) + 1.0)
            if not r <= best:  # NaN-safe max
                best = r
    return best


def _median(x: NDArray[np.float32]) -> float:
    """Lower median by partition (np.median's overhead dominates on these small arrays)."""
    k = (x.size - 1) // 2
    return float(np.partition(x, k)[k])


def block_evidence(
    image: NDArray[np.uint8], u_px: float, v_px: float, size_px: float, cfg: BlockEvidenceConfig
) -> float:
    """Evidence in [0, 1] that a block surrounds the detection at (u, v) (0 where unmeasurable)."""
    r = block_ratio(_grey(image), u_px, v_px, size_px, cfg)
    if not math.isfinite(r):
        return 0.0
    return float(min(1.0, max(0.0, (r - cfg.ratio_none) / max(1e-6, cfg.ratio_full - cfg.ratio_none))))
