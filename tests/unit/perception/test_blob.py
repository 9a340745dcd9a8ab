"""Blob detector on rendered wall frames: true positives within 2 px, each thesis filter (area,
circularity, convexity, inertia, colour) rejecting what it should and nothing else, downscale and ROI
mapping back to full-resolution pixels, and bad images refused with a message.

Frames are rendered here: a light wall with an illumination gradient and smooth texture, dark shapes
anti-aliased by 4x4 supersampling of their exact outline (so their centres are known to sub-pixel
accuracy, pixel-index convention), then sensor noise. Every seed is fixed.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

from flightd.msgs import Detection2D
from flightd.perception.blob import BlobConfig, BlobDetector, clip_roi, opencv_params
from flightd.schema import ConfigError, load

SUPERSAMPLE = 4
WALL_GREY = 180.0
INK_GREY = 40.0
MATCH_PX = 2.0  # a hit within this distance of a drawn centre is a true positive


def wall(height_px: int, width_px: int, seed: int) -> np.ndarray:
    """Light wall: mean grey 180, +-10 left-right / +-6 top-bottom illumination, ~8 grey texture."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0.0, 1.0, (height_px, width_px)).astype(np.float32), (0, 0), 3.0)
    tex *= 8.0 / float(tex.std())
    yy, xx = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    return WALL_GREY + 20.0 * (xx / width_px - 0.5) - 12.0 * (yy / height_px - 0.5) + tex


def coverage(
    shape_hw: tuple[int, int],
    kind: str,
    u: float,
    v: float,
    a: float,
    b: float | None = None,
    t: float = 0.0,
    angle_deg: float = 0.0,
) -> np.ndarray:
    """Fraction of each pixel inside the shape centred at (u, v) (pixel-index convention).

    circle/ellipse: semi-axes a, b; rect: half-sides a, b; cross: half-length a, half-width t.
    """
    h, w = shape_hw
    b = a if b is None else b
    ext = math.ceil(max(a, b) * 1.5) + 2
    x0, x1 = max(0, int(u) - ext), min(w, int(u) + ext + 1)
    y0, y1 = max(0, int(v) - ext), min(h, int(v) + ext + 1)
    offs = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5
    xs = (np.arange(x0, x1)[:, None] + offs[None, :]).ravel() - u
    ys = (np.arange(y0, y1)[:, None] + offs[None, :]).ravel() - v
    gx, gy = np.meshgrid(xs, ys)
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    xl, yl = c * gx + s * gy, -s * gx + c * gy
    if kind in ("circle", "ellipse"):
        inside = (xl / a) ** 2 + (yl / b) ** 2 <= 1.0
    elif kind == "rect":
        inside = (np.abs(xl) <= a) & (np.abs(yl) <= b)
    elif kind == "cross":
        inside = ((np.abs(xl) <= a) & (np.abs(yl) <= t)) | ((np.abs(xl) <= t) & (np.abs(yl) <= a))
    else:
        raise ValueError(kind)
    cov = np.zeros((h, w), np.float32)
    cov[y0:y1, x0:x1] = inside.reshape(y1 - y0, SUPERSAMPLE, x1 - x0, SUPERSAMPLE).mean(axis=(1, 3))
    return cov


