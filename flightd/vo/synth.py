"""Synthetic RGB-D sequences for visual odometry: a procedurally textured box room, a vectorised
ray-cast renderer and drone-like camera trajectories (pure numpy / OpenCV; no I/O, no clocks).

Frames:
- World: local NED of the room (x north, y east, z down), as the daemon's world frame. The room is
  the box 0 <= x <= Lx, 0 <= y <= Ly, -H <= z <= 0: the floor is z = 0, the ceiling z = -H.
- Body: FRD (x forward, y right, z down); body attitude (roll, pitch, yaw) is Z-Y-X as in
  `flightd.vo.poses`.
- Camera: optical (x right, y down, z forward). `T_body_cam_forward()` mounts it looking along body
  x, so T_world_cam = T_world_body @ T_body_cam_forward(). A level body with yaw 0 looks north.
- Depth: z-depth along the optical axis in millimetres (7-Scenes convention), uint16, 65535 invalid.

Rendering. Every pixel's ray is d_cam = K^-1 (u, v, 1), kept with d_cam.z = 1 so that the ray
parameter t of a hit is directly its z-depth. Rays are rotated into the world and intersected with
the room (for each axis the exit slab, t = (bound - o) / d) and with each obstacle box (slab test,
only inside the box's projected bounding rectangle). The hit point's two in-plane world coordinates
index that face's texture tile in one baked atlas, sampled bilinearly with one `cv2.remap`.

Textures are baked once per scene from its seed: multi-octave value noise plus random rectangles,
discs and lines in colour, drawn anti-aliased, with a per-face brightness (a crude fixed lighting).
The texel size (default 5 mm) and the finest content (about 2 cm) are chosen so that features stay
trackable from 1 m (a texel is about 3 pixels at f = 585) to 4 m (about one pixel), without a
mip-map: nothing in the texture is finer than the pixel footprint at that range.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.vo.dataset import DEPTH_INVALID_MM, Intrinsics, RgbdFrame
from flightd.vo.poses import quat_from_euler, quat_to_matrix

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

__all__ = [
    "Box",
    "DepthNoise",
    "RoomScene",
    "T_body_cam_forward",
    "T_world_cam_from_body",
    "TextureParams",
    "random_trajectory",
    "render_sequence",
    "waypoint_trajectory",
]

GRAVITY_MPS2 = 9.80665
ATLAS_MAX_WIDTH_PX = 8192  # shelf-packing width of the texture atlas; cv2.remap needs < 32767
TILE_PAD_PX = 2  # replicated border around each tile so bilinear taps never read a neighbour tile
EPS_DIR = 1e-9  # ray components below this are nudged so 1/d stays finite


def T_body_cam_forward() -> F64:
    """T_body_cam of a forward-looking camera on an FRD body: cam z = body x, cam x = body y, cam y = body z."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return T


def T_world_cam_from_body(
    p_world_m: ArrayLike, roll_rad: float, pitch_rad: float, yaw_rad: float, T_body_cam: F64 | None = None
) -> F64:
    """T_world_cam = T_world_body(p, roll, pitch, yaw) @ T_body_cam (forward camera by default)."""
    T_world_body = np.eye(4)
    T_world_body[:3, :3] = quat_to_matrix(quat_from_euler(roll_rad, pitch_rad, yaw_rad))
    T_world_body[:3, 3] = np.asarray(p_world_m, dtype=np.float64).reshape(3)
    return T_world_body @ (T_body_cam_forward() if T_body_cam is None else T_body_cam)


