"""Rendering kernels of the simulated scene: pure numpy / OpenCV functions on arrays, no state.

`flightd.sim.scene` composes these into RGB and ToF frames. Conventions used throughout:

- Pixels: (u, v) with u along the image row (x right) and v down, pixel centres at integers, as in
  OpenCV and `flightd.perception.camera`.
- Wall frame W (see `scene`): x right and y down as seen by someone facing the wall, z into the
  wall; the wall surface is z_W = 0 and things proud of it (the target block) have z_W < 0.
- A ray is an origin `c` and a direction `d` (not necessarily unit); points are c + t d, t > 0.

Coarse nodes. Smooth per-pixel quantities (the wall coordinates of every pixel, illumination,
motion-blur streaks) are evaluated exactly on a grid of nodes every `step` pixels and bilinearly
interpolated to full resolution with one `cv2.resize`. Node i sits at pixel u_i = (i + 0.5) step
- 0.5 for i = -1 .. ceil(W / step), so that resizing the node array by `step` and cropping `step`
pixels off each side puts every full-resolution pixel between four exact nodes (no clamping at
the border): cv2.resize maps destination x to source (x + 0.5) / step - 0.5.

Patches. Small shapes (holes, dots, the target block) are ray-cast only inside their pixel
bounding boxes, `supersample` x `supersample` samples per pixel. The sample rays come from the
pixel-centre ray map by a first-order expansion r(u + du, v + dv) = r + du dr/du + dv dr/dv with
central differences, exact to O(1/f^2) for a sub-pixel offset. Per-pixel results are written by
adding the mean over the samples of (sample value - background) to the background, so the
boxes of neighbouring shapes may overlap without erasing each other.
"""

from __future__ import annotations

import math
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

EPS_DIR = 1e-12  # ray direction components below this are treated as parallel to a slab


# --- coarse nodes ---------------------------------------------------------------------------------


def coarse_node_uv(width: int, height: int, step: int) -> F64:
    """Pixel positions (ny, nx, 2) of the coarse nodes covering a width x height image (see module doc)."""
    nx = math.ceil(width / step) + 2
    ny = math.ceil(height / step) + 2
    u = (np.arange(nx) - 1 + 0.5) * step - 0.5
    v = (np.arange(ny) - 1 + 0.5) * step - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def upsample_nodes(
    values: NDArray[np.floating], step: int, width: int, height: int, contiguous: bool = True
) -> F32:
    """Bilinear interpolation of node values (ny, nx[, C]) to every pixel (height, width[, C]).

    With contiguous=False the result is a view into a slightly larger array (saves a copy; numpy
    and OpenCV accept row-strided arrays, but `reshape(-1)` of it would copy).
    """
    v = np.ascontiguousarray(values, dtype=np.float32)
    ny, nx = v.shape[:2]
    big = cv2.resize(v, (nx * step, ny * step), interpolation=cv2.INTER_LINEAR)
    view = big[step : step + height, step : step + width]
    return cast(F32, np.ascontiguousarray(view) if contiguous else view)


# --- patches --------------------------------------------------------------------------------------


def project_boxes(
    project: object,
    centres_cam: F64,
    width: int,
    height: int,
    margin_px: float = 2.0,
) -> tuple[I64, NDArray[np.bool_]]:
    """Pixel bounding boxes of point sets.

    `centres_cam` is (F, K, 3): K points in the camera frame bounding each of F shapes (points on
    the shape's outline). `project` is a camera's `project`. Returns boxes (F, 4) as inclusive
    (u0, v0, u1, v1) clipped to the image and a mask of shapes that are wholly in front of the
    camera and overlap the image.
    """
    f, k, _ = centres_cam.shape
    uv, front = project(centres_cam.reshape(-1, 3))  # type: ignore[operator]
    uv = uv.reshape(f, k, 2)
    front = front.reshape(f, k).all(axis=1) & (centres_cam[..., 2] > 0.01).all(axis=1)
    lo = np.floor(uv.min(axis=1) - margin_px)
    hi = np.ceil(uv.max(axis=1) + margin_px)
    ok = front & (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= width - 1) & (lo[:, 1] <= height - 1)
    lo = np.clip(np.nan_to_num(lo), 0, [width - 1, height - 1])
    hi = np.clip(np.nan_to_num(hi), 0, [width - 1, height - 1])
    boxes = np.concatenate([lo, hi], axis=1).astype(np.int64)
    return boxes, ok


