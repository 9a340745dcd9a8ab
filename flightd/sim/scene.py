"""Simulated scene of the peg-in-hole task: a whiteboard wall with target blocks and hole-like distractors,
rendered as RGB frames through the Kannala-Brandt lens and as ToF point clouds (pure; no sockets, no clocks).

A frame is a function of (config, seed, pose, velocity, exposure, time) only: the layout (target
blocks, distractors, wall texture) is drawn once from `seed`; per-frame noise comes from a
generator seeded with (seed, t_s), so rendering the same instant twice gives the same frame, in
any call order.

Frames (see also `flightd.msgs`):
- World: local NED (x north, y east, z down). Poses are 4x4 homogeneous transforms T_a_b mapping
  points in frame b to frame a: p_a = T_a_b p_b. `render_rgb(T_world_cam)` takes the RGB camera's
  optical frame (x right, y down, z forward) in the world; `render_tof(T_world_tof)` the ToF's.
- Wall frame W: origin `wall.origin_ned_m` on the wall surface, x_W right and y_W down as seen by
  someone facing the wall, z_W into the wall (the facing direction `wall.facing_yaw_deg`). W is
  thus the optical frame of a camera squarely facing the wall: such a camera has R_W_cam = I. The
  wall is z_W = 0; the target block is proud of it, -thickness <= z_W <= 0. Positions on the wall
  in the config (`*_m` pairs) are (x_W, y_W): metres right of and below the origin.
- Velocities: `v_cam_world_mps` is the camera's velocity in world NED; `w_cam_radps` its angular
  velocity expressed in the camera frame.

RGB image formation (one luminance channel; the scene is achromatic, colour only from white balance):
    D(p) = (ambient + lamp * cos_i(p)/cos_i(o) * |L - o|^2/|L - p|^2) * (1 + g . p_xy) * V(u)
    S(p) = specular * max(0, n . h)^shininess * |L - o|^2/|L - p|^2 * V(u)    (Blinn-Phong, lamp at L)
    I(u) = A(u) D(p) + G(u) S(p)                    (A albedo, G gloss; o the wall origin, V vignetting)
    signal = clip(I * white_level * exposure_s / exposure_ref_s * gain(t), 0, 1)  (fraction of full well)
    e = signal + sqrt(signal / full_well_e + read_noise^2) * N(0, 1),  code = round(4095 e)
    display = 255 (code / 4095)^(1 / gamma) * white_balance
A and the wall coordinates p(u) come from ray casting every pixel's ray (the cached ray map) onto
the wall; D, S and p(u) are smooth and are evaluated exactly on coarse nodes, then bilinearly
interpolated (`render.upsample_nodes`); the albedo texture is sampled with cv2.remap from a
baked, mip-mapped wall texture. Targets and distractors are ray-cast analytically, supersampled,
inside their pixel boxes only; a ray into a hole meets its bottom or its side wall, whose brightness
can fall linearly with depth (`hole_wall_opening_albedo`: room light reaching into the hole, so an
oblique view sees a bright upper wall and only a dark crescent). Motion blur: the image displacement of the point seen at each
node between the start and end of the exposure, p(t) = p - (v_c + w x p) t for |t| <= T/2 in the
camera frame, projected through the lens; the image is averaged along that streak
(`render.motion_blur`). Then a Gaussian PSF (lens + demosaicing) widened by defocus,
sigma^2 = psf^2 + (k |1/z - 1/z_focus|)^2, z the distance along the optical axis.

Per-frame sensor noise is a random window (seeded by t_s) into a bank of normals drawn once, as
drawing 1.5 M normals per frame would cost ~15 ms.

Cost (1440 x 1080, 2 cores, OpenCV on both; medians): ~30 ms a still frame, ~38 ms with a uniform
(translational) blur, ~55 ms with rotation about the optical axis (spatially varying blur). Fast
path: `camera.render_scale` < 1 renders at that fraction of the resolution and upsamples the
linear image before noise: ~19 ms at 0.5. ToF: ~10 ms.

Left out: floor and ceiling (the wall is an infinite plane), colour (achromatic scene), rolling
shutter, soft shadows (the block casts a hard one, of `shadow_strength`), parallax of markers
(drawn flat on the wall), ToF multipath and flying pixels.

ToF: a pinhole camera (640 x 480) on the body. Each pixel's ray meets the wall or a target block;
range r = |p|, noise r (1 + noise_fraction N(0, 1)) along the ray; NaN where r is outside
[min_range_m, max_range_m], the incidence angle exceeds max_incidence_deg (grazing), the ray meets
a reflective marker, inside the rotor-arm polygon (or, in arm_mode "points", a return from the arm
at arm_range_m), in a near-normal specular cone on the glossy board, or by random dropout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.perception.camera import KannalaBrandtCamera, PinholeCamera
from flightd.schema import ConfigError, param, section
from flightd.sim import render

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

ADC_BITS = 12  # the sensor's linear code depth before the 8-bit tone curve
TARGET_VISIBLE_MAX_ANGLE_DEG = 85.0  # beyond this the hole opening is a sliver: not "visible" in truth
TEXTURE_FADE_M = 0.5  # the baked texture blends into the plain wall over this margin at its edge
MISS_T_M = 1e4  # ray parameter used for rays that miss the wall (far away, rotation-only blur)
STREAM_LAYOUT, STREAM_TEXTURE, STREAM_PHASES, STREAM_NOISE_BANK, STREAM_RGB, STREAM_TOF = range(6)


# --- configuration --------------------------------------------------------------------------------


@dataclass(frozen=True)
class WallConfig:
    """The wall plane (frame W, see module doc) and its baked texture extent."""

    origin_ned_m: tuple[float, float, float] = param(
        (3.0, 0.0, -1.5), "m", -10000.0, 10000.0, "origin of the wall frame: a point on the wall surface, NED"
    )
    facing_yaw_deg: float = param(
        0.0, "deg", -180.0, 180.0, "heading of a viewer squarely facing the wall (z_W); 0 = wall to the north"
    )
    texel_m: float = param(0.0025, "m", 0.0005, 0.02, "texel size of the baked wall texture")
    texture_size_m: tuple[float, float] = param(
        (8.0, 6.0),
        "m",
        0.5,
        40.0,
        "baked texture extent (x_W, y_W) centred on the origin; beyond: plain wall",
    )
    concrete_albedo: float = param(0.5, "", 0.0, 1.0, "albedo of the painted concrete wall around the board")
    concrete_texture: float = param(0.05, "", 0.0, 0.5, "relative std of the concrete's blotchy texture")
    concrete_grain: float = param(0.05, "", 0.0, 0.5, "relative std of the concrete's per-texel grain")
    concrete_gloss: float = param(0.05, "", 0.0, 2.0, "specular reflectance of the concrete (matte)")


@dataclass(frozen=True)
class BoardConfig:
    """The whiteboard on the wall: albedo, frame, gloss, smudges and low-frequency shading."""

    center_m: tuple[float, float] = param((0.0, -0.1), "m", -20.0, 20.0, "board centre (x_W, y_W)")
    size_m: tuple[float, float] = param((3.6, 1.8), "m", 0.0, 40.0, "board width and height (0: no board)")
    albedo: float = param(0.85, "", 0.0, 1.0, "albedo of the clean board")
    frame_width_m: float = param(0.025, "m", 0.0, 0.2, "aluminium frame around the board")
    frame_albedo: float = param(0.6, "", 0.0, 1.0, "albedo of the frame")
    gloss: float = param(1.0, "", 0.0, 2.0, "specular reflectance of the board (glossy enamel)")
    shading_amplitude: float = param(0.03, "", 0.0, 0.5, "relative std of low-frequency albedo variation")
    shading_scale_m: float = param(0.4, "m", 0.02, 5.0, "correlation length of that variation")
    smudge_density_per_m2: float = param(1.5, "1/m^2", 0.0, 100.0, "erased-ink smudges per square metre")
    smudge_size_m: tuple[float, float] = param((0.03, 0.2), "m", 0.001, 2.0, "smudge (1-sigma) length range")
    smudge_strength: tuple[float, float] = param(
        (0.02, 0.1), "", 0.0, 1.0, "relative darkening at a smudge's centre, range"
    )
    grain: float = param(0.012, "", 0.0, 0.5, "relative std of the board's per-texel grain")


@dataclass(frozen=True)
class TargetConfig:
    """One target: a light block (thesis 2.1: ~3 x 3 x 1 cm) proud of the wall with a dark 0.8 cm hole."""

    position_m: tuple[float, float] = param(
        (0.0, 0.0), "m", -20.0, 20.0, "block centre on the wall (x_W, y_W)"
    )
    rotation_deg: float = param(0.0, "deg", -180.0, 180.0, "rotation of the block about the wall normal")
    block_size_m: tuple[float, float] = param((0.03, 0.03), "m", 0.005, 0.5, "block width and height")
    thickness_m: float = param(0.01, "m", 0.001, 0.2, "how far the block face stands proud of the wall")
    hole_diameter_m: float = param(0.008, "m", 0.001, 0.1, "hole diameter")
    hole_depth_m: float = param(0.01, "m", 0.0005, 0.2, "hole depth from the block face")
    hole_offset_m: tuple[float, float] = param((0.0, 0.0), "m", -0.2, 0.2, "hole centre in the block's frame")
    block_albedo: float = param(0.88, "", 0.0, 1.0, "albedo of the (white, 3D-printed) block")
    block_gloss: float = param(0.25, "", 0.0, 2.0, "specular reflectance of the block")
    hole_albedo: float = param(0.05, "", 0.0, 1.0, "brightness of the hole bottom (shading included)")
    hole_wall_albedo: float = param(0.12, "", 0.0, 1.0, "brightness of the hole's side wall (at the bottom)")
    hole_wall_opening_albedo: float = param(
        0.0,
        "",
        0.0,
        1.0,
        "brightness of the side wall at the opening, falling linearly with depth to hole_wall_albedo "
        "(room light reaching into the hole; a white print is bright near its edge); 0: uniform",
    )
    rim_width_m: float = param(
        0.0, "m", 0.0, 0.02, "darker ring round the hole on the face (chamfer, wear); 0: none"
    )
    rim_albedo: float = param(0.35, "", 0.0, 1.0, "albedo of that ring")
    masked: bool = param(
        False, doc="paper cut-out hides the block's square outline, hole left free (thesis Table 4.2)"
    )
    mask_radius_m: float = param(0.04, "m", 0.005, 0.5, "mean radius of the paper cut-out around the hole")
    mask_irregularity: float = param(
        0.25, "", 0.0, 0.45, "relative amplitude of the cut-out's outline harmonics"
    )
    mask_albedo: float = param(0.9, "", 0.0, 1.0, "albedo of the paper")

    def validate(self) -> None:
        r_hole = 0.5 * self.hole_diameter_m
        ox, oy = self.hole_offset_m
        hx, hy = 0.5 * self.block_size_m[0], 0.5 * self.block_size_m[1]
        if abs(ox) + r_hole > hx or abs(oy) + r_hole > hy:
            raise ConfigError(
                f"hole (diameter {self.hole_diameter_m:g} m at offset {self.hole_offset_m}) must lie inside "
                f"the block face {self.block_size_m}"
            )


def _density(default: float) -> Any:
    return param(default, "1/m^2", 0.0, 500.0, "mean count per square metre of textured wall (Poisson)")


@dataclass(frozen=True)
class DistractorKindConfig:
    """One kind of hole look-alike: a disc (irregular outline) with an optional inner disc, drawn once per seed.

    Parameters with a (min, max) pair are drawn uniformly per instance.
    """

    density_per_m2: float = _density(0.0)
    diameter_m: tuple[float, float] = param((0.003, 0.01), "m", 0.0005, 0.2, "outer diameter range")
    albedo: tuple[float, float] = param((0.1, 0.4), "", 0.0, 1.0, "albedo of the outer disc")
    inner_fraction: tuple[float, float] = param(
        (0.0, 0.0), "", 0.0, 1.0, "inner disc diameter / outer diameter (0: none)"
    )
    inner_albedo: tuple[float, float] = param((0.05, 0.2), "", 0.0, 1.0, "albedo of the inner disc")
    irregularity: float = param(0.1, "", 0.0, 0.45, "max relative amplitude of the outline's harmonics 2-4")
    sphere: bool = param(False, doc="the inner disc is a sphere (limb darkening + a specular spot)")
    highlight: float = param(0.0, "", 0.0, 10.0, "peak brightness of a sphere's specular spot (white = 1)")
    tof_reflective: bool = param(False, doc="saturates the ToF: its pixels are NaN")
    region: str = param(
        "any", choices=("any", "board", "off_board"), doc="where on the wall instances are placed"
    )

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) == 2 and v[0] > v[1]:
                raise ConfigError(f"{f.name} = {v} must be (min, max) with min <= max")


@dataclass(frozen=True)
class DarkDotsConfig(DistractorKindConfig):
    """Ink dots, specks and dirt on the board: dark, slightly irregular discs."""

    density_per_m2: float = _density(1.2)
    diameter_m: tuple[float, float] = param((0.002, 0.012), "m", 0.0005, 0.2, "outer diameter range")
    albedo: tuple[float, float] = param((0.05, 0.45), "", 0.0, 1.0, "albedo of the outer disc")
    irregularity: float = param(0.15, "", 0.0, 0.45, "max relative amplitude of the outline's harmonics 2-4")


@dataclass(frozen=True)
class MarkersConfig(DistractorKindConfig):
    """Motion-capture markers (thesis Fig. 4.2): a dark base with a grey reflective sphere and a bright spot."""

    density_per_m2: float = _density(0.4)
    diameter_m: tuple[float, float] = param((0.012, 0.02), "m", 0.0005, 0.2, "outer (base) diameter range")
    albedo: tuple[float, float] = param((0.08, 0.2), "", 0.0, 1.0, "albedo of the base")
    inner_fraction: tuple[float, float] = param((0.65, 0.8), "", 0.0, 1.0, "sphere diameter / base diameter")
    inner_albedo: tuple[float, float] = param((0.3, 0.5), "", 0.0, 1.0, "albedo of the sphere")
    irregularity: float = param(0.02, "", 0.0, 0.45, "max relative amplitude of the outline's harmonics 2-4")
    sphere: bool = param(True, doc="the inner disc is a sphere (limb darkening + a specular spot)")
    highlight: float = param(1.5, "", 0.0, 10.0, "peak brightness of the sphere's specular spot (white = 1)")
    tof_reflective: bool = param(True, doc="saturates the ToF: its pixels are NaN")


@dataclass(frozen=True)
class PlugRemnantsConfig(DistractorKindConfig):
    """Wall-plug remnants (thesis Fig. 4.2): a grey ring, broken edge, dark screw hole inside."""

    density_per_m2: float = _density(0.5)
    diameter_m: tuple[float, float] = param((0.006, 0.014), "m", 0.0005, 0.2, "outer diameter range")
    albedo: tuple[float, float] = param((0.25, 0.55), "", 0.0, 1.0, "albedo of the plug ring")
    inner_fraction: tuple[float, float] = param((0.3, 0.65), "", 0.0, 1.0, "hole / ring diameter")
    inner_albedo: tuple[float, float] = param((0.04, 0.2), "", 0.0, 1.0, "albedo of the hole in the plug")
    irregularity: float = param(0.12, "", 0.0, 0.45, "max relative amplitude of the outline's harmonics 2-4")


@dataclass(frozen=True)
class ScrewHolesConfig(DistractorKindConfig):
    """Empty screw holes: a small dark hole in a grey countersink."""

    density_per_m2: float = _density(0.4)
    diameter_m: tuple[float, float] = param((0.004, 0.008), "m", 0.0005, 0.2, "countersink diameter range")
    albedo: tuple[float, float] = param((0.3, 0.5), "", 0.0, 1.0, "albedo of the countersink")
    inner_fraction: tuple[float, float] = param((0.45, 0.75), "", 0.0, 1.0, "hole / countersink diameter")
    inner_albedo: tuple[float, float] = param((0.03, 0.12), "", 0.0, 1.0, "albedo of the hole")
    irregularity: float = param(0.03, "", 0.0, 0.45, "max relative amplitude of the outline's harmonics 2-4")


@dataclass(frozen=True)
class DistractorsConfig:
    """Things that look like holes (thesis 4.1: plug remnants, markers), scattered over the textured wall."""

    dark_dots: DarkDotsConfig = section(DarkDotsConfig, "ink dots and specks")
    markers: MarkersConfig = section(MarkersConfig, "reflective motion-capture markers")
    plug_remnants: PlugRemnantsConfig = section(PlugRemnantsConfig, "wall-plug remnants")
    screw_holes: ScrewHolesConfig = section(ScrewHolesConfig, "empty screw holes")
    keepout_m: float = param(0.05, "m", 0.0, 2.0, "no distractor centre this close to a target block's edge")


DISTRACTOR_KINDS = ("dark_dots", "markers", "plug_remnants", "screw_holes")


@dataclass(frozen=True)
class LightingConfig:
    """Ambient + one lamp (diffuse and specular) + linear gradient + vignetting + flicker and slow drift."""

    ambient: float = param(
        0.45, "", 0.0, 5.0, "uniform room illumination; the wall origin gets ambient + lamp_level"
    )
    lamp_position_m: tuple[float, float, float] = param(
        (0.6, -1.8, -2.5), "m", -100.0, 100.0, "lamp position in the wall frame (z < 0: in the room)"
    )
    lamp_level: float = param(0.55, "", 0.0, 5.0, "diffuse illumination from the lamp at the wall origin")
    gradient_per_m: tuple[float, float] = param(
        (0.03, 0.05), "1/m", -1.0, 1.0, "relative illumination change per metre along x_W, y_W"
    )
    specular_level: float = param(0.35, "", 0.0, 10.0, "peak specular highlight (times the gloss)")
    shininess: float = param(60.0, "", 1.0, 10000.0, "Blinn-Phong exponent: larger is a tighter highlight")
    vignetting: float = param(0.3, "", 0.0, 0.95, "fraction of brightness lost in the image corners")
    flicker_amplitude: float = param(
        0.03, "", 0.0, 0.5, "relative lamp flicker at flicker_hz (exposure-averaged)"
    )
    flicker_hz: float = param(100.0, "Hz", 1.0, 1000.0, "flicker frequency (twice the mains frequency)")
    drift_amplitude: float = param(
        0.05, "", 0.0, 0.9, "relative slow brightness drift (auto-exposure hunting, daylight)"
    )
    drift_period_s: float = param(9.0, "s", 0.1, 10000.0, "period of that drift")
    shadow_strength: float = param(
        0.6, "", 0.0, 1.0, "how much of the lamp a block's shadow blocks (soft room light)"
    )


@dataclass(frozen=True)
class RgbSensorConfig:
    """Exposure, noise, optics, motion blur, compression and speed knobs of the RGB camera."""

    exposure_ref_s: float = param(
        0.008, "s", 1e-5, 1.0, "exposure at which white_level holds; default exposure"
    )
    white_level: float = param(
        0.8, "", 0.01, 10.0, "signal (fraction of full scale) of albedo 1 under illumination 1"
    )
    full_well_e: float = param(
        6000.0, "e-", 10.0, 1e7, "electrons at full scale: shot noise std = sqrt(signal / full_well)"
    )
    read_noise: float = param(0.003, "", 0.0, 0.2, "read noise std, fraction of full scale")
    gamma: float = param(2.2, "", 0.5, 4.0, "display tone curve exponent (1: linear)")
    white_balance_bgr: tuple[float, float, float] = param(
        (1.0, 1.0, 1.0), "", 0.0, 2.0, "per-channel gain after the tone curve (colour cast)"
    )
    psf_sigma_px: float = param(0.6, "px", 0.0, 10.0, "Gaussian blur of lens and demosaicing")
    focus_distance_m: float = param(1.5, "m", 0.05, 1000.0, "distance in focus")
    defocus_sigma_px_per_diopter: float = param(1.0, "px", 0.0, 50.0, "blur sigma per diopter of defocus")
    motion_blur_scale: float = param(1.0, "", 0.0, 10.0, "multiplies the motion-blur streak (0: none)")
    blur_step_px: float = param(1.0, "px", 0.2, 10.0, "largest spacing between motion-blur samples")
    jpeg_quality: int = param(0, "", 0, 100, "JPEG round trip at this quality (0: none)")
    render_scale: float = param(1.0, "", 0.2, 1.0, "fast path: render at this fraction of the resolution")
    coarse_step_px: int = param(8, "px", 2, 64, "node spacing of the smooth fields (wall coordinates, light)")
    supersample: int = param(3, "", 1, 8, "samples per pixel and axis on distractors, at most on targets")


@dataclass(frozen=True)
class ToFConfig:
    """The ToF camera (thesis 3.1.2: 640 x 480, 0.1-10 m) and its failure modes."""

    width: int = param(640, "px", 8, 4096, "image width")
    height: int = param(480, "px", 8, 4096, "image height")
    fx: float = param(525.0, "px", 1.0, 10000.0, "focal length x")
    fy: float = param(525.0, "px", 1.0, 10000.0, "focal length y")
    cx: float = param(319.5, "px", -10000.0, 10000.0, "principal point x")
    cy: float = param(239.5, "px", -10000.0, 10000.0, "principal point y")
    min_range_m: float = param(0.1, "m", 0.0, 100.0, "closer returns are NaN")
    max_range_m: float = param(10.0, "m", 0.01, 1000.0, "farther returns are NaN")
    noise_fraction: float = param(0.01, "", 0.0, 0.5, "range noise std as a fraction of the range")
    max_incidence_deg: float = param(75.0, "deg", 1.0, 90.0, "more grazing returns are NaN")
    specular_cone_deg: float = param(
        0.0, "deg", 0.0, 45.0, "NaN where the glossy board is seen closer to normal than this"
    )
    dropout_fraction: float = param(0.002, "", 0.0, 1.0, "fraction of pixels randomly NaN")
    reflective_bloom: float = param(1.3, "", 0.5, 5.0, "NaN radius around a reflective marker / its radius")
    arm_polygon_px: tuple[tuple[float, float], ...] = param(
        (), "px", -10000.0, 10000.0, "rotor arm occluding the view: polygon (u, v) vertices; empty: none"
    )
    arm_mode: str = param(
        "nan", choices=("nan", "points"), doc="arm pixels are NaN, or returns from the arm at arm_range_m"
    )
    arm_range_m: float = param(0.15, "m", 0.0, 10.0, "range of the arm's returns in arm_mode 'points'")

    def validate(self) -> None:
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"min_range_m = {self.min_range_m:g} must be below max_range_m = {self.max_range_m:g}"
            )
        if self.arm_polygon_px and len(self.arm_polygon_px) < 3:
            raise ConfigError(f"arm_polygon_px needs at least 3 vertices, has {len(self.arm_polygon_px)}")


@dataclass(frozen=True)
class SceneConfig:
    """Everything the simulated sensors see. Every difficulty knob of the detector lives here."""

    wall: WallConfig = section(WallConfig, "wall plane and texture")
    board: BoardConfig = section(BoardConfig, "whiteboard")
    targets: tuple[TargetConfig, ...] = param((TargetConfig(),), doc="target blocks with holes")
    distractors: DistractorsConfig = section(DistractorsConfig, "hole look-alikes")
    lighting: LightingConfig = section(LightingConfig, "illumination")
    camera: RgbSensorConfig = section(RgbSensorConfig, "RGB sensor")
    tof: ToFConfig = section(ToFConfig, "ToF camera")


# --- truth ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TargetTruth:
    """Where a target's hole is in one RGB frame (raw, distorted pixels of the full-resolution camera)."""

    index: int
    p_hole_world_m: tuple[float, float, float]  # hole centre on the block face, NED
    uv_px: tuple[float, float]  # NaN when behind the camera
    in_image: bool  # projects inside the image, in front of the camera
    visible: bool  # in_image, camera in front of the block face, viewing angle < TARGET_VISIBLE_MAX_ANGLE_DEG
    distance_m: float  # camera centre to hole centre
    view_angle_deg: float  # between the line of sight and the wall normal
    hole_diameter_px: float  # mean projected diameter of the hole opening
    streak_px: float  # motion-blur streak length at the hole centre
    masked: bool