@dataclass(frozen=True, slots=True)
class Box:
    """Axis-aligned obstacle in world NED metres (a crate on the floor or a floor-to-ceiling pillar)."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def distance_m(self, p_m: F64) -> tuple[float, F64]:
        """(distance from p to the box surface, outward unit normal); distance 0 inside."""
        lo, hi = np.asarray(self.min_m), np.asarray(self.max_m)
        q = np.clip(p_m, lo, hi)
        diff = p_m - q
        dist = float(np.linalg.norm(diff))
        if dist < 1e-9:
            return 0.0, np.zeros(3)
        return dist, diff / dist


@dataclass(frozen=True, slots=True)
class TextureParams:
    """Procedural texture content; sizes in metres of world surface."""

    texel_m: float = 0.005
    noise_cells_m: tuple[float, ...] = (1.0, 0.4, 0.16, 0.06, 0.025)  # value-noise octave cell sizes
    noise_amplitude: float = 0.35  # of full scale, summed over octaves (weights fall with cell size)
    shapes_per_m2: float = 30.0  # rectangles + discs + lines per square metre
    shape_size_range_m: tuple[float, float] = (0.025, 0.35)  # log-uniform
    line_width_range_m: tuple[float, float] = (0.008, 0.03)


@dataclass(frozen=True, slots=True)
class DepthNoise:
    """Kinect-like depth noise: sigma = sigma_mm_at_1m * z_m^2, plus random dropouts (65535)."""

    seed: int = 0
    sigma_mm_at_1m: float = 0.0
    invalid_fraction: float = 0.0


@dataclass(frozen=True, slots=True)
class _Face:
    axis: int  # normal axis 0, 1, 2
    u_axis: int
    v_axis: int
    u0_m: float  # world coordinate of the tile's texel-0 edge along u_axis
    v0_m: float
    width_px: int
    height_px: int
    brightness: float


_INPLANE = {0: (1, 2), 1: (0, 2), 2: (0, 1)}
# Fixed lighting: ceiling brightest, floor medium, walls by orientation (an overhead light, no shadows).
_ROOM_BRIGHTNESS = {(0, 0): 0.80, (0, 1): 0.72, (1, 0): 0.86, (1, 1): 0.76, (2, 0): 1.0, (2, 1): 0.88}


class RoomScene:
    """An axis-aligned textured room with a few obstacle boxes, rendered by ray casting.

    Everything (obstacle layout, textures) is a function of `seed` and the parameters only.
    Obstacles keep 1 m from the walls and from each other; those that find no such spot are left
    out and counted in `boxes_not_placed`.
    """

    def __init__(
        self,
        seed: int,
        size_m: tuple[float, float, float] = (8.0, 6.0, 3.0),
        texture: TextureParams | None = None,
        *,
        n_crates: int = 2,
        n_pillars: int = 1,
        boxes: Sequence[Box] | None = None,
    ) -> None:
        self.seed = seed
        self.size_m = tuple(float(s) for s in size_m)
        if len(self.size_m) != 3 or min(self.size_m) <= 0.5:
            raise ValueError(f"RoomScene: size_m must be three lengths > 0.5 m, is {size_m}")
        self.texture = texture if texture is not None else TextureParams()
        self.room_min_m = np.array([0.0, 0.0, -self.size_m[2]])
        self.room_max_m = np.array([self.size_m[0], self.size_m[1], 0.0])
        rng = np.random.default_rng([seed, 1])
        self.boxes_not_placed = 0  # requested obstacles that found no free spot (small rooms)
        self.boxes: tuple[Box, ...] = (
            tuple(boxes) if boxes is not None else self._place_boxes(rng, n_crates, n_pillars)
        )
        self._faces: list[_Face] = []
        self._build_faces()
        self._atlas, self._tile_offsets = self._bake(np.random.default_rng([seed, 2]))
        self._face_axis = np.array([f.axis for f in self._faces], dtype=np.int8)
        inv_texel = 1.0 / self.texture.texel_m
        # map_x = U / texel + (tile_x - u0 / texel): one multiply-add per pixel and one lookup per face
        self._lut_x = np.array(
            [
                ox - f.u0_m * inv_texel - 0.5
                for f, (ox, _) in zip(self._faces, self._tile_offsets, strict=True)
            ],
            np.float32,
        )
        self._lut_y = np.array(
            [
                oy - f.v0_m * inv_texel - 0.5
                for f, (_, oy) in zip(self._faces, self._tile_offsets, strict=True)
            ],
            np.float32,
        )
        self._ray_cache: dict[Intrinsics, F32] = {}

    # -- layout ----------------------------------------------------------------------------------

    def _place_boxes(self, rng: np.random.Generator, n_crates: int, n_pillars: int) -> tuple[Box, ...]:
        Lx, Ly, H = self.size_m
        out: list[Box] = []
        clearance_m = 1.0  # from walls and between obstacles, so trajectories have room to pass
        for k in range(n_crates + n_pillars):
            pillar = k >= n_crates
            for _ in range(200):
                sx, sy = rng.uniform(0.25, 0.45, 2) if pillar else rng.uniform(0.4, 1.2, 2)
                h = H if pillar else float(rng.uniform(0.4, 1.2))
                if Lx - clearance_m - sx <= clearance_m or Ly - clearance_m - sy <= clearance_m:
                    continue  # does not fit with clearance in this room
                x0 = rng.uniform(clearance_m, Lx - clearance_m - sx)
                y0 = rng.uniform(clearance_m, Ly - clearance_m - sy)
                cand = Box((float(x0), float(y0), -h), (float(x0 + sx), float(y0 + sy), 0.0))
                if all(_boxes_apart(cand, b, clearance_m) for b in out):
                    out.append(cand)
                    break
            else:
                self.boxes_not_placed += 1
        return tuple(out)

    def _build_faces(self) -> None:
        self._faces.extend(
            _box_faces(
                self.room_min_m,
                self.room_max_m,
                self.texel_m,
                lambda axis, side: _ROOM_BRIGHTNESS[(axis, side)],
            )
        )
        for b in self.boxes:
            self._faces.extend(
                _box_faces(
                    b.min_m,
                    b.max_m,
                    self.texel_m,
                    lambda axis, side: 0.95 if axis == 2 else 0.7 + 0.08 * (axis + side),
                )
            )

    @property
    def texel_m(self) -> float:
        return self.texture.texel_m

    # -- textures --------------------------------------------------------------------------------

    def _bake(self, rng: np.random.Generator) -> tuple[NDArray[np.uint8], list[tuple[int, int]]]:
        """Bake every face's texture and shelf-pack the tiles (with replicated padding) into one atlas."""
        tiles = [_make_texture(rng, f.width_px, f.height_px, self.texture, f.brightness) for f in self._faces]
        p = TILE_PAD_PX
        offsets: list[tuple[int, int]] = [(0, 0)] * len(tiles)
        order = sorted(range(len(tiles)), key=lambda i: -tiles[i].shape[0])
        x = y = shelf_h = 0
        for i in order:
            h, w = tiles[i].shape[:2]
            if x + w + 2 * p > ATLAS_MAX_WIDTH_PX and x > 0:
                x, y, shelf_h = 0, y + shelf_h, 0
            offsets[i] = (x + p, y + p)
            x += w + 2 * p
            shelf_h = max(shelf_h, h + 2 * p)
        width = max(ox + tiles[i].shape[1] + p for i, (ox, _) in enumerate(offsets))
        height = y + shelf_h
        if width >= 32767 or height >= 32767:
            raise ValueError(f"RoomScene: texture atlas {width}x{height} too large; raise texture.texel_m")
        atlas = np.zeros((height, width, 3), np.uint8)
        for tile, (ox, oy) in zip(tiles, offsets, strict=True):
            padded = cv2.copyMakeBorder(tile, p, p, p, p, cv2.BORDER_REPLICATE)
            atlas[oy - p : oy + tile.shape[0] + p, ox - p : ox + tile.shape[1] + p] = padded
        return atlas, offsets

    @property
    def atlas(self) -> NDArray[np.uint8]:
        """The baked RGB texture atlas (read-only view, for inspection)."""
        v = self._atlas.view()
        v.flags.writeable = False
        return v

    # -- queries ---------------------------------------------------------------------------------

    def clearance_m(self, p_world_m: ArrayLike) -> float:
        """Distance from a point to the nearest wall, floor, ceiling or obstacle (negative outside the room, 0 inside a box)."""
        p = np.asarray(p_world_m, dtype=np.float64)
        d = float(min(np.min(p - self.room_min_m), np.min(self.room_max_m - p)))
        for b in self.boxes:
            d = min(d, b.distance_m(p)[0])
        return d

    # -- rendering -------------------------------------------------------------------------------

    def _rays_cam(self, intr: Intrinsics) -> F32:
        rays = self._ray_cache.get(intr)
        if rays is None:
            u = (np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx
            v = (np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy
            uu, vv = np.meshgrid(u, v)
            rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)]).astype(np.float32)  # (3, N), z = 1
            self._ray_cache[intr] = rays
        return rays

    def render(
        self,
        T_world_cam: ArrayLike,
        intrinsics: Intrinsics,
        *,
        gain: float = 1.0,
        depth_noise: DepthNoise | None = None,
        noise_key: int = 0,
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
        """(colour uint8 RGB (H,W,3), z-depth uint16 mm (H,W)) seen from T_world_cam.

        `gain` scales brightness (saturating). With `depth_noise`, noise and dropouts come from a
        generator seeded with (depth_noise.seed, noise_key): the same key gives the same noise.
        The camera must be inside the room and outside every box; elsewhere the image is
        meaningless but finite (pixels without a hit get depth 65535 and black).
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        W, H = intrinsics.width, intrinsics.height
        R = T[:3, :3].astype(np.float32)
        o = T[:3, 3]
        d = R @ self._rays_cam(intrinsics)  # (3, N) world directions, t = z-depth
        d[np.abs(d) < EPS_DIR] = EPS_DIR
        inv = np.float32(1.0) / d

        # Room: exit through the slab each component points at; the first exit wins.
        lo, hi = self.room_min_m, self.room_max_m
        t = np.full(d.shape[1], np.inf, np.float32)
        face = np.zeros(d.shape[1], np.int16)
        for a in range(3):
            pos = d[a] > 0
            t_a = (np.where(pos, np.float32(hi[a] - o[a]), np.float32(lo[a] - o[a])) * inv[a]).astype(
                np.float32, copy=False
            )
            closer = t_a < t
            t = np.where(closer, t_a, t)
            face = np.where(closer, (2 * a + pos).astype(np.int16), face)

        for k, b in enumerate(self.boxes):
            self._hit_box(b, 6 + 6 * k, T, intrinsics, o, d, inv, t, face)

        # Texture lookup: in-plane world coordinates (U, V) of the hit, by the face's normal axis.
        P0, P1, P2 = (np.float32(o[a]) + t * d[a] for a in range(3))
        na = self._face_axis[face]
        U = np.where(na == 0, P1, P0)
        V = np.where(na == 2, P1, P2)
        inv_texel = np.float32(1.0 / self.texel_m)
        map_x = (U * inv_texel + self._lut_x[face]).reshape(H, W)
        map_y = (V * inv_texel + self._lut_y[face]).reshape(H, W)
        color = cv2.remap(self._atlas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if gain != 1.0:
            color = cv2.convertScaleAbs(color, alpha=gain)

        depth_m = t.reshape(H, W)
        valid = np.isfinite(depth_m) & (depth_m > 0)
        if depth_noise is not None and (depth_noise.sigma_mm_at_1m > 0 or depth_noise.invalid_fraction > 0):
            rng = np.random.default_rng([depth_noise.seed, noise_key])
            depth_mm_f = depth_m * np.float32(1000.0)
            if depth_noise.sigma_mm_at_1m > 0:
                depth_mm_f = depth_mm_f + rng.standard_normal(depth_m.shape, np.float32) * (
                    np.float32(depth_noise.sigma_mm_at_1m) * depth_m * depth_m
                )
            if depth_noise.invalid_fraction > 0:
                valid &= rng.random(depth_m.shape, np.float32) >= depth_noise.invalid_fraction
        else:
            depth_mm_f = depth_m * np.float32(1000.0)
        # Codes 1..65534 only: 0 and 65535 mean invalid in 7-Scenes.
        valid &= (depth_mm_f >= 0.5) & (depth_mm_f < DEPTH_INVALID_MM - 0.5)
        depth_mm = np.where(valid, np.rint(depth_mm_f), np.float32(DEPTH_INVALID_MM)).astype(np.uint16)
        no_hit = ~np.isfinite(depth_m)
        if no_hit.any():
            color[no_hit] = 0
        return cast(NDArray[np.uint8], color), depth_mm

    def _hit_box(
        self,
        b: Box,
        face0: int,
        T: F64,
        intr: Intrinsics,
        o: F64,
        d: F32,
        inv: F32,
        t: F32,
        face: NDArray[np.int16],
    ) -> None:
        """Slab test against box b inside its projected pixel rectangle; updates t and face in place."""
        idx = _box_pixels(b, T, intr)
        if idx is not None and idx.size == 0:
            return
        ds = d if idx is None else d[:, idx]
        invs = inv if idx is None else inv[:, idx]
        t_near = np.full(ds.shape[1], -np.inf, np.float32)
        t_far = np.full(ds.shape[1], np.inf, np.float32)
        f = np.zeros(ds.shape[1], np.int16)
        for a in range(3):
            t1 = (np.float32(b.min_m[a] - o[a]) * invs[a]).astype(np.float32, copy=False)
            t2 = (np.float32(b.max_m[a] - o[a]) * invs[a]).astype(np.float32, copy=False)
            neg = ds[a] < 0
            tn = np.where(neg, t2, t1)  # entering slab: the min face if moving +, the max face if moving -
            tf = np.where(neg, t1, t2)
            enter = tn > t_near
            t_near = np.where(enter, tn, t_near)
            f = np.where(enter, (face0 + 2 * a + neg).astype(np.int16), f)
            np.minimum(t_far, tf, out=t_far)
        ts = t if idx is None else t[idx]
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < ts)
        if idx is None:
            t[hit] = t_near[hit]
            face[hit] = f[hit]
        else:
            sel = idx[hit]
            t[sel] = t_near[hit]
            face[sel] = f[hit]


def _px(length_m: float, texel_m: float) -> int:
    return max(2, math.ceil(length_m / texel_m))


def _box_faces(lo_m: Any, hi_m: Any, texel_m: float, brightness: Callable[[int, int], float]) -> list[_Face]:
    """The six axis-aligned faces of the box [lo_m, hi_m], each textured from its low corner."""
    lo, hi = np.asarray(lo_m), np.asarray(hi_m)
    faces = []
    for axis in range(3):
        u, v = _INPLANE[axis]
        for side in (0, 1):
            w_px, h_px = _px(hi[u] - lo[u], texel_m), _px(hi[v] - lo[v], texel_m)
            faces.append(_Face(axis, u, v, lo[u], lo[v], w_px, h_px, brightness(axis, side)))
    return faces


def _boxes_apart(a: Box, b: Box, gap_m: float) -> bool:
    return any(a.min_m[i] > b.max_m[i] + gap_m or b.min_m[i] > a.max_m[i] + gap_m for i in range(2))


def _box_pixels(b: Box, T_world_cam: F64, intr: Intrinsics) -> NDArray[np.int64] | None:
    """Flat pixel indices of the box's projected bounding rectangle; None = test the whole image."""
    corners = np.array(
        [
            [x, y, z, 1.0]
            for x in (b.min_m[0], b.max_m[0])
            for y in (b.min_m[1], b.max_m[1])
            for z in (b.min_m[2], b.max_m[2])
        ]
    )
    T_cam_world = np.linalg.inv(T_world_cam)
    pc = (T_cam_world @ corners.T)[:3]
    if np.any(pc[2] <= 1e-3):
        # A corner behind the camera: the projection wraps, so fall back to every pixel.
        return None if np.any(pc[2] > 1e-3) else np.empty(0, np.int64)
    u = intr.fx * pc[0] / pc[2] + intr.cx
    v = intr.fy * pc[1] / pc[2] + intr.cy
    u0, u1 = max(0, math.floor(u.min())), min(intr.width - 1, math.ceil(u.max()))
    v0, v1 = max(0, math.floor(v.min())), min(intr.height - 1, math.ceil(v.max()))
    if u0 > u1 or v0 > v1:
        return np.empty(0, np.int64)
    rows = np.arange(v0, v1 + 1, dtype=np.int64)[:, None] * intr.width
    return (rows + np.arange(u0, u1 + 1, dtype=np.int64)[None, :]).ravel()


def _make_texture(
    rng: np.random.Generator, width_px: int, height_px: int, p: TextureParams, brightness: float
) -> NDArray[np.uint8]:
    """One face's RGB texture: coloured value noise plus anti-aliased rectangles, discs and lines."""
    texel = p.texel_m
    base = rng.uniform(0.3, 0.7, 3)
    weights = np.linspace(1.0, 0.5, len(p.noise_cells_m))
    weights *= p.noise_amplitude / weights.sum()
    # Sum the octaves on the finest octave's lattice (1/cell^2 of the texels), then upsample once:
    # the full-resolution work is a single uint8 resize.
    fine_px = max(2.0, min(p.noise_cells_m) / texel)
    fw, fh = math.ceil(width_px / fine_px) + 2, math.ceil(height_px / fine_px) + 2
    acc = np.empty((fh, fw, 3), np.float32)
    acc[:] = base
    for cell_m, w in zip(p.noise_cells_m, weights, strict=True):
        ratio = max(1.0, max(2.0, cell_m / texel) / fine_px)  # lattice spacing in fine cells
        gw, gh = math.ceil(fw / ratio) + 2, math.ceil(fh / ratio) + 2
        grid = rng.uniform(-1.0, 1.0, (gh, gw, 3)).astype(np.float32)
        big = cv2.resize(grid, (round(gw * ratio), round(gh * ratio)), interpolation=cv2.INTER_CUBIC)
        acc += w * big[:fh, :fw]
    lattice = np.clip(acc * 255.0, 0, 255).astype(np.uint8)
    full = cv2.resize(lattice, (round(fw * fine_px), round(fh * fine_px)), interpolation=cv2.INTER_CUBIC)
    canvas = np.ascontiguousarray(full[:height_px, :width_px])

    area_m2 = width_px * height_px * texel * texel
    n_shapes = rng.poisson(p.shapes_per_m2 * area_m2)
    smin, smax = p.shape_size_range_m
    shift = 4  # cv2 sub-pixel drawing bits: positions in 1/16 texel
    scale = 1 << shift
    for _ in range(n_shapes):
        kind = rng.integers(0, 4)
        size_px = math.exp(rng.uniform(math.log(smin), math.log(smax))) / texel
        cx, cy = rng.uniform(0, width_px), rng.uniform(0, height_px)
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        if kind == 0 or kind == 1:  # filled rotated rectangle (corners for FAST/ORB)
            ang = rng.uniform(0, math.pi)
            aspect = rng.uniform(0.3, 1.0)
            hw, hh = 0.5 * size_px, 0.5 * size_px * aspect
            ca, sa = math.cos(ang), math.sin(ang)
            pts = np.array(
                [
                    [cx + ca * x - sa * y, cy + sa * x + ca * y]
                    for x, y in ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))
                ]
            )
            cv2.fillPoly(canvas, [np.round(pts * scale).astype(np.int32)], colour, cv2.LINE_AA, shift)
        elif kind == 2:  # disc (blobs)
            cv2.circle(
                canvas,
                (round(cx * scale), round(cy * scale)),
                max(1, round(0.5 * size_px * scale)),
                colour,
                -1,
                cv2.LINE_AA,
                shift,
            )
        else:  # line segment
            ang = rng.uniform(0, math.pi)
            dx, dy = 0.5 * size_px * math.cos(ang), 0.5 * size_px * math.sin(ang)
            lw = max(1, round(rng.uniform(*p.line_width_range_m) / texel))
            cv2.line(
                canvas,
                (round((cx - dx) * scale), round((cy - dy) * scale)),
                (round((cx + dx) * scale), round((cy + dy) * scale)),
                colour,
                lw,
                cv2.LINE_AA,
                shift,
            )
    if brightness != 1.0:
        canvas = cv2.convertScaleAbs(canvas, alpha=brightness)
    return canvas