def patch_pixels(boxes: I64) -> tuple[I64, I64, I64]:
    """All pixels of inclusive boxes (F, 4), flattened: (shape index, u, v), each (N,)."""
    if len(boxes) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    nx = boxes[:, 2] - boxes[:, 0] + 1
    ny = boxes[:, 3] - boxes[:, 1] + 1
    counts = nx * ny
    shape_idx = np.repeat(np.arange(len(boxes)), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    k = np.arange(int(counts.sum())) - start
    nxs = nx[shape_idx]
    u = boxes[shape_idx, 0] + k % nxs
    v = boxes[shape_idx, 1] + k // nxs
    return shape_idx, u, v


def subpixel_offsets(supersample: int) -> F64:
    """(S*S, 2) offsets (du, dv) of a regular S x S grid inside a pixel, centred on the pixel centre."""
    g = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(g, g)
    return np.stack([du.ravel(), dv.ravel()], axis=1)


def subpixel_rays(ray_map: F64, u: I64, v: I64, offsets: F64) -> F64:
    """Rays (3, N, S) through sub-pixel positions (u + du, v + dv) from the pixel-centre ray map.

    Component-first, so that later per-component arithmetic runs on contiguous arrays.
    """
    h, w, _ = ray_map.shape
    r = ray_map[v, u].T[:, :, None]
    if len(offsets) == 1 and not offsets.any():
        return np.ascontiguousarray(r)
    up, um = np.minimum(u + 1, w - 1), np.maximum(u - 1, 0)
    vp, vm = np.minimum(v + 1, h - 1), np.maximum(v - 1, 0)
    dr_du = ((ray_map[v, up] - ray_map[v, um]) / (up - um)[:, None]).T[:, :, None]
    dr_dv = ((ray_map[vp, u] - ray_map[vm, u]) / (vp - vm)[:, None]).T[:, :, None]
    return r + offsets[:, 0] * dr_du + offsets[:, 1] * dr_dv


def rotate(R: F64, d: F64) -> F64:
    """R d for component-first vectors d (3, ...)."""
    return (R @ d.reshape(3, -1)).reshape(d.shape)


def splat_mean(flat: F32, pixel_index: I64, sample_delta: F64) -> None:
    """flat[pixel] += mean over its samples of sample_delta (N, S); repeated pixels accumulate."""
    np.add.at(flat, pixel_index, sample_delta.mean(axis=1).astype(np.float32))


# --- geometry (component-first: c is (3,), d is (3, ...)) ------------------------------------------


def ray_plane_z(c: F64, d: F64, z: float) -> F64:
    """Ray parameter t where c + t d meets the plane z = const (inf where parallel)."""
    dz = d[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(dz) > EPS_DIR, (z - c[2]) / dz, np.inf)


def _slab(c: float, d: F64, lo: float, hi: float) -> tuple[F64, F64]:
    inv = 1.0 / np.where(np.abs(d) > EPS_DIR, d, EPS_DIR)
    a = (lo - c) * inv
    b = (hi - c) * inv
    return np.minimum(a, b), np.maximum(a, b)


def ray_box(
    c: F64, d: F64, half_x: float, half_y: float, thickness: float
) -> tuple[F64, NDArray[np.int8], NDArray[np.bool_]]:
    """Slab intersection with the box |x| <= half_x, |y| <= half_y, -thickness <= z <= 0.

    Returns the entry parameter t_near, the entry face (0: x side, 1: y side, 2: front z = -thickness)
    and a hit mask (entry in front of the origin).
    """
    x0, x1 = _slab(float(c[0]), d[0], -half_x, half_x)
    y0, y1 = _slab(float(c[1]), d[1], -half_y, half_y)
    z0, z1 = _slab(float(c[2]), d[2], -thickness, 0.0)
    t_xy = np.maximum(x0, y0)
    t_near = np.maximum(t_xy, z0)
    t_far = np.minimum(np.minimum(x1, y1), z1)
    face = np.where(z0 >= t_xy, 2, np.where(x0 >= y0, 0, 1)).astype(np.int8)
    hit = (t_near <= t_far) & (t_near > 0.0)
    return t_near, face, hit


def segment_hits_rect(
    px: F64, py: F64, ex: float, ey: float, half_x: float, half_y: float
) -> NDArray[np.bool_]:
    """Whether the 2D segment p + s e, s in [0, 1], meets the rectangle |x| <= half_x, |y| <= half_y."""
    sx0, sx1 = _slab_2d(px, ex, half_x)
    sy0, sy1 = _slab_2d(py, ey, half_y)
    s_in = np.maximum(sx0, sy0)
    s_out = np.minimum(sx1, sy1)
    return (s_in <= s_out) & (s_out >= 0.0) & (s_in <= 1.0)


def _slab_2d(p: F64, e: float, half: float) -> tuple[F64, F64]:
    if abs(e) > EPS_DIR:
        a = (-half - p) / e
        b = (half - p) / e
        return np.minimum(a, b), np.maximum(a, b)
    inside = np.abs(p) <= half  # parallel: the whole segment is in or out of this slab
    return np.where(inside, -np.inf, np.inf), np.where(inside, np.inf, -np.inf)


def radial_factor(phi: F64, amplitude: F64, phase: F64) -> F64:
    """1 + sum_k a_k cos((k + 2) phi + phase_k): an irregular outline r(phi) = r0 * factor.

    `amplitude` and `phase` are (3,) or (3, N) broadcasting against phi (N, S) as (3, N, 1).
    Harmonics start at 2 because harmonic 1 only shifts the centre of a near-circle.
    """
    a = np.asarray(amplitude, dtype=np.float64)
    p = np.asarray(phase, dtype=np.float64)
    if a.ndim == 2:
        a, p = a[..., None], p[..., None]
    out = np.ones_like(phi)
    for k in range(a.shape[0]):
        out += a[k] * np.cos((k + 2.0) * phi + p[k])
    return out


# --- image-space effects --------------------------------------------------------------------------


def line_kernel(streak_px: tuple[float, float], samples_per_px: int = 4) -> F32:
    """Normalised box kernel along a segment of vector streak_px centred on the kernel centre.

    Sample points along the segment are splatted bilinearly, so the kernel is smooth in the
    segment's length and direction (no jump when the blur crosses a whole pixel).
    """
    dx, dy = streak_px
    length = math.hypot(dx, dy)
    half = math.ceil(0.5 * max(abs(dx), abs(dy))) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), dtype=np.float64)
    n = max(2, math.ceil(length * samples_per_px))
    s = (np.arange(n) + 0.5) / n - 0.5  # midpoints of n equal parts: the box's variance, L^2 / 12
    x = half + s * dx
    y = half + s * dy
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    return (k / k.sum()).astype(np.float32)