def render(
    shapes: list[tuple[str, dict[str, Any]]],
    size_hw: tuple[int, int] = (480, 640),
    seed: int = 0,
    ink: float = INK_GREY,
    noise_grey: float = 3.0,
) -> np.ndarray:
    img = wall(*size_hw, seed=seed)
    for kind, kw in shapes:
        cov = coverage(size_hw, kind, **kw)
        img = img * (1.0 - cov) + ink * cov
    img += np.random.default_rng(seed + 1).normal(0.0, noise_grey, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def circles(
    radii_px: list[float], seed: int, size_hw: tuple[int, int] = (480, 640)
) -> list[tuple[float, float, float]]:
    """(u, v, r) on a grid (cells >= 45 px apart, > min_dist_between_blobs) with sub-pixel jitter."""
    rng = np.random.default_rng(seed)
    h, w = size_hw
    cols = int((w - 40) // 60)
    out = []
    for i, r in enumerate(radii_px):
        u = 40 + 60 * (i % cols) + rng.uniform(-5, 5)
        v = 40 + 60 * (i // cols) + rng.uniform(-5, 5)
        assert v + r < h
        out.append((float(u), float(v), float(r)))
    return out


def near(hits: tuple[Detection2D, ...], u: float, v: float, tol_px: float = MATCH_PX) -> list[Detection2D]:
    return [d for d in hits if math.hypot(d.u_px - u, d.v_px - v) <= tol_px]


def find(shapes: list[tuple[str, dict[str, Any]]], **config: Any) -> tuple[Detection2D, ...]:
    return BlobDetector(BlobConfig(**config)).find(render(shapes))


# --- configuration ---------------------------------------------------------------------------------


def test_defaults_are_thesis_table_a1_and_opencv_where_silent() -> None:
    c = BlobConfig()
    assert (c.threshold_min, c.threshold_max, c.threshold_step) == (50.0, 200.0, 10.0)
    assert (c.min_repeatability, c.min_dist_between_blobs_px) == (2, 10.0)
    assert (c.filter_by_area, c.min_area_px2, c.max_area_px2) == (True, 12.0, 500.0)
    assert (c.filter_by_circularity, c.min_circularity, c.max_circularity) == (True, 0.70, 1.00)
    assert (c.filter_by_convexity, c.min_convexity, c.max_convexity) == (True, 0.75, 1.00)
    assert (c.filter_by_inertia, c.min_inertia_ratio, c.max_inertia_ratio) == (True, 0.40, 1.00)
    default = cv2.SimpleBlobDetector_Params()
    assert (c.filter_by_color, c.blob_color, c.collect_contours) == (
        default.filterByColor,
        default.blobColor,
        default.collectContours,
    )
    assert (c.downscale, c.roi_px, c.blur_sigma_px) == (1.0, (0, 0, 0, 0), 0.0)


def test_every_opencv_parameter_is_set_from_the_config() -> None:
    """A field OpenCV adds in a later version shows up here as unset."""
    cfg = BlobConfig(
        threshold_min=31,
        threshold_max=201,
        threshold_step=7,
        min_repeatability=3,
        min_dist_between_blobs_px=11,
        filter_by_color=False,
        blob_color=255,
        filter_by_area=False,
        min_area_px2=13,
        max_area_px2=501,
        filter_by_circularity=False,
        min_circularity=0.61,
        max_circularity=0.91,
        filter_by_convexity=False,
        min_convexity=0.62,
        max_convexity=0.92,
        filter_by_inertia=False,
        min_inertia_ratio=0.33,
        max_inertia_ratio=0.93,
        collect_contours=True,
    )
    p = opencv_params(cfg, scale=0.5)
    expected = {
        "minThreshold": 31,
        "maxThreshold": 201,
        "thresholdStep": 7,
        "minRepeatability": 3,
        "minDistBetweenBlobs": 5.5,
        "filterByColor": False,
        "blobColor": 255,
        "filterByArea": False,
        "minArea": 13 * 0.25,
        "maxArea": 501 * 0.25,
        "filterByCircularity": False,
        "minCircularity": 0.61,
        "maxCircularity": 0.91,
        "filterByConvexity": False,
        "minConvexity": 0.62,
        "maxConvexity": 0.92,
        "filterByInertia": False,
        "minInertiaRatio": 0.33,
        "maxInertiaRatio": 0.93,
        "collectContours": True,
    }
    public = {name for name in dir(cv2.SimpleBlobDetector_Params()) if not name.startswith("_")}
    assert public == set(expected)
    for name, value in expected.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-6), name
    # Upper bounds are passed one float32 step higher, so `value == max` passes OpenCV's `>= max` test.
    assert p.maxInertiaRatio > np.float32(0.93)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"min_circularity": 1.5}, r"min_circularity = 1.5 is outside \[0, 1\]"),
        ({"threshold_min": 200, "threshold_max": 100}, "threshold_min .* must be below threshold_max"),
        (
            {"threshold_min": 50, "threshold_max": 70, "threshold_step": 10, "min_repeatability": 3},
            "exceeds the 2 thresholds",
        ),
        ({"blob_color": 128}, "blob_color must be 0 .* or 255"),
        ({"min_area_px2": 600, "max_area_px2": 500}, "min_area_px2 .* must not exceed max_area_px2"),
        ({"roi_px": [0, 0, -5, 10]}, r"roi_px\[2\] = -5 is outside"),
        ({"downscale": 0.0}, r"downscale = 0.0 is outside"),
        ({"min_aera_px2": 3}, "unknown key"),
    ],
)
def test_profile_values_are_validated(override: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load(BlobConfig, override, source="profiles/x.yaml", path="detector.blob")


def test_disabled_filter_bounds_are_not_cross_checked() -> None:
    cfg = load(BlobConfig, {"filter_by_area": False, "min_area_px2": 600, "max_area_px2": 500})
    assert cfg.min_area_px2 == 600


# --- true positives --------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dark_circles_are_found_within_2px_with_their_size(seed: int) -> None:
    # Given: holes of 4..24 px diameter (0.8 cm at ~0.4..2.5 m with the thesis lens) on a textured wall
    truth = circles([2.0, 3.0, 4.0, 5.0, 6.5, 8.0, 10.0, 12.0] * 2, seed)
    frame = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], seed=seed)
    # When
    hits = BlobDetector().find(frame)
    # Then: every hole is found once, at its centre, with about its diameter
    for u, v, r in truth:
        found = near(hits, u, v)
        assert len(found) == 1, (u, v, r, hits)
        assert found[0].size_px == pytest.approx(2 * r + 1.0, abs=0.25 * 2 * r + 1.0)
        assert found[0].confidence == 1.0
    # and the wall texture adds no more false hits than there are true ones
    assert len(hits) - len(truth) <= len(truth)