# -- trajectories --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Bounds:
    lo_m: F64
    hi_m: F64
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    def clearance_m(self, p: F64) -> float:
        d = float(min(np.min(p - self.lo_m), np.min(self.hi_m - p)))
        for b in self.boxes:
            d = min(d, b.distance_m(p)[0])
        return d


def random_trajectory(
    rng: np.random.Generator,
    n_frames: int,
    fps: float,
    speed_range_mps: tuple[float, float] = (0.2, 1.2),
    yaw_rate_range_radps: tuple[float, float] = (-0.6, 0.6),
    *,
    scene: RoomScene | None = None,
    bounds_min_m: ArrayLike | None = None,
    bounds_max_m: ArrayLike | None = None,
    margin_m: float = 0.5,
    accel_sigma_mps2: float = 0.6,
    accel_tau_s: float = 1.5,
    vertical_scale: float = 0.3,
    max_tilt_rad: float = math.radians(12.0),
    max_attempts: int = 50,
) -> F64:
    """(N,4,4) T_world_cam of a smooth drone-like flight inside the room with `margin_m` clearance.

    Motion: velocity integrates a smoothed random acceleration (Ornstein-Uhlenbeck, time constant
    `accel_tau_s`; vertical part scaled by `vertical_scale`), a pull of |v| toward a slowly wandering
    target speed in `speed_range_mps`, and a repulsion that starts a braking distance before the
    margin of every wall and obstacle. Yaw integrates a smoothed random yaw rate clipped to
    `yaw_rate_range_radps`; roll and pitch follow the horizontal acceleration like a multirotor
    (pitch = -atan(a_fwd / g), roll = atan(a_right / g), clipped to `max_tilt_rad`). Obstacles come
    from `scene`, the bounds from `scene` or `bounds_min_m`/`bounds_max_m` (world NED). A draw
    that violates the margin is redrawn (deterministic under `rng`); RuntimeError after
    `max_attempts`.
    """
    if n_frames < 1 or not fps > 0:
        raise ValueError(f"random_trajectory: need n_frames >= 1 and fps > 0, got {n_frames}, {fps}")
    vmin, vmax = speed_range_mps
    if not 0 <= vmin <= vmax or vmax <= 0:
        raise ValueError(
            f"random_trajectory: speed_range_mps must satisfy 0 <= min <= max, max > 0; is {speed_range_mps}"
        )
    if scene is not None:
        bounds = _Bounds(scene.room_min_m.copy(), scene.room_max_m.copy(), scene.boxes)
    elif bounds_min_m is not None and bounds_max_m is not None:
        bounds = _Bounds(np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float))
    else:
        raise ValueError("random_trajectory: give scene or bounds_min_m and bounds_max_m")
    if np.any(bounds.hi_m - bounds.lo_m <= 2 * margin_m):
        raise ValueError(
            f"random_trajectory: bounds {bounds.lo_m}..{bounds.hi_m} leave no room for margin {margin_m} m"
        )
    for _ in range(max_attempts):
        out = _try_random_flight(
            rng,
            n_frames,
            1.0 / fps,
            bounds,
            vmin,
            vmax,
            yaw_rate_range_radps,
            margin_m,
            accel_sigma_mps2,
            accel_tau_s,
            vertical_scale,
            max_tilt_rad,
        )
        if out is not None:
            return out
    raise RuntimeError(f"random_trajectory: no flight kept {margin_m} m clearance in {max_attempts} attempts")