@dataclass(frozen=True, slots=True, eq=False)
class FrameTruth:
    """Ground truth of one RGB frame, for evaluating detectors. Distractors: only those in the image."""

    t_s: float
    exposure_s: float
    targets: tuple[TargetTruth, ...]
    distractor_index: NDArray[np.int64]  # into Scene.distractors
    distractor_kind: NDArray[np.str_]  # DISTRACTOR_KINDS names
    distractor_uv_px: F64  # (N, 2)
    distractor_diameter_px: F64  # (N,)


@dataclass(frozen=True, slots=True, eq=False)
class Distractors:
    """The drawn distractors, one row each (struct of arrays), wall frame."""

    kind: NDArray[np.int64]  # index into DISTRACTOR_KINDS
    xy_m: F64  # (N, 2) centre (x_W, y_W)
    r_outer_m: F64
    r_inner_m: F64  # 0: no inner disc
    albedo_outer: F64
    albedo_inner: F64
    harmonic_amp: F64  # (N, 3) outline harmonics 2..4, relative
    harmonic_phase: F64  # (N, 3)
    sphere: NDArray[np.bool_]
    highlight: F64
    tof_reflective: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.kind)


# --- helpers --------------------------------------------------------------------------------------


def _rot_z(angle_rad: float) -> F64:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _as_pose(T: ArrayLike, name: str) -> F64:
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, has shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains non-finite values")
    return m