def test_full_resolution_1440x1080_frame() -> None:
    size = (1080, 1440)
    truth = circles([4.0, 6.0, 9.0, 12.0] * 5, seed=5, size_hw=size)
    frame = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], size_hw=size, seed=5)
    hits = BlobDetector().find(frame)
    assert all(len(near(hits, u, v)) == 1 for u, v, _ in truth)


def test_bgr_grey_and_single_channel_images_give_the_same_hits() -> None:
    truth = circles([4.0, 7.0, 10.0], seed=3)
    grey = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], seed=3)
    det = BlobDetector()
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    assert det.find(bgr) == det.find(grey) == det.find(grey[:, :, None])


def test_non_contiguous_views_are_accepted() -> None:
    truth = circles([6.0, 9.0], seed=4)
    grey = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], seed=4)
    flipped = grey[:, ::-1]  # a negative-stride view, as a mirrored camera driver might hand over
    hits = BlobDetector().find(flipped)
    w = grey.shape[1]
    assert all(len(near(hits, w - 1 - u, v)) == 1 for u, v, _ in truth)


# --- the filters -----------------------------------------------------------------------------------


def test_area_filter_rejects_tiny_dots_and_huge_blobs() -> None:
    # Given: a dot of 2 px diameter (3 px^2) and a blob of 28 px diameter (616 px^2) beside a real hole
    shapes = [
        ("circle", {"u": 100.3, "v": 200.6, "a": 1.0}),
        ("circle", {"u": 300.4, "v": 200.2, "a": 14.0}),
        ("circle", {"u": 500.7, "v": 200.1, "a": 6.0}),
    ]
    hits = find(shapes)
    assert not near(hits, 100.3, 200.6)
    assert not near(hits, 300.4, 200.2)
    assert len(near(hits, 500.7, 200.1)) == 1
    # The area filter is what rejected them: with wider limits both are found.
    wide = find(shapes, min_area_px2=1.0, max_area_px2=2000.0)
    assert len(near(wide, 100.3, 200.6)) == 1
    assert len(near(wide, 300.4, 200.2)) == 1


