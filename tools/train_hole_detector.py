"""Train the packaged hole detector (flightd/models/hole_yolo.onnx) on simulated frames, CPU only.

    .venv/bin/python tools/train_hole_detector.py                       # render (cached), train, export, evaluate
    .venv/bin/python tools/train_hole_detector.py --steps 300 --eval-frames 10   # quick smoke run
    .venv/bin/python tools/train_hole_detector.py --eval-only           # evaluate the shipped model vs blob

Thesis 3.1.1 fine-tuned YOLOv8n on ~300 hand-annotated images with heavy augmentation (A.2.1). Here
there are no real images and no pretrained weights, so a small YOLO-style network is trained from
scratch on frames of `flightd.sim.scene` with domain randomisation, and exported in the ultralytics
YOLOv8 detect layout so `flightd.perception.yolo.YoloDetector` runs it unchanged (A.2.2 pre/post).

Resolution. The hole is ~10 px wide at 1 m and ~3 px at 3 m in the 1440 x 1080 frame. A 640 x 480
input would leave 1.3 px at 3 m (and cv2.resize INTER_LINEAR at 0.44x aliases it away), so the model
takes the full frame letterboxed to 960 x 720 (scale 2/3, no padding): ~2 px at 3 m, 6.5 px at
1 m. 720 is not a multiple of 32, so the network's largest stride is 16 and the ONNX metadata says
`stride: 16`. Detections come from a stride-4 head (240 x 180 = 43200 anchors).

Data (deterministic from --seed; cached as .npz under --cache-dir, default out/hole_data/):
- `--train-scenes` scenes, each with a randomised SceneConfig (1-3 target blocks anywhere on the
  board, some masked, hole / block albedo, rotation; distractor densities 0-3x the defaults;
  lighting: ambient, lamp level / position, specular, gradient, vignetting, shadows, flicker; camera:
  read noise, full well, PSF, focus, white balance, JPEG), each rendered from `--frames-per-scene`
  random views (distance 0.7-3.5 m, azimuth +-50 deg, elevation +-35 deg, any roll, the hole anywhere
  in the image, exposure 0.5-2x, translational (0.15 m/s std) and rotational (0.25 rad/s std) motion blur
  in half the frames);
- every frame is letterboxed exactly as YoloDetector does (`letterbox_geometry` / `letterbox_image`),
  and crops of CROP_STORE_PX are kept: two around each visible hole (random placement), one around
  each of up to HARD_NEGATIVES distractors in view (hard negatives) and one anywhere. Labels: box centre = truth uv, side =
  max(hole_diameter_px, MIN_BOX_SRC_PX) in source pixels, mapped to input pixels. Targets in the image
  but not `visible` (viewed past 85 deg) are "ignore" regions: no loss near them.

Model (`HoleNet`): Conv-BN-SiLU blocks, stride 2/4/8/16 backbone with residual 3x3 blocks, a small
top-down neck to stride 4, and a CenterNet-style head: one class logit and (dx, dy, log w, log h) per
stride-4 cell. Training: penalty-reduced focal loss on a Gaussian centre heatmap + L1 on the centre
offset and log size at the cells near each hole; augmentation on 96 x 96 crops: random shift, flips,
90 deg rotations, brightness / contrast / gamma, Gaussian blur, sensor noise, random erasing.
The export wrapper decodes boxes to input pixels, applies the sigmoid, and keeps only each 3 x 3 local
maximum of the score map (in-graph peak extraction: the boxes are so small that the decoder's IoU NMS
cannot merge neighbouring cells), giving 1 x 5 x 43200 = the YOLOv8 export layout. Scores are
calibrated at export (`fold_score_shift`): the raw `--operating-point` (0.7) is reported as 0.25, so
YoloConfig's default conf_threshold is the operating point; the distractors (look-alikes by design)
score mostly 0.5-0.7 raw. Weights are also saved as <cache-dir>/hole_net_seed<seed>.pt.

Evaluation: held-out scenes (other seeds), default and randomised configs, perpendicular-ish views
at ~1 / 2 / 3 m; the ONNX model through YoloDetector (1 ORT thread) and BlobDetector (defaults) on the
same frames; hit = a detection within max(4 px, hole diameter) of a visible hole.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightd.msgs import Detection2D  # noqa: E402
from flightd.perception.blob import BlobDetector  # noqa: E402
from flightd.perception.yolo import (  # noqa: E402
    PACKAGED_MODEL,
    Letterbox,
    YoloConfig,
    YoloDetector,
    letterbox_geometry,
    letterbox_image,
)
from flightd.sim.scene import (  # noqa: E402
    DarkDotsConfig,
    DistractorsConfig,
    FrameTruth,
    LightingConfig,
    MarkersConfig,
    PlugRemnantsConfig,
    RgbSensorConfig,
    Scene,
    SceneConfig,
    ScrewHolesConfig,
    TargetConfig,
)

INPUT_HW_PX = (720, 960)  # network input (height, width): 1440 x 1080 at 2/3, no letterbox padding
MODEL_STRIDE_PX = 16  # largest backbone stride (720 is not a multiple of 32)
HEAD_STRIDE_PX = 4  # detection grid
SRC_HW_PX = (1080, 1440)
CROP_STORE_PX = 128  # stored crops (input pixels); training crops are cut from these
CROP_TRAIN_PX = 96
MIN_BOX_SRC_PX = 4.0  # label box side at least this (source pixels)
MAX_BOXES = 6  # label rows per crop
LABEL, IGNORE = 1, 2
DEFAULT_CONF = 0.25  # YoloConfig.conf_threshold default; the export maps the operating point onto it
HARD_NEGATIVES = 4  # crops around distinct distractors in view, per frame
DATA_VERSION = 2  # bump when the rendering / labelling below changes, to invalidate the cache

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]


# --- data -----------------------------------------------------------------------------------------


def random_scene_config(rng: np.random.Generator) -> SceneConfig:
    """A SceneConfig with every difficulty knob drawn at random (domain randomisation)."""
    n_targets = int(rng.choice([1, 1, 2, 3]))
    targets = []
    for i in range(n_targets):
        # Spread blocks over the board (3.6 x 1.8 m centred at (0, -0.1)), at least ~0.4 m apart.
        x = -1.2 + 2.4 * (i + rng.uniform(0.2, 0.8)) / n_targets
        hole_d = rng.uniform(0.007, 0.009)
        targets.append(
            TargetConfig(
                position_m=(float(x), float(rng.uniform(-0.7, 0.5))),
                rotation_deg=float(rng.uniform(-180.0, 180.0)),
                hole_diameter_m=float(hole_d),
                hole_depth_m=float(rng.uniform(0.006, 0.012)),
                block_albedo=float(rng.uniform(0.7, 0.95)),
                block_gloss=float(rng.uniform(0.05, 0.6)),
                hole_albedo=float(rng.uniform(0.02, 0.12)),
                hole_wall_albedo=float(rng.uniform(0.06, 0.25)),
                rim_width_m=float(rng.choice([0.0, rng.uniform(0.0005, 0.0015)])),
                rim_albedo=float(rng.uniform(0.2, 0.5)),
                masked=bool(rng.random() < 0.3),
                mask_radius_m=float(rng.uniform(0.025, 0.06)),
            )
        )

    def dens(default: float) -> float:
        return float(default * rng.uniform(0.0, 3.0))

    distractors = DistractorsConfig(
        dark_dots=DarkDotsConfig(density_per_m2=dens(1.2)),
        markers=MarkersConfig(density_per_m2=dens(0.4)),
        plug_remnants=PlugRemnantsConfig(density_per_m2=dens(0.5)),
        screw_holes=ScrewHolesConfig(density_per_m2=dens(0.4)),
        keepout_m=float(rng.uniform(0.03, 0.08)),
    )
    lighting = LightingConfig(
        ambient=float(rng.uniform(0.2, 0.8)),
        lamp_position_m=(
            float(rng.uniform(-2.0, 2.0)),
            float(rng.uniform(-2.5, 0.5)),
            float(rng.uniform(-3.5, -1.0)),
        ),
        lamp_level=float(rng.uniform(0.1, 1.0)),
        gradient_per_m=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15))),
        specular_level=float(rng.uniform(0.0, 1.0)),
        shininess=float(rng.uniform(20.0, 150.0)),
        vignetting=float(rng.uniform(0.05, 0.5)),
        flicker_amplitude=float(rng.uniform(0.0, 0.08)),
        drift_amplitude=float(rng.uniform(0.0, 0.15)),
        shadow_strength=float(rng.uniform(0.2, 0.9)),
    )
    wb = rng.uniform(0.85, 1.15, size=3)
    camera = RgbSensorConfig(
        white_level=float(rng.uniform(0.6, 1.0)),
        full_well_e=float(rng.uniform(2000.0, 10000.0)),
        read_noise=float(rng.uniform(0.001, 0.01)),
        white_balance_bgr=(float(wb[0]), float(wb[1]), float(wb[2])),
        psf_sigma_px=float(rng.uniform(0.4, 1.2)),
        focus_distance_m=float(rng.uniform(0.8, 3.0)),
        defocus_sigma_px_per_diopter=float(rng.uniform(0.5, 2.0)),
        jpeg_quality=int(rng.choice([0, 0, int(rng.integers(60, 96))])),
    )
    return SceneConfig(targets=tuple(targets), distractors=distractors, lighting=lighting, camera=camera)


@dataclass(frozen=True, slots=True)
class View:
    """One camera pose and motion for a frame."""

    T_world_cam: NDArray[np.float64]
    v_mps: tuple[float, float, float]
    w_radps: tuple[float, float, float]
    exposure_s: float
    t_s: float


def random_view(scene: Scene, rng: np.random.Generator, distance_m: float | None = None) -> View:
    """A random view of one of the scene's targets: hand-held-ish pose, the hole anywhere in the image.

    With `distance_m` (evaluation) the view is near-perpendicular at that distance (+-5 %).
    """
    index = int(rng.integers(len(scene.config.targets)))
    if distance_m is None:
        d = float(rng.uniform(0.7, 3.5))
        az, el, roll = rng.uniform(-50, 50), rng.uniform(-35, 35), rng.uniform(-180, 180)
        spread = 0.45
    else:
        d = distance_m * float(rng.uniform(0.95, 1.05))
        az, el, roll = rng.uniform(-20, 20), rng.uniform(-15, 15), rng.uniform(-180, 180)
        spread = 0.3
    off = (float(rng.uniform(-spread, spread) * d), float(rng.uniform(-0.75 * spread, 0.75 * spread) * d))
    T = scene.view_of_target(d, float(az), float(el), float(roll), index=index, offset_m=off)
    moving = rng.random() < (0.5 if distance_m is None else 0.3)
    v = tuple(float(x) for x in rng.normal(0.0, 0.15, 3)) if moving else (0.0, 0.0, 0.0)
    w = tuple(float(x) for x in rng.normal(0.0, 0.25, 3)) if moving else (0.0, 0.0, 0.0)
    exposure = scene.config.camera.exposure_ref_s * float(np.exp(rng.uniform(math.log(0.5), math.log(2.0))))
    return View(T, v, w, exposure, float(rng.uniform(0.0, 100.0)))  # type: ignore[arg-type]


def render(scene: Scene, view: View) -> tuple[U8, FrameTruth]:
    """Render one frame of a view."""
    return scene.render_rgb(view.T_world_cam, view.v_mps, view.w_radps, view.exposure_s, view.t_s)


def frame_labels(truth: FrameTruth, box: Letterbox) -> NDArray[np.float64]:
    """(K, 5) rows cx, cy, w, h (input pixels), flag LABEL / IGNORE for the targets in the image."""
    rows = []
    for t in truth.targets:
        if not t.in_image or not all(math.isfinite(x) for x in t.uv_px):
            continue
        side = max(float(t.hole_diameter_px), MIN_BOX_SRC_PX)
        u, v = t.uv_px[0] + 0.5, t.uv_px[1] + 0.5  # pixel-index -> continuous coordinates
        x1, y1, x2, y2 = box.to_input([[u - side / 2, v - side / 2, u + side / 2, v + side / 2]])[0]
        rows.append([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, LABEL if t.visible else IGNORE])
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


def cut_crops(
    image: U8, labels: NDArray[np.float64], truth: FrameTruth, box: Letterbox, rng: np.random.Generator
) -> list[tuple[U8, NDArray[np.float32]]]:
    """Crops of the letterboxed frame (see the module doc) with their label rows in crop pixels."""
    h, w = image.shape[:2]
    s = CROP_STORE_PX
    centres: list[tuple[float, float]] = []
    for cx, cy, _, _, flag in labels:
        if flag == LABEL:
            for _ in range(2):
                centres.append((cx + rng.uniform(-0.4, 0.4) * s, cy + rng.uniform(-0.4, 0.4) * s))
    n_d = len(truth.distractor_uv_px)
    for i in rng.permutation(n_d)[:HARD_NEGATIVES]:
        u, v = truth.distractor_uv_px[i]
        p = box.to_input([[u + 0.5, v + 0.5, u + 0.5, v + 0.5]])[0]
        centres.append((p[0] + rng.uniform(-0.3, 0.3) * s, p[1] + rng.uniform(-0.3, 0.3) * s))
    centres.append((rng.uniform(0, w), rng.uniform(0, h)))
    out = []
    for cx, cy in centres:
        x0 = int(np.clip(round(cx - s / 2), 0, w - s))
        y0 = int(np.clip(round(cy - s / 2), 0, h - s))
        crop = np.ascontiguousarray(image[y0 : y0 + s, x0 : x0 + s])
        rows = np.zeros((MAX_BOXES, 5), dtype=np.float32)
        k = 0
        for lx, ly, lw, lh, flag in labels:
            if x0 - lw <= lx < x0 + s + lw and y0 - lh <= ly < y0 + s + lh and k < MAX_BOXES:
                rows[k] = (lx - x0, ly - y0, lw, lh, flag)
                k += 1
        out.append((crop, rows))
    return out


def build_dataset(
    seeds: list[int], frames_per_scene: int, rng_seed: int, desc: str
) -> tuple[U8, NDArray[np.float32]]:
    """Render the scenes and cut crops: (M, S, S, 3) uint8 BGR and (M, MAX_BOXES, 5) labels."""
    box = letterbox_geometry(SRC_HW_PX, INPUT_HW_PX, MODEL_STRIDE_PX)
    crops: list[U8] = []
    labels: list[NDArray[np.float32]] = []
    with tqdm(total=len(seeds) * frames_per_scene, desc=desc, unit="frame") as bar:
        for seed in seeds:
            rng = np.random.default_rng([rng_seed, seed])
            scene = Scene(random_scene_config(rng), seed=seed)
            for _ in range(frames_per_scene):
                image, truth = render(scene, random_view(scene, rng))
                lb = letterbox_image(image, box)
                for c, r in cut_crops(lb, frame_labels(truth, box), truth, box, rng):
                    crops.append(c)
                    labels.append(r)
                bar.update()
    return np.stack(crops), np.stack(labels)


def cached_dataset(
    cache_dir: Path, seeds: list[int], frames_per_scene: int, rng_seed: int, desc: str
) -> tuple[U8, NDArray[np.float32]]:
    """build_dataset through an .npz cache keyed by everything that determines its content."""
    key = json.dumps([DATA_VERSION, seeds, frames_per_scene, rng_seed, INPUT_HW_PX, CROP_STORE_PX])
    path = cache_dir / f"{desc}_{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return z["crops"], z["labels"]
    crops, labels = build_dataset(seeds, frames_per_scene, rng_seed, desc)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, crops=crops, labels=labels)
    tmp.replace(path)
    return crops, labels


# --- model ----------------------------------------------------------------------------------------

import torch  # noqa: E402  (after the data code: rendering-only uses need no torch import cost)
import torch.nn.functional as F  # noqa: E402
from torch import Tensor, nn  # noqa: E402


class ConvBnAct(nn.Module):
    """Conv2d (no bias) + BatchNorm + SiLU, 'same' padding: the YOLOv8 Conv block."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