def _try_random_flight(
    rng: np.random.Generator,
    n: int,
    dt: float,
    bounds: _Bounds,
    vmin: float,
    vmax: float,
    yaw_rate_range: tuple[float, float],
    margin_m: float,
    sigma: float,
    tau: float,
    vscale: float,
    max_tilt: float,
) -> F64 | None:
    # Start at a random point with twice the margin, at drone-ish altitude in the middle of the room height.
    for _ in range(1000):
        p = rng.uniform(bounds.lo_m + 2 * margin_m, bounds.hi_m - 2 * margin_m)
        if bounds.clearance_m(p) >= 2 * margin_m:
            break
    else:
        return None
    heading = rng.uniform(-math.pi, math.pi)
    speed_target = rng.uniform(vmin, vmax)
    v = speed_target * np.array([math.cos(heading), math.sin(heading), 0.0])
    yaw = heading + rng.uniform(-0.5, 0.5)
    yr_lo, yr_hi = yaw_rate_range
    yaw_rate = rng.uniform(yr_lo, yr_hi)
    a_ou = np.zeros(3)
    a_filt = np.zeros(3)
    k_rep = 1.5  # m/s^2 of push at the margin (times the approach-speed factor)
    k_speed = 1.0  # 1/s, pull of |v| to the target speed
    c_decay = math.exp(-dt / tau)
    c_noise = sigma * math.sqrt(1.0 - c_decay * c_decay)
    axis_scale = np.array([1.0, 1.0, vscale])
    out = np.empty((n, 4, 4))
    for k in range(n):
        # Tilt from the (smoothed) commanded horizontal acceleration, in the yawed frame.
        a_fwd = a_filt[0] * math.cos(yaw) + a_filt[1] * math.sin(yaw)
        a_right = -a_filt[0] * math.sin(yaw) + a_filt[1] * math.cos(yaw)
        pitch = float(np.clip(-math.atan2(a_fwd, GRAVITY_MPS2), -max_tilt, max_tilt))
        roll = float(np.clip(math.atan2(a_right, GRAVITY_MPS2), -max_tilt, max_tilt))
        out[k] = T_world_cam_from_body(p, roll, pitch, yaw)
        if bounds.clearance_m(p) < margin_m:
            return None

        a_ou = c_decay * a_ou + c_noise * rng.standard_normal(3) * axis_scale
        a = a_ou.copy()
        speed = float(np.linalg.norm(v))
        if speed > 1e-6:
            a += k_speed * (speed_target - speed) * v / speed
        brake_m = max(
            0.7, vmax * vmax / k_rep
        )  # repulsion starts twice the braking distance outside the margin
        for axis in range(3):
            for sign, dist in ((1.0, p[axis] - bounds.lo_m[axis]), (-1.0, bounds.hi_m[axis] - p[axis])):
                gap = dist - margin_m
                if gap < brake_m:
                    a[axis] += (
                        sign
                        * k_rep
                        * (1.0 - max(gap, 0.0) / brake_m)
                        * (1.0 + 2.0 * max(0.0, -sign * v[axis]))
                    )
        for b in bounds.boxes:
            dist, normal = b.distance_m(p)
            gap = dist - margin_m
            if gap < brake_m:
                v_in = max(0.0, -float(normal @ v))
                a += normal * k_rep * (1.0 - max(gap, 0.0) / brake_m) * (1.0 + 2.0 * v_in)
        a_filt += (a - a_filt) * min(1.0, dt / 0.3)  # attitude follows the command with ~0.3 s lag
        v = v + a * dt
        speed = float(np.linalg.norm(v))
        if speed > vmax:
            v *= vmax / speed
        p = p + v * dt

        if rng.random() < dt / 3.0:  # new target speed every ~3 s
            speed_target = rng.uniform(vmin, vmax)
        yaw_rate = float(
            np.clip(yaw_rate + rng.normal(0.0, 0.8) * math.sqrt(dt) - yaw_rate * dt / 2.0, yr_lo, yr_hi)
        )
        yaw = math.remainder(yaw + yaw_rate * dt, 2 * math.pi)
    return out