def _as_vec3(v: ArrayLike, name: str) -> F64:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 elements, has {a.size}")
    return a


def _time_key(t_s: float) -> int:
    """Non-negative integer microsecond key of a time for seeding (SeedSequence takes no negatives)."""
    return round(t_s * 1e6) & ((1 << 63) - 1)


def _in_rect(
    xy: F64, center: tuple[float, float], size: tuple[float, float], grow: float = 0.0
) -> NDArray[np.bool_]:
    return (np.abs(xy[..., 0] - center[0]) <= 0.5 * size[0] + grow) & (
        np.abs(xy[..., 1] - center[1]) <= 0.5 * size[1] + grow
    )


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> F32:
    """Unit-std Gaussian random field with correlation length ~sigma_px (white noise, blurred, rescaled)."""
    n = rng.standard_normal(shape, dtype=np.float32)
    if sigma_px > 0.3:
        n = cast(F32, cv2.GaussianBlur(n, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT))
    std = float(n.std())
    return n / std if std > 0 else n


def _ramp(sd_m: NDArray[np.floating], width_m: float) -> NDArray[np.floating]:
    """Coverage of a region from the signed distance into it: a linear ramp `width_m` wide (anti-aliasing)."""
    return np.clip(0.5 + sd_m / width_m, 0.0, 1.0)