class Residual(nn.Module):
    """x + Conv(Conv(x)): the YOLOv8 bottleneck with shortcut."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = ConvBnAct(c, c, 3)
        self.b = ConvBnAct(c, c, 3)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.b(self.a(x))


class HoleNet(nn.Module):
    """Backbone to stride 16, top-down neck to stride 4, centre / box head; raw maps out.

    forward(x) -> (logit (B, 1, H/4, W/4), box (B, 4, H/4, W/4)) with box = (dx, dy, log w, log h):
    centre = (cell + sigmoid(d) * 3 - 1) * 4, side = exp(log side) * 4, input pixels.
    """

    def __init__(self, width: tuple[int, int, int, int] = (16, 24, 48, 64)) -> None:
        super().__init__()
        c1, c2, c3, c4 = width
        self.stem = ConvBnAct(3, c1, 3, 2)  # /2
        self.down2 = ConvBnAct(c1, c2, 3, 2)  # /4: kept thin, 43200 cells at 960 x 720
        self.down3 = nn.Sequential(ConvBnAct(c2, c3, 3, 2), Residual(c3))  # /8
        self.down4 = nn.Sequential(ConvBnAct(c3, c4, 3, 2), Residual(c4))  # /16: context
        self.lat3 = ConvBnAct(c3 + c4, c3, 1)
        self.lat2 = ConvBnAct(c2 + c3, c2, 1)
        self.fuse2 = ConvBnAct(c2, c2, 3)
        self.head = ConvBnAct(c2, c2, 3)
        self.cls = nn.Conv2d(c2, 1, 1)
        self.box = nn.Conv2d(c2, 4, 1)
        cls_bias, box_bias = self.cls.bias, self.box.bias
        assert cls_bias is not None and box_bias is not None  # Conv2d(bias=True)
        nn.init.constant_(cls_bias, -4.6)  # prior 0.01: focal loss starts stable
        nn.init.zeros_(self.box.weight)
        nn.init.zeros_(box_bias)
        with torch.no_grad():
            box_bias[2:] = math.log(5.0 / HEAD_STRIDE_PX)  # ~5 input px boxes at start

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        p2 = self.down2(self.stem(x))
        p3 = self.down3(p2)
        p4 = self.down4(p3)
        n3 = self.lat3(torch.cat([p3, F.interpolate(p4, scale_factor=2.0, mode="nearest")], 1))
        n2 = self.lat2(torch.cat([p2, F.interpolate(n3, scale_factor=2.0, mode="nearest")], 1))
        f = self.head(self.fuse2(n2))
        return self.cls(f), self.box(f)


class ExportWrapper(nn.Module):
    """HoleNet -> the ultralytics YOLOv8 detect export: (1, 4 + 1, N) rows cx, cy, w, h, score.

    Scores are sigmoid'ed and zeroed where a cell is not the maximum of its 3 x 3 neighbourhood, so each
    hole yields one candidate (boxes of a few pixels do not overlap enough for IoU NMS to merge them).
    """

    grid: Tensor  # (1, 2, gh, gw) cell column and row, a buffer

    def __init__(self, net: HoleNet, input_hw: tuple[int, int]) -> None:
        super().__init__()
        self.net = net
        gh, gw = input_hw[0] // HEAD_STRIDE_PX, input_hw[1] // HEAD_STRIDE_PX
        gy, gx = torch.meshgrid(
            torch.arange(gh, dtype=torch.float32), torch.arange(gw, dtype=torch.float32), indexing="ij"
        )
        self.register_buffer("grid", torch.stack([gx, gy])[None])  # (1, 2, gh, gw)

    def forward(self, x: Tensor) -> Tensor:
        logit, box = self.net(x)
        score = torch.sigmoid(logit)
        peak = (F.max_pool2d(score, 3, 1, 1) == score).to(score.dtype)
        xy = (self.grid + torch.sigmoid(box[:, :2]) * 3.0 - 1.0) * HEAD_STRIDE_PX
        wh = torch.exp(box[:, 2:].clamp(-4.0, 4.0)) * HEAD_STRIDE_PX
        out = torch.cat([xy, wh, score * peak], 1)
        return out.flatten(2)


# --- targets and loss -----------------------------------------------------------------------------


def make_targets(labels: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Label rows (B, K, 5) in crop pixels -> heatmap (B, 1, h, w), valid mask, box targets (B, 4, h, w), box weight.

    Heatmap: a Gaussian (sigma from the box side, >= 0.7 cells) per hole, exactly 1 at the cell that
    holds the centre. Ignore rows mask out a 5 x 5 cell neighbourhood. Box targets at cells within one
    cell of a centre: d = centre / 4 - cell (in (-1, 2)) and log(side / 4).
    """
    b, k = labels.shape[:2]
    gh, gw = hw[0] // HEAD_STRIDE_PX, hw[1] // HEAD_STRIDE_PX
    heat = torch.zeros(b, 1, gh, gw)
    valid = torch.ones(b, 1, gh, gw)
    tbox = torch.zeros(b, 4, gh, gw)
    wbox = torch.zeros(b, 1, gh, gw)
    gy, gx = torch.meshgrid(
        torch.arange(gh, dtype=torch.float32), torch.arange(gw, dtype=torch.float32), indexing="ij"
    )
    for i in range(b):
        for j in range(k):
            cx, cy, w, h, flag = labels[i, j].tolist()
            if flag == 0:
                continue
            fx, fy = cx / HEAD_STRIDE_PX, cy / HEAD_STRIDE_PX  # continuous cell coordinates
            ix, iy = math.floor(fx), math.floor(fy)
            if flag == IGNORE:
                near = ((gx - ix).abs() <= 2) & ((gy - iy).abs() <= 2)
                valid[i, 0][near] = 0.0
                continue
            sigma = max(0.7, 0.25 * (w + h) / 2 / HEAD_STRIDE_PX)
            g = torch.exp(-((gx + 0.5 - fx) ** 2 + (gy + 0.5 - fy) ** 2) / (2 * sigma**2))
            heat[i, 0] = torch.maximum(heat[i, 0], g)
            if 0 <= ix < gw and 0 <= iy < gh:
                heat[i, 0, iy, ix] = 1.0
            near = ((gx - ix).abs() <= 1) & ((gy - iy).abs() <= 1)
            wgt = torch.where(near, g, torch.zeros_like(g))
            upd = wgt > wbox[i, 0]
            wbox[i, 0][upd] = wgt[upd]
            tbox[i, 0][upd] = (fx - gx)[upd]
            tbox[i, 1][upd] = (fy - gy)[upd]
            tbox[i, 2][upd] = math.log(w / HEAD_STRIDE_PX)
            tbox[i, 3][upd] = math.log(h / HEAD_STRIDE_PX)
    return heat, valid, tbox, wbox