def waypoint_trajectory(
    waypoints_world_m: ArrayLike,
    speed_mps: float,
    fps: float,
    yaw_mode: str = "path",
    *,
    yaw_rad: float = 0.0,
    max_yaw_rate_radps: float = 1.5,
) -> F64:
    """(N,4,4) T_world_cam flying the polyline `waypoints_world_m` (K,3 NED) at constant speed, level.

    Frames are sampled every 1/fps s from the first waypoint; the last frame is the last waypoint.
    yaw_mode "path": face the horizontal direction of travel, turning at most `max_yaw_rate_radps`
    (the camera starts facing the first horizontal segment; vertical segments keep the yaw);
    "fixed": constant `yaw_rad`.
    """
    wps = np.asarray(waypoints_world_m, dtype=np.float64)
    if wps.ndim != 2 or wps.shape[1] != 3 or len(wps) < 2:
        raise ValueError(f"waypoint_trajectory: need (K>=2, 3) waypoints, got shape {wps.shape}")
    if not speed_mps > 0 or not fps > 0:
        raise ValueError(f"waypoint_trajectory: speed_mps and fps must be > 0, are {speed_mps}, {fps}")
    if yaw_mode not in ("path", "fixed"):
        raise ValueError(f"waypoint_trajectory: yaw_mode must be 'path' or 'fixed', is {yaw_mode!r}")
    seg = np.diff(wps, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    if total <= 0:
        raise ValueError("waypoint_trajectory: waypoints do not move")
    step_m = speed_mps / fps
    s = np.arange(0.0, total, step_m)
    if total - s[-1] > 1e-9:
        s = np.append(s, total)
    p = np.stack([np.interp(s, cum, wps[:, a]) for a in range(3)], axis=1)
    seg_idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)

    horiz = [math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 1e-9 else None for d in seg]
    first = next((h for h in horiz if h is not None), yaw_rad)
    yaw = first if yaw_mode == "path" else yaw_rad
    max_step = max_yaw_rate_radps / fps
    out = np.empty((len(s), 4, 4))
    for k in range(len(s)):
        if yaw_mode == "path":
            want = horiz[seg_idx[k]]
            if want is not None:
                yaw += float(np.clip(math.remainder(want - yaw, 2 * math.pi), -max_step, max_step))
        out[k] = T_world_cam_from_body(p[k], 0.0, 0.0, yaw)
    return out


def render_sequence(
    scene: RoomScene,
    poses: ArrayLike,
    intrinsics: Intrinsics,
    *,
    gain: float = 1.0,
    depth_noise: DepthNoise | None = None,
) -> Iterator[RgbdFrame]:
    """Lazily render each pose as an RgbdFrame (index = position; depth noise keyed by it)."""
    Ts = np.asarray(poses, dtype=np.float64)
    for i, T in enumerate(Ts):
        color, depth = scene.render(T, intrinsics, gain=gain, depth_noise=depth_noise, noise_key=i)
        yield RgbdFrame(i, color, depth, T.copy())