def bake_wall_albedo(wall: WallConfig, board: BoardConfig, rng: np.random.Generator) -> F32:
    """The wall's albedo texture (rows along y_W, columns along x_W), centred on the wall origin.

    Texel (i, j) covers x_W in x0 + [j, j + 1) texel, y_W in y0 + [i, i + 1) texel, with
    (x0, y0) = -(nx, ny) texel / 2. Low-frequency content (shading, smudges, concrete blotches) is
    drawn on a 2 cm grid and interpolated; the board's edges and the grain are drawn per texel.
    """
    texel = wall.texel_m
    nx = max(2, math.ceil(wall.texture_size_m[0] / texel))
    ny = max(2, math.ceil(wall.texture_size_m[1] / texel))
    x0, y0 = -0.5 * nx * texel, -0.5 * ny * texel
    lo_texel = max(0.02, texel)
    lnx, lny = max(2, math.ceil(nx * texel / lo_texel)), max(2, math.ceil(ny * texel / lo_texel))
    gx, gy = np.meshgrid(x0 + (np.arange(lnx) + 0.5) * lo_texel, y0 + (np.arange(lny) + 0.5) * lo_texel)

    board_shading = _smooth_noise(rng, (lny, lnx), board.shading_scale_m / lo_texel)
    blotch = _smooth_noise(rng, (lny, lnx), 0.12 / lo_texel)
    smudge = np.zeros((lny, lnx), dtype=np.float64)
    area = board.size_m[0] * board.size_m[1]
    count = int(rng.poisson(board.smudge_density_per_m2 * area)) if area > 0 else 0
    for _ in range(count):
        cx = board.center_m[0] + (rng.random() - 0.5) * board.size_m[0]
        cy = board.center_m[1] + (rng.random() - 0.5) * board.size_m[1]
        s_major = rng.uniform(*board.smudge_size_m)
        s_minor = s_major / rng.uniform(1.0, 4.0)  # wiping leaves elongated smears
        ang = rng.uniform(0.0, math.pi)
        ca, sa = math.cos(ang), math.sin(ang)
        dx, dy = gx - cx, gy - cy
        a = (ca * dx + sa * dy) / s_major
        b = (-sa * dx + ca * dy) / s_minor
        smudge += rng.uniform(*board.smudge_strength) * np.exp(-0.5 * (a * a + b * b))
    board_lf = ((1.0 + board.shading_amplitude * board_shading) * (1.0 - np.clip(smudge, 0.0, 0.9))).astype(
        np.float32
    )
    concrete_lf = (1.0 + wall.concrete_texture * blotch).astype(np.float32)
    board_lf = cast(
        F32, cv2.resize(board_lf * np.float32(board.albedo), (nx, ny), interpolation=cv2.INTER_LINEAR)
    )
    concrete_lf = cast(
        F32,
        cv2.resize(concrete_lf * np.float32(wall.concrete_albedo), (nx, ny), interpolation=cv2.INTER_LINEAR),
    )

    grain = rng.standard_normal((ny, nx), dtype=np.float32)
    albedo = concrete_lf * (1.0 + np.float32(wall.concrete_grain) * grain)
    hx, hy = 0.5 * board.size_m[0], 0.5 * board.size_m[1]
    if hx > 0 and hy > 0:
        x = (x0 + (np.arange(nx) + 0.5) * texel).astype(np.float32)
        y = (y0 + (np.arange(ny) + 0.5) * texel).astype(np.float32)
        # a rectangle's coverage is the minimum of its two 1D slab coverages: two vectors, one full-size op
        ex, ey = np.abs(x - board.center_m[0]), np.abs(y - board.center_m[1])
        fw = board.frame_width_m
        cover_board = np.minimum(_ramp(hx - ex, texel)[None, :], _ramp(hy - ey, texel)[:, None])
        cover_frame = np.minimum(_ramp(hx + fw - ex, texel)[None, :], _ramp(hy + fw - ey, texel)[:, None])
        board_part = board_lf * (1.0 + np.float32(board.grain) * grain)
        # albedo = concrete (1 - cf) + frame (cf - cb) + board cb
        albedo += cover_frame * (np.float32(board.frame_albedo) - albedo)
        albedo += cover_board * (board_part - np.float32(board.frame_albedo))
    # fade to the plain wall beyond the texture over the outer TEXTURE_FADE_M, so its edge leaves no seam
    fade_x = np.clip(
        np.minimum(np.arange(nx) + 0.5, nx - 0.5 - np.arange(nx)) * texel / TEXTURE_FADE_M, 0.0, 1.0
    )
    fade_y = np.clip(
        np.minimum(np.arange(ny) + 0.5, ny - 0.5 - np.arange(ny)) * texel / TEXTURE_FADE_M, 0.0, 1.0
    )
    fade = np.minimum(fade_x.astype(np.float32)[None, :], fade_y.astype(np.float32)[:, None])
    albedo -= np.float32(wall.concrete_albedo)
    albedo *= fade
    albedo += np.float32(wall.concrete_albedo)
    return np.clip(albedo, 0.0, 1.0, out=albedo)


def draw_distractors(cfg: SceneConfig, rng: np.random.Generator) -> Distractors:
    """Scatter every distractor kind over the textured wall (Poisson counts), away from the targets."""
    w, h = cfg.wall.texture_size_m
    cols: dict[str, list[F64]] = {
        k: [] for k in ("kind", "xy", "ro", "ri", "ao", "ai", "ha", "hp", "sp", "hl", "tr")
    }
    for k, name in enumerate(DISTRACTOR_KINDS):
        kc: DistractorKindConfig = getattr(cfg.distractors, name)
        n = int(rng.poisson(kc.density_per_m2 * w * h))
        xy = (rng.random((n, 2)) - 0.5) * np.array([w, h])
        r_out = 0.5 * rng.uniform(*kc.diameter_m, size=n)
        keep = np.ones(n, dtype=bool)
        for t in cfg.targets:
            # distance from the (rotated) block rectangle to the distractor's edge
            local = (xy - np.array(t.position_m)) @ _rot_z(math.radians(t.rotation_deg))[:2, :2]
            out = np.maximum(np.abs(local) - 0.5 * np.array(t.block_size_m), 0.0)
            keep &= np.hypot(out[:, 0], out[:, 1]) - r_out > cfg.distractors.keepout_m
            if t.masked:
                to_hole = local - np.array(t.hole_offset_m)
                keep &= np.hypot(to_hole[:, 0], to_hole[:, 1]) - r_out > (
                    t.mask_radius_m * (1.0 + t.mask_irregularity) + cfg.distractors.keepout_m
                )
        if kc.region != "any" and cfg.board.size_m[0] > 0 and cfg.board.size_m[1] > 0:
            if kc.region == "board":
                keep &= _in_rect(xy, cfg.board.center_m, cfg.board.size_m)
            else:
                keep &= ~_in_rect(xy, cfg.board.center_m, cfg.board.size_m, cfg.board.frame_width_m)
        frac = rng.uniform(*kc.inner_fraction, size=n)
        drawn = {
            "kind": np.full(n, float(k)),
            "xy": xy,
            "ro": r_out,
            "ri": r_out * frac,
            "ao": rng.uniform(*kc.albedo, size=n),
            "ai": rng.uniform(*kc.inner_albedo, size=n),
            # each harmonic up to irregularity / 3, so the outline stays within +-irregularity
            "ha": rng.uniform(0.0, kc.irregularity / 3.0, size=(n, 3)),
            "hp": rng.uniform(0.0, 2.0 * math.pi, size=(n, 3)),
            "sp": np.full(n, float(kc.sphere)),
            "hl": np.full(n, kc.highlight),
            "tr": np.full(n, float(kc.tof_reflective)),
        }
        for key, arr in drawn.items():
            cols[key].append(arr[keep])
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return Distractors(
        kind=cat["kind"].astype(np.int64),
        xy_m=cat["xy"].reshape(-1, 2),
        r_outer_m=cat["ro"],
        r_inner_m=cat["ri"],
        albedo_outer=cat["ao"],
        albedo_inner=cat["ai"],
        harmonic_amp=cat["ha"].reshape(-1, 3),
        harmonic_phase=cat["hp"].reshape(-1, 3),
        sphere=cat["sp"].astype(bool),
        highlight=cat["hl"],
        tof_reflective=cat["tr"].astype(bool),
    )


@dataclass(frozen=True, slots=True, eq=False)
class _Block:
    """A target's geometry in the wall frame, precomputed."""

    center_m: F64  # (3,) block centre on the wall surface (z = 0)
    R_wall_block: F64  # (3, 3) rotation about z_W
    half_m: tuple[float, float]
    thickness_m: float
    hole_xy_m: F64  # (2,) hole centre, block frame
    hole_r_m: float
    hole_depth_m: float
    mask_amp: F64  # (3,) paper outline harmonics (zeros if not masked)
    mask_phase: F64
    config: TargetConfig

    @property
    def hole_wall_m(self) -> F64:
        """Hole centre on the block face, wall frame."""
        return self.center_m + self.R_wall_block @ np.array(
            [self.hole_xy_m[0], self.hole_xy_m[1], -self.thickness_m]
        )

    def bound_radius_m(self, shadow_len_m: float) -> float:
        """Radius around the block centre that holds the block, its shadow and its paper mask."""
        r = math.hypot(*self.half_m) + shadow_len_m
        if self.config.masked:
            reach = float(np.hypot(*self.hole_xy_m)) + self.config.mask_radius_m * (
                1.0 + float(self.mask_amp.sum())
            )
            r = max(r, reach)
        return r


def _block_hits(
    b: _Block, c_b: F64, d: F64
) -> tuple[F64, NDArray[np.int8], NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_], F64]:
    """Ray-cast rays (c_b, d (3, ...)) in the block frame: (t, face, hit block, in hole, sees hole bottom, t_bottom)."""
    t_box, face, hit = render.ray_box(c_b, d, b.half_m[0], b.half_m[1], b.thickness_m)
    hx = c_b[0] + t_box * d[0] - b.hole_xy_m[0]
    hy = c_b[1] + t_box * d[1] - b.hole_xy_m[1]
    in_hole = hit & (face == 2) & (hx * hx + hy * hy < b.hole_r_m**2)
    t_bot = render.ray_plane_z(c_b, d, -b.thickness_m + b.hole_depth_m)
    bx = c_b[0] + t_bot * d[0] - b.hole_xy_m[0]
    by = c_b[1] + t_bot * d[1] - b.hole_xy_m[1]
    bottom = in_hole & (bx * bx + by * by <= b.hole_r_m**2)
    return t_box, face, hit, in_hole, bottom, t_bot


def _side_wall_depth_fraction(b: _Block, c_b: F64, d: F64, t_face: F64) -> F64:
    """Where rays entering the hole at t_face meet its side wall: depth below the face / hole depth, in [0, 1].

    Inside the cylinder p(s) = q + s d_xy with q the entry point relative to the hole axis; the wall
    is |p(s)| = r, the larger root of |d_xy|^2 s^2 + 2 (q . d_xy) s + |q|^2 - r^2 = 0 (|q| < r).
    Rays that see the bottom come out at 1 or beyond (clipped); callers use it on side-wall rays.
    """
    qx = c_b[0] + t_face * d[0] - b.hole_xy_m[0]
    qy = c_b[1] + t_face * d[1] - b.hole_xy_m[1]
    a = np.maximum(d[0] * d[0] + d[1] * d[1], 1e-18)
    bq = qx * d[0] + qy * d[1]
    cq = np.minimum(qx * qx + qy * qy - b.hole_r_m**2, 0.0)
    s = (-bq + np.sqrt(bq * bq - a * cq)) / a
    return np.clip(s * np.abs(d[2]) / b.hole_depth_m, 0.0, 1.0)