def test_elongated_blobs_fail_the_inertia_filter() -> None:
    # Given: ellipses with axis ratio 0.5 (inertia ratio 0.25 < 0.40) at two angles
    shapes = [
        ("ellipse", {"u": 150.0 + 200 * i, "v": 240.0, "a": 10.0, "b": 5.0, "angle_deg": 30.0 + 60 * i})
        for i in range(2)
    ]
    assert not any(near(find(shapes), 150.0 + 200 * i, 240.0) for i in range(2))
    relaxed = find(shapes, filter_by_inertia=False)
    assert all(len(near(relaxed, 150.0 + 200 * i, 240.0)) == 1 for i in range(2))


def test_non_convex_crosses_fail_circularity_and_convexity_each() -> None:
    # Given: plus signs with arms 3-4 px wide and 20-28 px long (convexity ~0.6 < 0.75)
    centres = [(120.0 + 200 * i, 240.0) for i in range(3)]
    shapes = [
        ("cross", {"u": u, "v": v, "a": a, "t": 1.5 + 0.25 * i})
        for i, ((u, v), a) in enumerate(zip(centres, (10.0, 12.0, 14.0), strict=True))
    ]

    def found(hits: tuple[Detection2D, ...]) -> int:
        return sum(len(near(hits, u, v)) for u, v in centres)

    assert found(find(shapes)) == 0
    assert found(find(shapes, filter_by_circularity=False)) == 0  # convexity alone rejects them
    assert found(find(shapes, filter_by_circularity=False, filter_by_convexity=False)) == 3


def test_squares_pass_the_thesis_circularity_and_fail_a_stricter_one() -> None:
    """Thesis values accept squares: their circularity is π/4 = 0.785 >= 0.70 (Table A.1's own note).

    A stricter min_circularity of 0.85 rejects squares of 14 px and more and keeps round holes of every
    size; smaller squares rasterise too round for any circularity threshold to tell them apart.
    """
    sides = (14.0, 16.0, 20.0)
    square_at = [(100.3 + 200 * i, 120.6) for i in range(3)]
    circle_at = [(100.7 + 200 * i, 340.2) for i in range(3)]
    shapes = [("rect", {"u": u, "v": v, "a": s / 2}) for (u, v), s in zip(square_at, sides, strict=True)]
    shapes += [("circle", {"u": u, "v": v, "a": s / 2}) for (u, v), s in zip(circle_at, sides, strict=True)]
    thesis = find(shapes)
    assert all(len(near(thesis, u, v)) == 1 for u, v in square_at + circle_at)
    strict = find(shapes, min_circularity=0.85)
    assert not any(near(strict, u, v) for u, v in square_at)
    assert all(len(near(strict, u, v)) == 1 for u, v in circle_at)


def test_colour_filter_selects_dark_or_light_blobs() -> None:
    # Given: a light spot (grey 250) on the wall (~180), thresholds reaching above the wall's grey
    shapes = [("circle", {"u": 320.2, "v": 240.7, "a": 7.0})]
    light = render(shapes, ink=250.0)
    thresholds = {"threshold_min": 50.0, "threshold_max": 250.0}
    assert not near(BlobDetector(BlobConfig(**thresholds)).find(light), 320.2, 240.7)
    assert len(near(BlobDetector(BlobConfig(blob_color=255, **thresholds)).find(light), 320.2, 240.7)) == 1


def test_upper_bounds_are_inclusive_so_perfect_circles_pass() -> None:
    """A noiseless rasterised disc has inertia ratio exactly 1.0; OpenCV's `>= max` would reject it."""
    frame = np.full((200, 200), 200, np.uint8)
    cv2.circle(frame, (100, 100), 6, 40, -1)
    assert len(near(BlobDetector().find(frame), 100.0, 100.0)) == 1
    literal = opencv_params(BlobConfig())
    literal.maxInertiaRatio = 1.0
    assert cv2.SimpleBlobDetector_create(literal).detect(frame) == ()