def detection_loss(
    logit: Tensor, box: Tensor, heat: Tensor, valid: Tensor, tbox: Tensor, wbox: Tensor
) -> tuple[Tensor, Tensor]:
    """(focal heatmap loss, box L1 loss), each normalised by the number of holes (>= 1)."""
    p = torch.sigmoid(logit).clamp(1e-5, 1 - 1e-5)
    pos = (heat >= 1.0).float()
    n = pos.sum().clamp(min=1.0)
    loss_pos = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    loss_neg = -(torch.log(1 - p) * p**2 * (1 - heat) ** 4 * (1 - pos) * valid).sum()
    pred_d = torch.sigmoid(box[:, :2]) * 3.0 - 1.0
    l1 = (pred_d - tbox[:, :2]).abs().sum(1, keepdim=True) + 0.5 * (box[:, 2:] - tbox[:, 2:]).abs().sum(
        1, keepdim=True
    )
    loss_box = (l1 * wbox).sum() / wbox.sum().clamp(min=1.0)
    return (loss_pos + loss_neg) / n, loss_box


# --- augmentation ---------------------------------------------------------------------------------


def augment_batch(crops: U8, labels: NDArray[np.float32], rng: np.random.Generator) -> tuple[Tensor, Tensor]:
    """Random CROP_TRAIN_PX crops + geometric and photometric augmentation -> (B, 3, s, s) RGB [0, 1], labels."""
    b = crops.shape[0]
    s, S = CROP_TRAIN_PX, CROP_STORE_PX
    out = np.empty((b, s, s, 3), dtype=np.uint8)
    lab = labels.copy()
    for i in range(b):
        rows = lab[i]
        labelled = rows[:, 4] == LABEL
        if labelled.any() and rng.random() < 0.9:  # keep a hole inside, away from the edge
            cx, cy = rows[np.flatnonzero(labelled)[0], :2]
            x0 = int(np.clip(rng.integers(int(cx) - s + 8, int(cx) - 8 + 1), 0, S - s))
            y0 = int(np.clip(rng.integers(int(cy) - s + 8, int(cy) - 8 + 1), 0, S - s))
        else:
            x0, y0 = int(rng.integers(0, S - s + 1)), int(rng.integers(0, S - s + 1))
        img = crops[i, y0 : y0 + s, x0 : x0 + s]
        rows[:, 0] -= x0
        rows[:, 1] -= y0
        if rng.random() < 0.5:  # horizontal flip (continuous coordinates: x -> s - x)
            img = img[:, ::-1]
            rows[:, 0] = s - rows[:, 0]
        if rng.random() < 0.5:
            img = img[::-1]
            rows[:, 1] = s - rows[:, 1]
        if rng.random() < 0.5:  # transpose (with the flips: all 8 right-angle symmetries)
            img = img.transpose(1, 0, 2)
            rows[:, [0, 1, 2, 3]] = rows[:, [1, 0, 3, 2]]
        if rng.random() < 0.2:  # random erasing of a patch that holds no hole centre
            ew, eh = rng.integers(8, 32, size=2)
            ex, ey = int(rng.integers(0, s - ew)), int(rng.integers(0, s - eh))
            inside = (
                (rows[:, 4] > 0)
                & (rows[:, 0] >= ex - 4)
                & (rows[:, 0] < ex + ew + 4)
                & (rows[:, 1] >= ey - 4)
                & (rows[:, 1] < ey + eh + 4)
            )
            if not inside.any():
                img = img.copy()
                img[ey : ey + eh, ex : ex + ew] = rng.integers(0, 256)
        out[i] = img
        outside = (rows[:, 0] < 0) | (rows[:, 0] >= s) | (rows[:, 1] < 0) | (rows[:, 1] >= s)
        rows[outside & (rows[:, 4] == LABEL), 4] = 0  # the centre left the crop: not a label here
    x = torch.from_numpy(out[..., ::-1].copy()).permute(0, 3, 1, 2).float() / 255.0  # BGR -> RGB
    # photometric: gamma, contrast, brightness, blur, noise (per image)
    gamma = torch.from_numpy(np.exp(rng.uniform(-0.4, 0.4, b))).float().view(b, 1, 1, 1)
    x = x.clamp(1e-4, 1.0) ** gamma
    contrast = torch.from_numpy(rng.uniform(0.6, 1.4, b)).float().view(b, 1, 1, 1)
    bright = torch.from_numpy(rng.uniform(-0.15, 0.15, b)).float().view(b, 1, 1, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean + bright
    chan = torch.from_numpy(rng.uniform(0.93, 1.07, (b, 3))).float().view(b, 3, 1, 1)
    x = x * chan
    sig = rng.uniform(0.3, 1.2)
    if rng.random() < 0.3:  # the whole batch one blur width (one conv), 30 % of the batches
        r = np.arange(-2, 3)
        k1 = np.exp(-(r**2) / (2 * sig**2))
        k1 /= k1.sum()
        k = torch.from_numpy(np.outer(k1, k1)).float().view(1, 1, 5, 5).repeat(3, 1, 1, 1)
        x = F.conv2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), k, groups=3)
    noise = torch.from_numpy(rng.uniform(0.0, 0.03, b)).float().view(b, 1, 1, 1)
    x = x + noise * torch.from_numpy(rng.standard_normal(x.shape, dtype=np.float32))
    x = (x.clamp(0.0, 1.0) * 255.0).round() / 255.0  # back onto the 8-bit grid the detector sees
    return x, torch.from_numpy(lab)