def motion_blur(
    image: F32,
    streak_nodes: F64,
    node_uv: F64,
    node_step: int,
    step_px: float = 1.0,
    uniform_tol_px: float = 0.5,
) -> F32:
    """Blur each pixel along its motion streak: the mean of the image over u + s streak(u), |s| <= 1/2.

    `streak_nodes` (ny, nx, 2) is the streak on the image's coarse nodes `node_uv` (`coarse_node_uv`
    with `node_step`): the image displacement of the scene point seen there over the exposure. When
    it is the same everywhere (within `uniform_tol_px`), one convolution with a line kernel does it.
    Otherwise (rotation about the optical axis, perspective) the box is built by doubling:
    J_l(u) = (J_{l-1}(u) + J_{l-1}(u + streak / 2^l)) / 2 for l = 1..L averages 2^L samples spaced
    streak / 2^L; the first level also shifts by -streak (2^L - 1) / 2^(L+1) so the samples are
    centred on u. L = ceil(log2(max |streak| / step_px)), so samples are at most `step_px` apart and
    the cost is L + 1 remaps instead of one per sample. Each remap's map u + s streak(u) is bilinear
    in the node values, so it is built on the nodes and upsampled like every smooth field.
    """
    length = np.hypot(streak_nodes[..., 0], streak_nodes[..., 1])
    max_len = float(length.max()) if length.size else 0.0
    if max_len < 0.25:
        return image
    mean = streak_nodes.reshape(-1, 2).mean(axis=0)
    if float(np.abs(streak_nodes - mean).max()) <= uniform_tol_px:
        kernel = line_kernel((float(mean[0]), float(mean[1])))
        return cast(F32, cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT))
    h, w = image.shape[:2]
    levels = max(1, math.ceil(math.log2(max(max_len / step_px, 1.0001))))
    k = 2**levels
    centre = -(k - 1) / (2 * k)

    def shifted(img: F32, s: float) -> F32:
        m = upsample_nodes(node_uv + s * streak_nodes, node_step, w, h, contiguous=False)
        return cast(F32, cv2.remap(img, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))

    j = cast(F32, cv2.addWeighted(shifted(image, centre), 0.5, shifted(image, centre + 0.5), 0.5, 0.0))
    for level in range(2, levels + 1):
        j = cast(F32, cv2.addWeighted(j, 0.5, shifted(j, 1.0 / 2**level), 0.5, 0.0))
    return j


def gamma_lut(gamma: float, adc_bits: int) -> NDArray[np.uint8]:
    """ADC code (0 .. 2^bits - 1, linear) -> 8-bit display value through v = 255 x^(1/gamma).

    Entry k holds the value at code k + 1/2, so indexing with truncated float codes rounds.
    """
    x = np.minimum((np.arange(2**adc_bits, dtype=np.float64) + 0.5) / (2**adc_bits - 1), 1.0)
    return np.clip(np.rint(255.0 * x ** (1.0 / gamma)), 0, 255).astype(np.uint8)