# --- downscale, ROI, blur --------------------------------------------------------------------------


@pytest.mark.parametrize("downscale", [0.5, 0.37])
def test_downscaled_detection_reports_full_resolution_pixels(downscale: float) -> None:
    size = (1080, 1440)
    truth = circles([9.0, 11.0] * 6, seed=7, size_hw=size)
    frame = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], size_hw=size, seed=7)
    hits = BlobDetector(BlobConfig(downscale=downscale)).find(frame)
    for u, v, r in truth:
        found = near(hits, u, v)
        assert len(found) == 1, (u, v)
        assert found[0].size_px == pytest.approx(2 * r + 1.0, abs=0.3 * 2 * r + 1.0 / downscale)


@pytest.mark.parametrize("downscale", [1.0, 0.5, 0.37])
def test_centres_are_unbiased_at_every_scale(downscale: float) -> None:
    """Pixel centres map as (u_s + 0.5) = (u + 0.5) s; mapping u_s / s instead would bias by 0.5-0.9 px."""
    size = (1080, 1440)
    truth = circles([9.0, 11.0] * 40, seed=9, size_hw=size)
    frame = render(
        [("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], size_hw=size, seed=9, noise_grey=1.0
    )
    hits = BlobDetector(BlobConfig(downscale=downscale)).find(frame)
    err = []
    for u, v, _ in truth:
        (d,) = near(hits, u, v)
        err.append((d.u_px - u, d.v_px - v))
    e = np.asarray(err)
    assert np.abs(e.mean(axis=0)).max() < 0.05
    assert np.abs(e).max() < 0.4


def test_roi_limits_the_search_and_keeps_full_frame_coordinates() -> None:
    inside, outside = (420.6, 300.3), (100.2, 100.8)
    shapes = [("circle", {"u": u, "v": v, "a": 7.0}) for u, v in (inside, outside)]
    hits = find(shapes, roi_px=(300, 200, 250, 200))
    assert len(near(hits, *inside)) == 1
    assert not near(hits, *outside)
    assert all(300 <= d.u_px < 550 and 200 <= d.v_px < 400 for d in hits)


def test_roi_is_clipped_to_the_image_and_refused_when_outside() -> None:
    assert clip_roi((0, 0, 0, 0), 640, 480) == (0, 0, 640, 480)
    assert clip_roi((-10, 400, 100, 200), 640, 480) == (0, 400, 90, 80)
    with pytest.raises(ValueError, match="outside the 640x480 image"):
        clip_roi((700, 0, 10, 10), 640, 480)


def test_blur_keeps_the_holes() -> None:
    truth = circles([5.0, 8.0, 11.0], seed=8)
    frame = render([("circle", {"u": u, "v": v, "a": r}) for u, v, r in truth], seed=8, noise_grey=8.0)
    hits = BlobDetector(BlobConfig(blur_sigma_px=1.0)).find(frame)
    assert all(len(near(hits, u, v)) == 1 for u, v, _ in truth)


# --- bad images ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (None, "image is None"),
        ([[0, 1], [2, 3]], "must be a numpy array, is list"),
        (np.full((48, 64), np.nan, np.float32), "dtype is float32, expected uint8"),
        (np.zeros((48, 64), np.uint16), "dtype is uint16"),
        (np.zeros((0, 64, 3), np.uint8), "image is empty"),
        (np.zeros((48, 0), np.uint8), "image is empty"),
        (np.zeros((48, 64, 4), np.uint8), r"shape is \(48, 64, 4\)"),
        (np.zeros(64, np.uint8), r"shape is \(64,\)"),
    ],
)
def test_unusable_images_are_refused_with_a_reason(image: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BlobDetector().find(image)


def test_tiny_and_flat_images_give_no_hits() -> None:
    det = BlobDetector()
    assert det.find(np.zeros((1, 1), np.uint8)) == ()
    assert det.find(np.full((480, 640, 3), 128, np.uint8)) == ()