# --- training -------------------------------------------------------------------------------------


def train(
    net: HoleNet, crops: U8, labels: NDArray[np.float32], steps: int, batch: int, lr: float, seed: int
) -> list[float]:
    """AdamW + one-cycle; half of each batch holds a hole. Returns the loss per step."""
    rng = np.random.default_rng([seed, 7])
    has_hole = np.flatnonzero((labels[:, :, 4] == LABEL).any(axis=1))
    no_hole = np.flatnonzero(~(labels[:, :, 4] == LABEL).any(axis=1))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=5e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    losses: list[float] = []
    net.train()
    bar = tqdm(range(steps), desc="train", unit="step")
    for step in bar:
        n_pos = batch // 2
        idx = np.concatenate(
            [rng.choice(has_hole, n_pos), rng.choice(no_hole if len(no_hole) else has_hole, batch - n_pos)]
        )
        x, lab = augment_batch(crops[idx], labels[idx], rng)
        heat, valid, tbox, wbox = make_targets(lab, (CROP_TRAIN_PX, CROP_TRAIN_PX))
        logit, box = net(x)
        l_cls, l_box = detection_loss(logit, box, heat, valid, tbox, wbox)
        loss = l_cls + 2.0 * l_box
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if step % 20 == 0:
            bar.set_postfix(cls=f"{float(l_cls):.3f}", box=f"{float(l_box):.3f}")
    net.eval()
    return losses