def _paper_hits(b: _Block, c_b: F64, d: F64) -> tuple[NDArray[np.bool_], F64]:
    """Rays meeting the paper cut-out of a masked target (plane just in front of the block face)."""
    t_m = render.ray_plane_z(c_b, d, -b.thickness_m - 2e-4)
    qx = c_b[0] + t_m * d[0] - b.hole_xy_m[0]
    qy = c_b[1] + t_m * d[1] - b.hole_xy_m[1]
    rho = np.hypot(qx, qy)
    edge = b.config.mask_radius_m * render.radial_factor(np.arctan2(qy, qx), b.mask_amp, b.mask_phase)
    return (t_m > 0.0) & (rho > b.hole_r_m) & (rho < edge), t_m


# --- the scene ------------------------------------------------------------------------------------


def wall_frame(wall: WallConfig) -> F64:
    """T_world_wall: z_W = facing direction (horizontal, into the wall), y_W = down, x_W = y_W x z_W."""
    yaw = math.radians(wall.facing_yaw_deg)
    z_w = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_w = np.array([0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y_w, z_w), y_w, z_w], axis=1)
    T[:3, 3] = wall.origin_ned_m
    return T


class Scene:
    """The wall, its targets and distractors; renders RGB frames and ToF clouds from given poses.

    `Scene(config, seed)` draws the layout; `render_rgb(...)` -> (BGR uint8 image, FrameTruth);
    `render_tof(...)` -> HxWx3 float32 points in the ToF optical frame, NaN where invalid.
    `camera` is the RGB lens at full resolution (default: the thesis camera, 1440 x 1080).
    """

    def __init__(
        self, config: SceneConfig | None = None, seed: int = 0, camera: KannalaBrandtCamera | None = None
    ):
        self.config = config if config is not None else SceneConfig()
        self.seed = int(seed)
        cfg = self.config
        self.camera = camera if camera is not None else KannalaBrandtCamera.thesis()
        scale = cfg.camera.render_scale
        self._rcam = self.camera if scale >= 1.0 else self.camera.scaled(scale)
        self.tof_camera = PinholeCamera(
            cfg.tof.width, cfg.tof.height, cfg.tof.fx, cfg.tof.fy, cfg.tof.cx, cfg.tof.cy
        )

        self.T_world_wall = wall_frame(cfg.wall)
        self.T_wall_world = np.linalg.inv(self.T_world_wall)

        layout_rng = np.random.default_rng([self.seed, STREAM_LAYOUT])
        self._blocks = tuple(self._make_block(t, layout_rng) for t in cfg.targets)
        self.distractors = draw_distractors(cfg, layout_rng)

        tex = bake_wall_albedo(cfg.wall, cfg.board, np.random.default_rng([self.seed, STREAM_TEXTURE]))
        self._tex_origin_m = (-0.5 * tex.shape[1] * cfg.wall.texel_m, -0.5 * tex.shape[0] * cfg.wall.texel_m)
        self._tex_levels = [tex]
        while min(self._tex_levels[-1].shape) > 64 and len(self._tex_levels) < 8:
            self._tex_levels.append(cast(F32, cv2.pyrDown(self._tex_levels[-1])))

        phase_rng = np.random.default_rng([self.seed, STREAM_PHASES])
        self._drift_phase, self._flicker_phase = phase_rng.uniform(0.0, 2.0 * math.pi, size=2)

        # RGB camera, at render resolution: node rays, vignetting, pixel ray map
        rc = self._rcam
        step = cfg.camera.coarse_step_px
        self._node_uv = render.coarse_node_uv(rc.width, rc.height, step)
        self._node_rays = rc.unproject(self._node_uv.reshape(-1, 2)).reshape(*self._node_uv.shape[:2], 3)
        r_corner = math.hypot(max(rc.cx, rc.width - 1 - rc.cx), max(rc.cy, rc.height - 1 - rc.cy))
        rho2 = ((self._node_uv[..., 0] - rc.cx) ** 2 + (self._node_uv[..., 1] - rc.cy) ** 2) / r_corner**2
        self._node_vignette = 1.0 - cfg.lighting.vignetting * np.minimum(rho2, 1.5)
        self._rays = rc.ray_map()
        n_out = self.camera.width * self.camera.height
        # per-frame noise is a random window into this bank: drawing 1.5 M normals a frame costs ~15 ms
        self._noise_bank = np.random.default_rng([self.seed, STREAM_NOISE_BANK]).standard_normal(
            2 * n_out, dtype=np.float32
        )
        self._lut = render.gamma_lut(cfg.camera.gamma, ADC_BITS)
        wb = np.array(cfg.camera.white_balance_bgr)
        self._wb_lut = (
            None
            if np.allclose(wb, 1.0)
            else np.clip(np.rint(np.arange(256)[:, None] * wb[None, :]), 0, 255)
            .astype(np.uint8)
            .reshape(256, 1, 3)
        )

        # ToF: rays with z = 1, so the ray parameter of a hit is its depth
        tc = self.tof_camera
        u, v = np.meshgrid(np.arange(tc.width, dtype=np.float64), np.arange(tc.height, dtype=np.float64))
        self._tof_rays = np.stack([(u - tc.cx) / tc.fx, (v - tc.cy) / tc.fy, np.ones_like(u)], axis=-1)
        self._tof_ray_norm = np.linalg.norm(self._tof_rays, axis=-1)
        self._arm_mask = np.zeros((tc.height, tc.width), dtype=np.uint8)
        if cfg.tof.arm_polygon_px:
            poly = np.round(np.array(cfg.tof.arm_polygon_px) * 16).astype(np.int32)  # 4 fractional bits
            cv2.fillPoly(self._arm_mask, [poly], 1, lineType=cv2.LINE_8, shift=4)
        self._arm = self._arm_mask.astype(bool)

    # --- layout -----------------------------------------------------------------------------------

    def _make_block(self, t: TargetConfig, rng: np.random.Generator) -> _Block:
        amp = rng.uniform(0.0, t.mask_irregularity / 3.0, size=3) if t.masked else np.zeros(3)
        phase = rng.uniform(0.0, 2.0 * math.pi, size=3) if t.masked else np.zeros(3)
        return _Block(
            center_m=np.array([t.position_m[0], t.position_m[1], 0.0]),
            R_wall_block=_rot_z(math.radians(t.rotation_deg)),
            half_m=(0.5 * t.block_size_m[0], 0.5 * t.block_size_m[1]),
            thickness_m=t.thickness_m,
            hole_xy_m=np.array(t.hole_offset_m, dtype=np.float64),
            hole_r_m=0.5 * t.hole_diameter_m,
            hole_depth_m=t.hole_depth_m,
            mask_amp=amp,
            mask_phase=phase,
            config=t,
        )

    def hole_positions_world(self) -> F64:
        """(T, 3) hole centres on the block faces, world NED."""
        if not self._blocks:
            return np.zeros((0, 3))
        p_w = np.stack([b.hole_wall_m for b in self._blocks])
        return p_w @ self.T_world_wall[:3, :3].T + self.T_world_wall[:3, 3]

    def wall_plane_world(self) -> tuple[F64, F64]:
        """The wall surface as (point, unit normal pointing out of the wall into the room), world NED."""
        return self.T_world_wall[:3, 3].copy(), -self.T_world_wall[:3, 2].copy()

    def view_of_target(
        self,
        distance_m: float,
        azimuth_deg: float = 0.0,
        elevation_deg: float = 0.0,
        roll_deg: float = 0.0,
        index: int = 0,
        offset_m: tuple[float, float] = (0.0, 0.0),
    ) -> F64:
        """T_world_cam of a camera `distance_m` from a target's hole, looking at it, image upright.

        Azimuth swings the camera about the vertical through the hole (positive: towards +x_W),
        elevation raises it, roll turns it about its optical axis (positive: the camera's x axis
        turns towards its y axis). The camera is then moved by `offset_m` (x_W, y_W) parallel to
        the wall without turning, so the hole leaves the image centre.
        """
        p = self._blocks[index].hole_wall_m
        az, el, ro = math.radians(azimuth_deg), math.radians(elevation_deg), math.radians(roll_deg)
        out = np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])
        c = p + distance_m * out + np.array([offset_m[0], offset_m[1], 0.0])
        z = -out
        y = np.array([0.0, 1.0, 0.0]) - z[1] * z
        if np.linalg.norm(y) < 1e-6:
            y = np.array([1.0, 0.0, 0.0]) - z[0] * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        x, y = math.cos(ro) * x + math.sin(ro) * y, -math.sin(ro) * x + math.cos(ro) * y
        T_wall_cam = np.eye(4)
        T_wall_cam[:3, :3] = np.stack([x, y, z], axis=1)
        T_wall_cam[:3, 3] = c
        return self.T_world_wall @ T_wall_cam

    # --- lighting ---------------------------------------------------------------------------------

    def _lamp_terms(self, p_w: F64, c_w: F64) -> tuple[F64, F64]:
        """Lamp diffuse and specular terms (before gloss and vignetting) at wall points p_w (..., 3)."""
        lc = self.config.lighting
        lamp = np.array(lc.lamp_position_m)
        to_lamp = lamp - p_w
        d2 = np.maximum(np.einsum("...i,...i->...", to_lamp, to_lamp), 1e-6)
        l_hat = to_lamp / np.sqrt(d2)[..., None]
        d0 = max(float(lamp @ lamp), 1e-6)
        cos0 = max(-lamp[2] / math.sqrt(d0), 1e-3)
        falloff = d0 / d2
        diffuse = lc.lamp_level * np.maximum(-l_hat[..., 2], 0.0) / cos0 * falloff  # outward normal is -z_W
        to_cam = c_w - p_w
        h = l_hat + to_cam / np.maximum(np.sqrt(np.einsum("...i,...i->...", to_cam, to_cam)), 1e-9)[..., None]
        cos_h = np.maximum(-h[..., 2], 0.0) / np.maximum(np.sqrt(np.einsum("...i,...i->...", h, h)), 1e-9)
        spec = lc.specular_level * cos_h**lc.shininess * falloff
        return diffuse, spec

    def _gloss(self, x: F64, y: F64, ramp_m: float) -> F64:
        """Gloss at wall points: the board's (with its frame) inside, the concrete's outside, a soft edge."""
        b, w = self.config.board, self.config.wall
        hx, hy = 0.5 * b.size_m[0], 0.5 * b.size_m[1]
        if hx <= 0 or hy <= 0:
            return np.full(np.shape(x), w.concrete_gloss)
        fw = b.frame_width_m
        sd = np.minimum(hx + fw - np.abs(x - b.center_m[0]), hy + fw - np.abs(y - b.center_m[1]))
        return cast(F64, w.concrete_gloss + (b.gloss - w.concrete_gloss) * _ramp(sd, ramp_m))

    def brightness_gain(self, t_s: float, exposure_s: float) -> float:
        """Global gain at time t: slow drift times lamp flicker averaged over the exposure.

        mean over [t - T/2, t + T/2] of sin(2 pi f t' + phi) = sin(2 pi f t + phi) sinc(f T).
        """
        lc = self.config.lighting
        drift = 1.0 + lc.drift_amplitude * math.sin(
            2.0 * math.pi * t_s / lc.drift_period_s + self._drift_phase
        )
        x = lc.flicker_hz * exposure_s
        sinc = 1.0 if x < 1e-9 else math.sin(math.pi * x) / (math.pi * x)
        flicker = 1.0 + lc.flicker_amplitude * sinc * math.sin(
            2.0 * math.pi * lc.flicker_hz * t_s + self._flicker_phase
        )
        return drift * flicker

    # --- RGB --------------------------------------------------------------------------------------

    def render_rgb(
        self,
        T_world_cam: ArrayLike,
        v_cam_world_mps: ArrayLike = (0.0, 0.0, 0.0),
        w_cam_radps: ArrayLike = (0.0, 0.0, 0.0),
        exposure_s: float | None = None,
        t_s: float = 0.0,
    ) -> tuple[NDArray[np.uint8], FrameTruth]:
        """One BGR frame (camera height x width x 3, uint8) and its truth; see the module doc for the model.

        The pose and velocities hold at mid-exposure, t_s is the mid-exposure time, exposure_s
        defaults to camera.exposure_ref_s.
        """
        cfg = self.config
        sc = cfg.camera
        T = _as_pose(T_world_cam, "T_world_cam")
        v_world = _as_vec3(v_cam_world_mps, "v_cam_world_mps")
        w_cam = _as_vec3(w_cam_radps, "w_cam_radps")
        exp_s = sc.exposure_ref_s if exposure_s is None else float(exposure_s)
        if not (exp_s > 0.0 and math.isfinite(exp_s)):
            raise ValueError(f"exposure_s must be positive and finite, is {exposure_s}")
        T_wall_cam = self.T_wall_world @ T
        R_wc, c_w = T_wall_cam[:3, :3], T_wall_cam[:3, 3]
        v_cam = T[:3, :3].T @ v_world
        rc = self._rcam
        step = sc.coarse_step_px
        w_img, h_img = rc.width, rc.height

        # smooth fields on the coarse nodes: wall point, texture coordinates, light
        d_nodes = self._node_rays @ R_wc.T
        in_front = bool(c_w[2] < 0.0)  # the camera is on the room side of the wall
        hit = (d_nodes[..., 2] > 1e-9) & in_front
        t_nodes = np.where(hit, np.minimum(-c_w[2] / np.where(hit, d_nodes[..., 2], 1.0), MISS_T_M), MISS_T_M)
        p_nodes = c_w + t_nodes[..., None] * d_nodes
        level, footprint_m = self._texture_level(p_nodes, hit, step)
        diffuse, spec = self._lamp_terms(p_nodes, c_w)
        lc = cfg.lighting
        grad = np.maximum(
            1.0 + lc.gradient_per_m[0] * p_nodes[..., 0] + lc.gradient_per_m[1] * p_nodes[..., 1], 0.0
        )
        d_field = np.where(hit, (lc.ambient + diffuse) * grad, lc.ambient) * self._node_vignette
        s_field = np.where(hit, spec, 0.0) * self._node_vignette
        g_field = np.where(hit, self._gloss(p_nodes[..., 0], p_nodes[..., 1], footprint_m * step), 0.0)
        texel = cfg.wall.texel_m * 2**level
        tex_u = np.where(hit, (p_nodes[..., 0] - self._tex_origin_m[0]) / texel - 0.5, -1e5)
        tex_v = np.where(hit, (p_nodes[..., 1] - self._tex_origin_m[1]) / texel - 0.5, -1e5)

        tex_map = render.upsample_nodes(np.stack([tex_u, tex_v], -1), step, w_img, h_img, contiguous=False)
        albedo = cast(
            F32,
            cv2.remap(
                self._tex_levels[level],
                tex_map,
                None,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=cfg.wall.concrete_albedo,
            ),
        )
        gloss = render.upsample_nodes(g_field, step, w_img, h_img)
        if in_front:
            self._draw_distractors(albedo, R_wc, c_w)
            self._draw_targets(albedo, gloss, R_wc, c_w)
        image = albedo * render.upsample_nodes(d_field, step, w_img, h_img, contiguous=False)
        image += gloss * render.upsample_nodes(s_field, step, w_img, h_img, contiguous=False)

        # motion blur along each pixel's streak over the exposure
        blur_exposure_s = exp_s * sc.motion_blur_scale
        if blur_exposure_s > 0.0 and (np.any(v_cam) or np.any(w_cam)):
            p_cam = t_nodes[..., None] * self._node_rays
            streak = self._streaks(p_cam.reshape(-1, 3), v_cam, w_cam, blur_exposure_s, rc)
            image = render.motion_blur(
                image, streak.reshape(*p_cam.shape[:2], 2), self._node_uv, step, sc.blur_step_px
            )

        # optics: PSF + defocus from the distance along the optical axis at the image centre
        centre = self._node_uv.shape[0] // 2, self._node_uv.shape[1] // 2
        z_axis = float(t_nodes[centre] * self._node_rays[centre][2]) if hit[centre] else math.inf
        diopters = abs(1.0 / z_axis - 1.0 / sc.focus_distance_m)
        sigma = (
            math.hypot(sc.psf_sigma_px, sc.defocus_sigma_px_per_diopter * diopters) * rc.fx / self.camera.fx
        )
        if sigma > 0.05:
            image = cast(F32, cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT))
        if rc is not self.camera:
            image = cast(
                F32,
                cv2.resize(image, (self.camera.width, self.camera.height), interpolation=cv2.INTER_LINEAR),
            )

        bgr = self._sense(image, exp_s, t_s)
        truth = self._truth(T, v_cam, w_cam, blur_exposure_s, t_s, exp_s)
        return bgr, truth

    def _texture_level(self, p_nodes: F64, hit: NDArray[np.bool_], step: int) -> tuple[int, float]:
        """Mip level whose texel is at most the median pixel footprint on the wall, and that footprint (m)."""
        both = hit[:, 1:] & hit[:, :-1]
        if not both.any():
            return 0, self.config.wall.texel_m
        du = np.hypot(*(p_nodes[:, 1:, :2] - p_nodes[:, :-1, :2])[both].T)
        footprint = float(np.median(du)) / step
        level = math.floor(math.log2(max(footprint / self.config.wall.texel_m, 1.0)))
        return min(level, len(self._tex_levels) - 1), footprint

    @staticmethod
    def _streaks(p_cam: F64, v_cam: F64, w_cam: F64, exposure_s: float, cam: KannalaBrandtCamera) -> F64:
        """Image displacement (N, 2) of points p_cam between -T/2 and +T/2, p(t) = p - (v + w x p) t."""
        p_dot = -(v_cam + np.cross(w_cam, p_cam))
        half = 0.5 * exposure_s * p_dot
        uv_a, ok_a = cam.project(p_cam - half)
        uv_b, ok_b = cam.project(p_cam + half)
        return np.where((ok_a & ok_b)[:, None], uv_b - uv_a, 0.0)

    @staticmethod
    def _outline_points(centres: F64, radius: F64, z: float | None = None) -> F64:
        """(F, K, 3) wall-frame points on circles of `radius` around `centres` (F, 2), at z = 0 (and at z)."""
        ang = np.linspace(0.0, 2.0 * math.pi, 12, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], -1) * 1.1  # margin: a 12-gon lies inside its circle
        xy = centres[:, None, :] + radius[:, None, None] * ring[None]
        zeros = np.zeros((*xy.shape[:2], 1))
        pts = [np.concatenate([xy, zeros], -1)]
        if z is not None:
            pts.append(np.concatenate([xy, zeros + z], -1))
        return np.concatenate(pts, axis=1)

    def _patch(self, pts_w: F64, R_wc: F64, c_w: F64, supersample: int) -> tuple[I64, I64, I64, F64] | None:
        """Pixels of the RGB image covered by the outlines pts_w (F, K, 3): (selected shapes, shape of
        each pixel, flat pixel index, sample rays (3, N, S) in the wall frame); None if none is seen."""
        rc = self._rcam
        boxes, ok = render.project_boxes(rc.project, (pts_w - c_w) @ R_wc, rc.width, rc.height)
        sel = np.flatnonzero(ok)
        if len(sel) == 0:
            return None
        shape_idx, u, v = render.patch_pixels(boxes[sel])
        d_cam = render.subpixel_rays(self._rays, u, v, render.subpixel_offsets(supersample))
        return sel, shape_idx, v * rc.width + u, render.rotate(R_wc, d_cam)

    def _draw_distractors(self, albedo: F32, R_wc: F64, c_w: F64) -> None:
        """Composite every distractor in view into the albedo image (in place)."""
        ds = self.distractors
        if len(ds) == 0:
            return
        pts = self._outline_points(ds.xy_m, ds.r_outer_m * (1.0 + ds.harmonic_amp.sum(axis=1)))
        patch = self._patch(pts, R_wc, c_w, self.config.camera.supersample)
        if patch is None:
            return
        sel, shape_idx, pix, d = patch
        f = sel[shape_idx]
        t = render.ray_plane_z(c_w, d, 0.0)
        qx = c_w[0] + t * d[0] - ds.xy_m[f, 0][:, None]
        qy = c_w[1] + t * d[1] - ds.xy_m[f, 1][:, None]
        rho = np.hypot(qx, qy)
        edge = ds.r_outer_m[f][:, None] * render.radial_factor(
            np.arctan2(qy, qx), ds.harmonic_amp[f].T, ds.harmonic_phase[f].T
        )
        inside = (rho < edge) & (t > 0.0)
        r_in = ds.r_inner_m[f][:, None]
        inner = rho < r_in
        value = np.where(inner, ds.albedo_inner[f][:, None], ds.albedo_outer[f][:, None])
        sph = ds.sphere[f]
        if sph.any():
            # a sphere: limb darkening, and a specular spot at r h_xy (h: half vector of lamp and view)
            centre = np.concatenate([ds.xy_m[f[sph]], np.zeros((int(sph.sum()), 1))], axis=1)
            l_dir = np.array(self.config.lighting.lamp_position_m) - centre
            v_dir = c_w - centre
            h = l_dir / np.linalg.norm(l_dir, axis=1, keepdims=True) + v_dir / np.linalg.norm(
                v_dir, axis=1, keepdims=True
            )
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            rs = np.maximum(r_in[sph], 1e-6)
            limb = np.sqrt(np.clip(1.0 - (rho[sph] / rs) ** 2, 0.0, 1.0))
            sx = qx[sph] - rs * h[:, 0:1]
            sy = qy[sph] - rs * h[:, 1:2]
            spot = ds.highlight[f[sph]][:, None] * np.exp(-0.5 * (sx * sx + sy * sy) / (0.18 * rs) ** 2)
            value[sph] = np.where(inner[sph], value[sph] * (0.45 + 0.55 * limb) + spot, value[sph])
        flat = albedo.reshape(-1)
        bg = flat[pix][:, None]
        render.splat_mean(flat, pix, np.where(inside, value - bg, 0.0))

    def _block_light(self, b: _Block, c_w: F64) -> tuple[F64, float, float]:
        """Unit lamp direction (block frame) at the block, and the lamp's and ambient's shares of its light."""
        lc = self.config.lighting
        diffuse, _ = self._lamp_terms(b.center_m, c_w)
        l_w = np.array(lc.lamp_position_m) - b.center_m
        l_b = b.R_wall_block.T @ (l_w / np.linalg.norm(l_w))
        total = max(lc.ambient + float(diffuse), 1e-9)
        return l_b, float(diffuse) / total, lc.ambient / total

    def _draw_targets(self, albedo: F32, gloss: F32, R_wc: F64, c_w: F64) -> None:
        """Ray-cast every target block (faces, hole, shadow, paper mask) into albedo and gloss (in place)."""
        lc = self.config.lighting
        for b in self._blocks:
            tc = b.config
            l_b, lamp_share, amb_share = self._block_light(b, c_w)
            cos_wall = max(-l_b[2], 1e-3)
            # a wall point is in shadow if the segment towards the lamp, up to the block face's depth, crosses the block
            shadow_vec = b.thickness_m * l_b[:2] / cos_wall
            radius = b.bound_radius_m(float(np.hypot(*shadow_vec)))
            pts = self._outline_points(b.center_m[None, :2], np.array([radius]), -b.thickness_m)
            # samples per pixel: enough for ~16 across the hole; close up, fewer keep the cost bounded
            hole_px = 2.0 * b.hole_r_m * self._rcam.fx / max(float(np.linalg.norm(c_w - b.hole_wall_m)), 1e-6)
            supersample = int(
                np.clip(math.ceil(16.0 / max(hole_px, 1e-6)), 2, self.config.camera.supersample)
            )
            patch = self._patch(pts, R_wc, c_w, supersample)
            if patch is None:
                continue
            _, _, pix, d_w = patch
            c_b = b.R_wall_block.T @ (c_w - b.center_m)
            d = render.rotate(b.R_wall_block.T, d_w)
            flat_a, flat_g = albedo.reshape(-1), gloss.reshape(-1)
            bg_a = flat_a[pix][:, None]
            bg_g = flat_g[pix][:, None]

            t_box, face, hit, in_hole, bottom, _ = _block_hits(b, c_b, d)
            front = hit & (face == 2)
            side = hit & (face != 2)
            # side faces: the one the ray enters through faces -sign(d); shade by n . l relative to the wall's
            cos_side = np.where(face == 0, -np.sign(d[0]) * l_b[0], -np.sign(d[1]) * l_b[1])
            side_factor = 0.85 * amb_share + lamp_share * np.maximum(cos_side, 0.0) / cos_wall
            val_a = np.where(front, tc.block_albedo, bg_a)
            if tc.rim_width_m > 0.0:
                t_face = render.ray_plane_z(c_b, d, -b.thickness_m)
                rx = c_b[0] + t_face * d[0] - b.hole_xy_m[0]
                ry = c_b[1] + t_face * d[1] - b.hole_xy_m[1]
                val_a = np.where(
                    front & (rx * rx + ry * ry < (b.hole_r_m + tc.rim_width_m) ** 2), tc.rim_albedo, val_a
                )
            val_a = np.where(side, tc.block_albedo * side_factor, val_a)
            wall_a: F64 | float = tc.hole_wall_albedo
            if tc.hole_wall_opening_albedo > 0.0:
                wall_a = tc.hole_wall_albedo + (tc.hole_wall_opening_albedo - tc.hole_wall_albedo) * (
                    1.0 - _side_wall_depth_fraction(b, c_b, d, t_box)
                )
            val_a = np.where(in_hole, np.where(bottom, tc.hole_albedo, wall_a), val_a)
            val_g = np.where(hit, tc.block_gloss, bg_g)
            val_g = np.where(in_hole, 0.0, val_g)

            t_wall = render.ray_plane_z(c_b, d, 0.0)
            px = c_b[0] + t_wall * d[0]
            py = c_b[1] + t_wall * d[1]
            shadow = ~hit & render.segment_hits_rect(
                px, py, shadow_vec[0], shadow_vec[1], b.half_m[0], b.half_m[1]
            )
            val_a = np.where(shadow, val_a * (1.0 - lc.shadow_strength * lamp_share), val_a)

            if tc.masked:
                paper, _ = _paper_hits(b, c_b, d)
                val_a = np.where(paper, tc.mask_albedo, val_a)
                val_g = np.where(paper, 0.05, val_g)  # matte paper

            render.splat_mean(flat_a, pix, val_a - bg_a)
            render.splat_mean(flat_g, pix, val_g - bg_g)

    def _sense(self, image: F32, exposure_s: float, t_s: float) -> NDArray[np.uint8]:
        """Linear image -> exposure, shot + read noise, 12-bit ADC, tone curve, white balance, JPEG.

        Works in ADC codes c = 4095 signal: shot variance c * 4095 / full_well, read std 4095 read_noise.
        """
        sc = self.config.camera
        full = float(2**ADC_BITS - 1)
        gain = full * sc.white_level * exposure_s / sc.exposure_ref_s * self.brightness_gain(t_s, exposure_s)
        codes = np.multiply(image, np.float32(gain), dtype=np.float32)
        np.clip(codes, 0.0, full, out=codes)  # the pixel saturates before noise is read out
        n = codes.size
        rng = np.random.default_rng([self.seed, STREAM_RGB, _time_key(t_s)])
        offset = int(rng.integers(0, n))
        negate = bool(rng.random() < 0.5)
        noise = self._noise_bank[offset : offset + n].reshape(codes.shape)
        std = codes * np.float32(full / sc.full_well_e)
        std += np.float32((full * sc.read_noise) ** 2)
        std = cast(F32, cv2.sqrt(std))
        std *= noise
        if negate:
            codes -= std
        else:
            codes += std
        np.clip(codes, 0.0, full, out=codes)
        grey = np.take(self._lut, codes.astype(np.uint16))  # truncation: the LUT is built for code + 1/2
        bgr = cast(NDArray[np.uint8], cv2.merge([grey, grey, grey]))
        if self._wb_lut is not None:
            bgr = cast(NDArray[np.uint8], cv2.LUT(bgr, self._wb_lut))
        if sc.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, sc.jpeg_quality])
            if ok:
                bgr = cast(NDArray[np.uint8], cv2.imdecode(buf, cv2.IMREAD_COLOR))
        return bgr

    def _truth(
        self, T_world_cam: F64, v_cam: F64, w_cam: F64, blur_exposure_s: float, t_s: float, exposure_s: float
    ) -> FrameTruth:
        cam = self.camera
        T_wall_cam = self.T_wall_world @ T_world_cam
        R_wc, c_w = T_wall_cam[:3, :3], T_wall_cam[:3, 3]
        targets = []
        ang = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
        for i, b in enumerate(self._blocks):
            p_w = b.hole_wall_m
            p_cam = R_wc.T @ (p_w - c_w)
            uv, front = cam.project(p_cam[None])
            rim = p_w[:, None] + b.R_wall_block @ np.stack(
                [b.hole_r_m * np.cos(ang), b.hole_r_m * np.sin(ang), np.zeros(16)]
            )
            rim_uv, rim_front = cam.project((rim.T - c_w) @ R_wc)
            u, v = float(uv[0, 0]), float(uv[0, 1])
            in_image = bool(front[0]) and 0.0 <= u <= cam.width - 1 and 0.0 <= v <= cam.height - 1
            los = p_w - c_w
            dist = float(np.linalg.norm(los))
            view_angle = math.degrees(math.acos(min(1.0, max(-1.0, los[2] / max(dist, 1e-12)))))
            facing = bool(c_w[2] < -b.thickness_m) and view_angle < TARGET_VISIBLE_MAX_ANGLE_DEG
            diam = float(2.0 * np.mean(np.hypot(*(rim_uv - uv).T))) if rim_front.all() else math.nan
            streak = (
                self._streaks(p_cam[None], v_cam, w_cam, blur_exposure_s, cam)[0]
                if blur_exposure_s > 0
                else np.zeros(2)
            )
            p_world = self.T_world_wall[:3, :3] @ p_w + self.T_world_wall[:3, 3]
            targets.append(
                TargetTruth(
                    index=i,
                    p_hole_world_m=(float(p_world[0]), float(p_world[1]), float(p_world[2])),
                    uv_px=(u, v) if front[0] else (math.nan, math.nan),
                    in_image=in_image,
                    visible=in_image and facing,
                    distance_m=dist,
                    view_angle_deg=view_angle,
                    hole_diameter_px=diam,
                    streak_px=float(np.hypot(*streak)),
                    masked=b.config.masked,
                )
            )
        ds = self.distractors
        p3 = np.concatenate([ds.xy_m, np.zeros((len(ds), 1))], axis=1)
        p_cam = (p3 - c_w) @ R_wc
        uv, front = cam.project(p_cam)
        inside = (
            front
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= cam.width - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= cam.height - 1)
        )
        inside &= bool(c_w[2] < 0.0)
        sel = np.flatnonzero(inside)
        dist = np.maximum(np.linalg.norm(p_cam[sel], axis=1), 1e-9)
        return FrameTruth(
            t_s=t_s,
            exposure_s=exposure_s,
            targets=tuple(targets),
            distractor_index=sel.astype(np.int64),
            distractor_kind=np.array(DISTRACTOR_KINDS)[ds.kind[sel]],
            distractor_uv_px=uv[sel],
            distractor_diameter_px=2.0 * ds.r_outer_m[sel] * cam.fx / dist,  # paraxial: enough to size them
        )

    # --- ToF --------------------------------------------------------------------------------------

    def render_tof(self, T_world_tof: ArrayLike, t_s: float = 0.0) -> F32:
        """Structured point cloud (height, width, 3) float32 in the ToF optical frame; NaN where invalid."""
        cfg = self.config.tof
        T = _as_pose(T_world_tof, "T_world_tof")
        T_wall_tof = self.T_wall_world @ T
        R_wt, c_w = T_wall_tof[:3, :3], T_wall_tof[:3, 3]
        rays = self._tof_rays
        dz = rays @ R_wt[2]  # z_W component of every ray
        in_front = bool(c_w[2] < 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where((dz > 1e-9) & in_front, -c_w[2] / dz, np.inf)
        cos_inc = dz / self._tof_ray_norm
        reflective = np.zeros(t.shape, dtype=bool)
        if in_front:
            self._tof_blocks(t, cos_inc, R_wt, c_w)
            reflective = self._tof_reflective(R_wt, c_w)

        rng = np.random.default_rng([self.seed, STREAM_TOF, _time_key(t_s)])
        range_m = t * self._tof_ray_norm
        valid = np.isfinite(range_m) & (range_m >= cfg.min_range_m) & (range_m <= cfg.max_range_m)
        valid &= cos_inc >= math.cos(math.radians(cfg.max_incidence_deg))
        valid &= ~reflective
        if cfg.specular_cone_deg > 0.0:
            b = self.config.board
            if b.size_m[0] > 0 and b.size_m[1] > 0:
                tt = np.where(np.isfinite(t), t, 0.0)
                px = c_w[0] + tt * (rays @ R_wt[0])
                py = c_w[1] + tt * (rays @ R_wt[1])
                on_board = (np.abs(px - b.center_m[0]) <= 0.5 * b.size_m[0]) & (
                    np.abs(py - b.center_m[1]) <= 0.5 * b.size_m[1]
                )
                valid &= ~(on_board & (cos_inc > math.cos(math.radians(cfg.specular_cone_deg))))
        if cfg.dropout_fraction > 0.0:
            valid &= rng.random(t.shape, dtype=np.float32) >= cfg.dropout_fraction
        noise = rng.standard_normal(t.shape, dtype=np.float32)
        depth = np.where(valid, t, np.nan) * (1.0 + cfg.noise_fraction * noise)
        if cfg.arm_polygon_px:
            if cfg.arm_mode == "points" and cfg.arm_range_m >= cfg.min_range_m:
                depth[self._arm] = (
                    cfg.arm_range_m
                    / self._tof_ray_norm[self._arm]
                    * (1.0 + cfg.noise_fraction * noise[self._arm])
                )
            else:
                depth[self._arm] = np.nan
        return (rays * depth[..., None]).astype(np.float32)

    def _tof_patch(
        self, pts_w: F64, R_wt: F64, c_w: F64, margin_px: float = 2.0
    ) -> tuple[I64, I64, I64, I64] | None:
        """ToF pixels covered by outlines pts_w (F, K, 3): (selected, shape of each pixel, u, v) or None."""
        tc = self.tof_camera
        boxes, ok = render.project_boxes(tc.project, (pts_w - c_w) @ R_wt, tc.width, tc.height, margin_px)
        sel = np.flatnonzero(ok)
        if len(sel) == 0:
            return None
        shape_idx, u, v = render.patch_pixels(boxes[sel])
        return sel, shape_idx, u, v

    def _tof_blocks(self, t: F64, cos_inc: F64, R_wt: F64, c_w: F64) -> None:
        """Replace the wall's depth and incidence (in place) where ToF rays meet a block, its hole or its paper."""
        for b in self._blocks:
            pts = self._outline_points(
                b.center_m[None, :2], np.array([b.bound_radius_m(0.0)]), -b.thickness_m
            )
            patch = self._tof_patch(pts, R_wt, c_w)
            if patch is None:
                continue
            _, _, u, v = patch
            d = b.R_wall_block.T @ R_wt @ self._tof_rays[v, u].T  # (3, N), block frame
            c_b = b.R_wall_block.T @ (c_w - b.center_m)
            t_box, face, hit, in_hole, _, t_bot = _block_hits(b, c_b, d)
            t_new = np.where(in_hole, t_bot, t_box)
            d_norm = np.sqrt(np.sum(d * d, axis=0))
            cos_new = np.abs(np.choose(face, [d[0], d[1], d[2]])) / d_norm
            cos_new = np.where(in_hole, np.abs(d[2]) / d_norm, cos_new)  # hole bottom faces the room
            use = hit & (t_new < t[v, u])
            if b.config.masked:
                paper, t_m = _paper_hits(b, c_b, d)
                paper &= t_m < np.where(use, t_new, t[v, u])
                t_new = np.where(paper, t_m, t_new)
                cos_new = np.where(paper, np.abs(d[2]) / d_norm, cos_new)
                use |= paper
            t[v[use], u[use]] = t_new[use]
            cos_inc[v[use], u[use]] = cos_new[use]

    def _tof_reflective(self, R_wt: F64, c_w: F64) -> NDArray[np.bool_]:
        """Pixels whose ray meets a reflective distractor (within reflective_bloom of its radius)."""
        tc = self.tof_camera
        mask = np.zeros((tc.height, tc.width), dtype=bool)
        ds = self.distractors
        refl = np.flatnonzero(ds.tof_reflective)
        if len(refl) == 0:
            return mask
        r = ds.r_outer_m[refl] * self.config.tof.reflective_bloom
        patch = self._tof_patch(self._outline_points(ds.xy_m[refl], r), R_wt, c_w, margin_px=1.0)
        if patch is None:
            return mask
        sel, shape_idx, u, v = patch
        f = sel[shape_idx]
        d = R_wt @ self._tof_rays[v, u].T
        t = render.ray_plane_z(c_w, d, 0.0)
        qx = c_w[0] + t * d[0] - ds.xy_m[refl[f], 0]
        qy = c_w[1] + t * d[1] - ds.xy_m[refl[f], 1]
        hit = (t > 0.0) & (qx * qx + qy * qy < r[f] ** 2)
        mask[v[hit], u[hit]] = True
        return mask