def fold_score_shift(model: Any, operating_point: float) -> None:
    """Calibrate the exported scores so YoloConfig's default conf_threshold (0.25) is `operating_point`.

    Subtracts logit(operating_point) - logit(0.25) from the bias of the class-logit convolution
    (`net.cls.bias`) in place: a monotone re-mapping of the score (ranking, boxes and peaks unchanged),
    so a raw score of `operating_point` is exported as 0.25.
    """
    import onnx.numpy_helper as nh

    def logit(p: float) -> float:
        return math.log(p / (1.0 - p))

    shift = np.float32(logit(operating_point) - logit(DEFAULT_CONF))
    for init in model.graph.initializer:
        if init.name == "net.cls.bias":
            init.CopyFrom(nh.from_array((nh.to_array(init) - shift).astype(np.float32), init.name))
            return
    raise RuntimeError("exported graph has no net.cls.bias initialiser")


def export_onnx(net: HoleNet, path: Path, input_hw: tuple[int, int], operating_point: float) -> None:
    """Static 1x3xHxW export, opset 17, calibrated scores, with the ultralytics metadata YoloDetector reads."""
    import onnx

    wrapper = ExportWrapper(net, input_hw).eval()
    x = torch.zeros(1, 3, *input_hw)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(
        wrapper,
        (x,),
        str(tmp),
        dynamo=False,
        opset_version=17,
        input_names=["images"],
        output_names=["output0"],
        do_constant_folding=True,
    )
    model = onnx.load(str(tmp))
    fold_score_shift(model, operating_point)
    meta = {
        "description": "flightd hole detector (tools/train_hole_detector.py), trained on flightd.sim frames",
        "task": "detect",
        "imgsz": str(list(input_hw)),
        "names": str({0: "hole"}),
        "stride": str(MODEL_STRIDE_PX),
        "batch": "1",
    }
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    tmp.unlink()


# --- evaluation -----------------------------------------------------------------------------------


@dataclass
class Rates:
    """Counts of one detector at one distance."""

    targets: int = 0  # visible holes
    hits: int = 0
    true_dets: int = 0
    false_dets: int = 0

    def row(self) -> str:
        rate = 100.0 * self.hits / max(self.targets, 1)
        fpt = self.false_dets / max(self.true_dets, 1)
        return f"TP {rate:5.1f} % ({self.hits}/{self.targets}), {fpt:5.2f} false per true ({self.false_dets} false)"


def score_frame(dets: tuple[Detection2D, ...], truth: FrameTruth, r: Rates) -> None:
    """Add one frame to r: hit = a detection within max(4 px, hole diameter) of a visible hole."""
    vis = [t for t in truth.targets if t.visible]
    used = np.zeros(len(dets), dtype=bool)
    for t in vis:
        r.targets += 1
        tol = max(4.0, t.hole_diameter_px)
        near = [i for i, d in enumerate(dets) if math.hypot(d.u_px - t.uv_px[0], d.v_px - t.uv_px[1]) <= tol]
        if near:
            r.hits += 1
            used[near] = True
    r.true_dets += int(used.sum())
    r.false_dets += int((~used).sum())


def evaluate(
    model_path: Path,
    seeds: list[int],
    frames: int,
    rng_seed: int,
    distances: tuple[float, ...],
    thresholds: tuple[float, ...] = (0.25,),
) -> dict[str, dict[float, Rates]]:
    """TP rate and false detections per true detection, YOLO vs blob, on held-out frames per distance.

    Half of the scenes use the default SceneConfig, half a randomised one (never seen in training).
    The model runs once per frame at the lowest threshold; the keys "yolo@<t>" keep the hits scoring
    above each threshold t (equivalent to running at t: the in-graph peak extraction leaves NMS idle).
    """
    yolo = YoloDetector(YoloConfig(model_path=str(model_path), conf_threshold=min(thresholds)))
    blob = BlobDetector()
    names = [f"yolo@{t:g}" for t in thresholds] + ["blob"]
    out: dict[str, dict[float, Rates]] = {name: {d: Rates() for d in distances} for name in names}
    lat: list[float] = []
    per_scene = max(1, frames // len(seeds))
    with tqdm(total=per_scene * len(seeds) * len(distances), desc="eval", unit="frame") as bar:
        for k, seed in enumerate(seeds):
            rng = np.random.default_rng([rng_seed, seed, 99])
            cfg = SceneConfig() if k % 2 == 0 else random_scene_config(rng)
            scene = Scene(cfg, seed=seed)
            for d in distances:
                for _ in range(per_scene):
                    image, truth = render(scene, random_view(scene, rng, d))
                    t0 = time.perf_counter()
                    dets = yolo.find(image)
                    lat.append(time.perf_counter() - t0)
                    for t in thresholds:
                        kept = tuple(h for h in dets if h.confidence > t)
                        score_frame(kept, truth, out[f"yolo@{t:g}"][d])
                    score_frame(blob.find(image), truth, out["blob"][d])
                    bar.update()
    print(
        f"YoloDetector.find median {1e3 * statistics.median(lat):.1f} ms (1 ORT thread, letterbox + run + decode)"
    )
    return out


def ort_latency_ms(model_path: Path, repeats: int = 30) -> float:
    """Median YoloDetector.find on one full 1440 x 1080 frame, one ORT thread."""
    yolo = YoloDetector(YoloConfig(model_path=str(model_path)))
    scene = Scene(SceneConfig(), seed=1)
    image, _ = scene.render_rgb(scene.view_of_target(1.5))
    yolo.find(image)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        yolo.find(image)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


# --- main -----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0, help="seeds data, augmentation and weights")
    ap.add_argument("--train-scenes", type=int, default=60)
    ap.add_argument("--frames-per-scene", type=int, default=30)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument(
        "--threads", type=int, default=1, help="torch / OpenCV threads (1 was fastest on 2 shared cores)"
    )
    ap.add_argument("--cache-dir", type=Path, default=ROOT / "out" / "hole_data")
    ap.add_argument("--out", type=Path, default=PACKAGED_MODEL, help="ONNX file to write")
    ap.add_argument("--eval-scenes", type=int, default=6, help="held-out scenes (seeds 10000+)")
    ap.add_argument("--eval-frames", type=int, default=60, help="held-out frames per distance")
    ap.add_argument(
        "--operating-point",
        type=float,
        default=0.7,
        help="raw score that the exported model reports as 0.25 (YoloConfig's default threshold)",
    )
    ap.add_argument(
        "--conf", default="0.25,0.5", help="YOLO score thresholds to report (0.25: YoloConfig default)"
    )
    ap.add_argument("--eval-only", action="store_true", help="evaluate --out without training")
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    cv2.setNumThreads(args.threads)

    if not args.eval_only:
        t0 = time.perf_counter()
        seeds = [args.seed * 1000 + i for i in range(args.train_scenes)]
        crops, labels = cached_dataset(args.cache_dir, seeds, args.frames_per_scene, args.seed, "train")
        n_pos = int((labels[:, :, 4] == LABEL).any(axis=1).sum())
        print(f"data: {len(crops)} crops ({n_pos} with a hole) in {time.perf_counter() - t0:.0f} s")
        net = HoleNet()
        print(f"HoleNet: {sum(p.numel() for p in net.parameters()) / 1e3:.1f} k parameters")
        t1 = time.perf_counter()
        losses = train(net, crops, labels, args.steps, args.batch, args.lr, args.seed)
        train_s = time.perf_counter() - t1
        tail = losses[-100:]
        print(
            f"training: {args.steps} steps in {train_s / 60:.1f} min, final loss {statistics.mean(tail):.3f}"
        )
        ckpt = args.cache_dir / f"hole_net_seed{args.seed}.pt"
        torch.save(net.state_dict(), ckpt)
        print(f"weights: {ckpt}")
        export_onnx(net, args.out, INPUT_HW_PX, args.operating_point)
        print(f"exported {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")

    print(
        f"latency: YoloDetector.find median {ort_latency_ms(args.out):.1f} ms on a 1440 x 1080 frame, 1 ORT thread"
    )
    distances = (1.0, 2.0, 3.0)
    seeds = [10000 + i for i in range(args.eval_scenes)]
    thresholds = tuple(float(t) for t in args.conf.split(","))
    res = evaluate(args.out, seeds, args.eval_frames, args.seed, distances, thresholds)
    for name, by_distance in res.items():
        for d, r in by_distance.items():
            print(f"{name:10s} {d:.0f} m: {r.row()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
