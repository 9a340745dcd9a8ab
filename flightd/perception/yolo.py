"""ONNX YOLO detector (thesis 3.1.1, A.2.2): letterbox, onnxruntime inference, decode, top-k, NMS.

Pure core: `YoloDetector(config).find(image)` takes one RGB-camera image and returns its hits; apart
from loading the model at construction it reads no clock, socket or file. The daemon uses it through
`flightd.perception.detector.make_detector`, which adds frame ids, timing and counters.

Accepted models: an ultralytics YOLOv8 / YOLO11 detect export (`yolo export format=onnx`), or anything
with the same contract: one input 1x3xHxW, RGB, float32 or float16 in [0, 1], letterboxed with grey 114;
one output 1 x (4 + C) x N (the ultralytics layout) or 1 x N x (4 + C) (transposed), rows
cx, cy, w, h in network-input pixels followed by C class scores that are already sigmoid'ed (no
objectness column). The input size is read from the model when it is static; class names, stride and
task come from the ultralytics metadata (`names`, `stride`, `task`) when present. NMS-inside exports
(`nms=True`, YOLOv10 end-to-end, 1 x 300 x 6) and segmentation / pose exports are refused at
construction with the shape that was found and the one expected.

Frames and units:
- input image: raw (distorted) pixels of the RGB camera, HxWx3 uint8 BGR or HxW uint8 grey;
- network input: letterboxed pixels; box edges are continuous coordinates (pixel i spans [i, i + 1)),
  which is how YOLO labels and cv2.resize geometry work: x_in = x_src * scale_x + pad_left;
- output Detection2D: raw full-resolution pixels in pixel-index convention (the centre of the top-left
  pixel is (0, 0), as in OpenCV keypoints and flightd.perception.camera), so u_px = cx_src - 0.5.

Errors: construction raises ModelError (a ConfigError, so start-up stops with the message) for a missing
or unreadable model, unavailable execution providers, or an input / output contract the decoder cannot
handle, each naming what was expected and what was found. `find()` raises ValueError for an unusable
image and RuntimeError if the model's output changes shape at run time.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from flightd.log import get_logger
from flightd.msgs import Detection2D
from flightd.perception.image import checked_u8
from flightd.perception.window import Rect, inside
from flightd.schema import ConfigError, param

log = get_logger("flightd.perception.yolo")

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

PAD_GREY = 114  # ultralytics letterbox fill: the network was trained on this border colour
DEFAULT_STRIDE_PX = 32  # YOLOv8/11 largest feature stride; input sides must be multiples of it
MATRIX_NMS_MAX_BOXES = 256  # up to here NMS builds the n x n IoU matrix (0.5 MB of float64)
MAX_CELL_PX = 16  # letterbox_region resizes a crop when the scale is p/q with p up to this
PACKAGED_MODEL = Path(__file__).resolve().parents[1] / "models" / "hole_yolo.onnx"
_OPT_LEVELS = {
    "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
_INPUT_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16}


# Settings read per frame by find(), so they can change between frames without a new session.
RUNTIME_FIELDS = frozenset(
    ("conf_threshold", "iou_threshold", "class_agnostic_nms", "max_candidates", "max_detections")
)


class ModelError(ConfigError):
    """The model file, its contract or the runtime set-up is unusable; says expected versus found."""


@dataclass(frozen=True)
class YoloConfig:
    model_path: str = param(
        "",
        doc="ONNX file; empty = the packaged flightd/models/hole_yolo.onnx; relative paths are from the working directory",
    )
    providers: tuple[str, ...] = param(
        ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"),
        doc="onnxruntime execution providers in order of preference; those not installed are skipped",
    )
    intra_op_num_threads: int = param(
        1,
        "",
        0,
        64,
        "threads inside one operator; 1 keeps the 200 Hz control loop on time (DESIGN); 0 = ORT picks",
    )
    inter_op_num_threads: int = param(1, "", 0, 64, "threads across operators (sequential execution uses 1)")
    allow_spinning: bool = param(
        False, doc="let idle ORT threads busy-wait (steals CPU from the control loop)"
    )
    graph_optimization_level: str = param(
        "all", doc="onnxruntime graph optimisation", choices=("disabled", "basic", "extended", "all")
    )
    device_id: int = param(0, "", 0, 64, "GPU index for the CUDA / TensorRT providers")
    trt_fp16: bool = param(False, doc="TensorRT: build an fp16 engine (Jetson: ~2x faster)")
    trt_cache_dir: str = param(
        "",
        doc="TensorRT engine cache folder; empty = rebuild the engine at every start (minutes on a Jetson)",
    )
    input_size_px: tuple[int, int] = param(
        (0, 0),
        "px",
        0,
        8192,
        "network input (height, width), multiples of the stride; (0, 0) = the model's static size, "
        "or for a dynamic export its 'imgsz' metadata",
    )
    rect: bool = param(
        False,
        doc="dynamic-shape models: pad only to the next stride multiple (4:3 at 320 wide -> 256x320), not to input_size_px",
    )
    stride_px: int = param(
        0, "px", 0, 256, "largest network stride; 0 = the model's 'stride' metadata, else 32"
    )
    num_classes: int = param(
        0, "", 0, 100000, "classes in the output; 0 = from the 'names' metadata, else from the output shape"
    )
    conf_threshold: float = param(
        0.25,
        "",
        0.0,
        1.0,
        "keep candidates whose best class score exceeds this (ultralytics predict default)",
        tunable=True,
    )
    iou_threshold: float = param(
        0.7,
        "",
        0.0,
        1.0,
        "NMS drops a box overlapping a better one by more than this IoU (ultralytics default)",
        tunable=True,
    )
    class_agnostic_nms: bool = param(False, doc="NMS across classes (True) or within each class (False)")
    max_candidates: int = param(
        100, "", 1, 1000000, "top-k candidates by score kept before NMS (DESIGN: <= 100 keeps post < 1 ms)"
    )
    max_detections: int = param(100, "", 1, 100000, "hits per frame after NMS, best first")
    target_class_ids: tuple[int, ...] = param(
        (), "", 0, 100000, "class ids that count as targets; empty = every class"
    )
    window_guard_px: int = param(
        64,
        "px",
        0,
        4096,
        "network-input pixels round a detection window that the network needs to score the window as "
        "in the full frame (its receptive field; packaged model: hits equal to 1e-4 px from 64 px)",
    )
    warmup_runs: int = param(
        1,
        "",
        1,
        100,
        "inferences at construction (the first checks the output layout and builds TensorRT engines)",
    )

    def validate(self) -> None:
        h, w = self.input_size_px
        if (h == 0) != (w == 0):
            raise ConfigError(f"input_size_px {self.input_size_px}: set both sides or neither")
        if self.stride_px and h and (h % self.stride_px or w % self.stride_px):
            raise ConfigError(
                f"input_size_px {self.input_size_px} must be multiples of stride_px {self.stride_px}"
            )
        if len(set(self.target_class_ids)) != len(self.target_class_ids):
            raise ConfigError(f"target_class_ids {self.target_class_ids} lists a class twice")

    def resolved_model_path(self) -> Path:
        return Path(self.model_path).expanduser().resolve() if self.model_path else PACKAGED_MODEL


# --- letterbox -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Letterbox:
    """Where a source image lands in the network input: resized to resized_*, offset by pad_*.

    Continuous coordinates: x_in = x_src * scale_x + pad_left_px (and the same for y). The two scales
    differ slightly because the resized size is rounded to whole pixels; using each one makes the
    inverse exact rather than off by up to half a pixel.
    """

    src_w_px: int
    src_h_px: int
    input_w_px: int
    input_h_px: int
    resized_w_px: int
    resized_h_px: int
    pad_left_px: int
    pad_top_px: int

    @property
    def scale_x(self) -> float:
        return self.resized_w_px / self.src_w_px

    @property
    def scale_y(self) -> float:
        return self.resized_h_px / self.src_h_px

    def to_input(self, xyxy_src: Any) -> FloatArray:
        """Boxes (N, 4) x1 y1 x2 y2 in source pixels -> network-input pixels."""
        b = np.asarray(xyxy_src, dtype=np.float64).reshape(-1, 4)
        gain = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        pad = np.array(
            [self.pad_left_px, self.pad_top_px, self.pad_left_px, self.pad_top_px], dtype=np.float64
        )
        return b * gain + pad

    def to_source(self, xyxy_in: Any) -> FloatArray:
        """Boxes (N, 4) x1 y1 x2 y2 in network-input pixels -> source pixels (the exact inverse of to_input)."""
        b = np.asarray(xyxy_in, dtype=np.float64).reshape(-1, 4)
        gain = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        pad = np.array(
            [self.pad_left_px, self.pad_top_px, self.pad_left_px, self.pad_top_px], dtype=np.float64
        )
        return (b - pad) / gain


def letterbox_geometry(
    src_hw_px: tuple[int, int],
    input_hw_px: tuple[int, int],
    stride_px: int = DEFAULT_STRIDE_PX,
    rect: bool = False,
) -> Letterbox:
    """Ultralytics' LetterBox(center=True) geometry: keep aspect, fit inside input_hw, pad centred.

    `rect=True` (ultralytics `auto`) pads only up to the next multiple of `stride_px`, so the input is
    smaller than `input_hw_px` on the short side; only a dynamic-shape model accepts that.
    """
    src_h, src_w = src_hw_px
    in_h, in_w = input_hw_px
    if src_h <= 0 or src_w <= 0 or in_h <= 0 or in_w <= 0:
        raise ValueError(f"letterbox needs positive sizes, got source {src_hw_px} input {input_hw_px}")
    r = min(in_h / src_h, in_w / src_w)
    # Rounding as ultralytics does (Python round), so the model sees the images it was validated on.
    new_w, new_h = max(1, round(src_w * r)), max(1, round(src_h * r))
    dw, dh = in_w - new_w, in_h - new_h
    if rect:
        dw, dh = dw % stride_px, dh % stride_px
    # Odd padding puts the extra pixel right / bottom (ultralytics: round(d / 2 -+ 0.1)).
    left, top = round(dw / 2 - 0.1), round(dh / 2 - 0.1)
    return Letterbox(src_w, src_h, new_w + dw, new_h + dh, new_w, new_h, left, top)


def letterbox_image(bgr: NDArray[np.uint8], box: Letterbox) -> NDArray[np.uint8]:
    """The source image resized and padded with grey 114 to box.input_h_px x box.input_w_px."""
    resized: NDArray[Any] = bgr
    if (box.resized_w_px, box.resized_h_px) != (bgr.shape[1], bgr.shape[0]):
        resized = cv2.resize(bgr, (box.resized_w_px, box.resized_h_px), interpolation=cv2.INTER_LINEAR)
    right = box.input_w_px - box.resized_w_px - box.pad_left_px
    bottom = box.input_h_px - box.resized_h_px - box.pad_top_px
    padded = cv2.copyMakeBorder(
        resized, box.pad_top_px, bottom, box.pad_left_px, right, cv2.BORDER_CONSTANT, value=(PAD_GREY,) * 3
    )
    return cast(NDArray[np.uint8], padded)


def letterbox_region(bgr: NDArray[np.uint8], box: Letterbox, region: Rect) -> NDArray[np.uint8]:
    """`letterbox_image(bgr, box)` cut to `region` (x, y, w, h in network-input pixels), pixel for
    pixel, without resizing the whole frame when the scale is a ratio of small whole numbers: a source
    crop that starts on a whole resize cell, with a margin for the interpolation's taps, resizes to
    exactly the same pixels as the full frame does there."""
    x, y, w, h = region
    out = np.full((h, w, 3), PAD_GREY, np.uint8)
    # the resized image's part of the region, in resized-image pixels
    rx0, ry0 = max(0, x - box.pad_left_px), max(0, y - box.pad_top_px)
    rx1 = min(box.resized_w_px, x + w - box.pad_left_px)
    ry1 = min(box.resized_h_px, y + h - box.pad_top_px)
    if rx1 <= rx0 or ry1 <= ry0:
        return out
    fx = Fraction(box.resized_w_px, box.src_w_px)
    fy = Fraction(box.resized_h_px, box.src_h_px)
    if fx.numerator > MAX_CELL_PX or fy.numerator > MAX_CELL_PX:
        out[:, :] = letterbox_image(bgr, box)[y : y + h, x : x + w]
        return out
    # Whole cells (p resized pixels from q source pixels; the reduced fraction makes both sides whole
    # numbers of cells) round the part, plus a cell of margin for the interpolation's taps.
    px_, qx, py_, qy = fx.numerator, fx.denominator, fy.numerator, fy.denominator
    cx0, cy0 = max(0, rx0 // px_ - 1), max(0, ry0 // py_ - 1)
    cx1 = min(box.src_w_px // qx, -(-rx1 // px_) + 1)
    cy1 = min(box.src_h_px // qy, -(-ry1 // py_) + 1)
    sy1, sx1, dx1, dy1 = cy1 * qy, cx1 * qx, cx1 * px_, cy1 * py_
    src = bgr[cy0 * qy : sy1, cx0 * qx : sx1]
    resized = cv2.resize(src, (dx1 - cx0 * px_, dy1 - cy0 * py_), interpolation=cv2.INTER_LINEAR)
    ox, oy = cx0 * px_, cy0 * py_
    ix0, iy0 = rx0 + box.pad_left_px - x, ry0 + box.pad_top_px - y
    out[iy0 : iy0 + ry1 - ry0, ix0 : ix0 + rx1 - rx0] = resized[ry0 - oy : ry1 - oy, rx0 - ox : rx1 - ox]
    return out


def input_tensor(letterboxed_bgr: NDArray[np.uint8], dtype: Any = np.float32) -> NDArray[Any]:
    """HxWx3 BGR uint8 -> 1x3xHxW RGB in [0, 1] (one OpenCV call: scale, channel swap, HWC -> CHW)."""
    blob = cv2.dnn.blobFromImage(letterboxed_bgr, scalefactor=1.0 / 255.0, swapRB=True)
    return blob if dtype == np.float32 else blob.astype(dtype)


def bgr_u8(image: Any) -> NDArray[np.uint8]:
    """The image as contiguous HxWx3 uint8 BGR (grey is replicated), or ValueError saying what it is instead."""
    image = checked_u8(image)
    if image.ndim == 2:
        return cast(NDArray[np.uint8], cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_GRAY2BGR))
    return np.ascontiguousarray(image)


# --- decode and NMS --------------------------------------------------------------------------------


def output_layout(shape: tuple[int, ...], num_classes: int) -> str:
    """ "channels_first" for 1 x (4+C) x N, "channels_last" for 1 x N x (4+C); ValueError otherwise.

    When N happens to equal 4 + C both fit; the ultralytics layout (channels first) wins.
    """
    ch = 4 + num_classes
    if len(shape) != 3 or shape[0] != 1:
        raise ValueError(f"output shape {tuple(shape)}: expected 1 x {ch} x N or 1 x N x {ch} (batch 1)")
    if shape[1] == ch:
        return "channels_first"
    if shape[2] == ch:
        return "channels_last"
    raise ValueError(
        f"output shape {tuple(shape)} matches neither 1 x {ch} x N nor 1 x N x {ch} "
        f"(4 box values cx, cy, w, h + {num_classes} class scores)"
    )


def decode(
    output: Any,
    num_classes: int,
    conf_threshold: float,
    max_candidates: int,
    class_ids: tuple[int, ...] = (),
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Raw YOLOv8 output -> candidate boxes (K, 4) x1 y1 x2 y2 in input pixels, scores (K,), classes (K,).

    A candidate is an anchor whose best score among `class_ids` (all classes when empty) exceeds
    `conf_threshold`. Only the `max_candidates` best survive (top-k before NMS keeps NMS cheap), sorted
    by score, ties by anchor index so the order is deterministic. Non-finite boxes are dropped.
    """
    a = np.asarray(output)
    layout = output_layout(a.shape, num_classes)
    pred = a[0] if layout == "channels_first" else a[0].T  # (4 + C, N); the transpose is a view
    scores = pred[4:]
    if class_ids:
        scores = scores[list(class_ids)]
    best = scores.max(axis=0) if scores.shape[0] > 1 else scores[0]
    cand = np.flatnonzero(best > conf_threshold)  # NaN scores compare False and drop out here
    if cand.size > max_candidates:
        cand = cand[np.argpartition(best[cand], -max_candidates)[-max_candidates:]]
    cand_scores = best[cand].astype(np.float64)
    order = np.lexsort((cand, -cand_scores))
    cand, cand_scores = cand[order], cand_scores[order]
    if scores.shape[0] > 1:
        local = np.argmax(scores[:, cand], axis=0)
        cls = np.asarray(class_ids, dtype=np.intp)[local] if class_ids else local.astype(np.intp)
    else:
        cls = np.full(cand.size, class_ids[0] if class_ids else 0, dtype=np.intp)
    cx, cy, w, h = (pred[i, cand].astype(np.float64) for i in range(4))
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    finite = np.isfinite(boxes).all(axis=1)
    if not finite.all():
        boxes, cand_scores, cls = boxes[finite], cand_scores[finite], cls[finite]
    return boxes, cand_scores, cls


def nms(boxes_xyxy: Any, scores: Any, iou_threshold: float, max_keep: int | None = None) -> IntArray:
    """Greedy non-maximum suppression; indices of the kept boxes, best score first.

    A box is dropped when its IoU with an already kept, better box exceeds `iou_threshold` (torchvision
    and ultralytics semantics); ties in score keep the lower index first. Up to MATRIX_NMS_MAX_BOXES
    boxes, all pairwise IoUs are computed at once and the greedy pass only reads a boolean matrix
    (~0.1 ms for 100 boxes); beyond that, one vectorised round per kept box avoids the n² matrix.
    """
    b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if b.shape[0] != s.shape[0]:
        raise ValueError(f"nms: {b.shape[0]} boxes but {s.shape[0]} scores")
    order = np.lexsort((np.arange(s.size), -s))
    limit = s.size if max_keep is None else max_keep
    if s.size <= MATRIX_NMS_MAX_BOXES:
        return order[_nms_matrix(b[order], iou_threshold, limit)]
    return order[_nms_rounds(b[order], iou_threshold, limit)]


def _iou(
    x1: FloatArray, y1: FloatArray, x2: FloatArray, y2: FloatArray, area: FloatArray, i: Any, rest: Any
) -> FloatArray:
    """IoU = inter / union of box(es) i with boxes rest (broadcasting); empty pairs (union 0) give 0."""
    iw = np.clip(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0.0, None)
    ih = np.clip(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0.0, None)
    inter = iw * ih
    union = area[i] + area[rest] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0.0)


def _columns(b: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    x1, y1, x2, y2 = (np.ascontiguousarray(c) for c in b.T)
    area = np.clip(x2 - x1, 0.0, None) * np.clip(y2 - y1, 0.0, None)
    return x1, y1, x2, y2, area


def _nms_matrix(b_sorted: FloatArray, iou_threshold: float, max_keep: int) -> list[int]:
    n = b_sorted.shape[0]
    idx = np.arange(n)
    over = _iou(*_columns(b_sorted), idx[:, None], idx[None, :]) > iou_threshold
    removed = np.zeros(n, dtype=bool)
    keep: list[int] = []
    for i in range(n):
        if removed[i]:
            continue
        keep.append(i)
        if len(keep) >= max_keep:
            break
        removed |= over[i]  # also marks earlier boxes, which are already decided
    return keep


def _nms_rounds(b_sorted: FloatArray, iou_threshold: float, max_keep: int) -> list[int]:
    cols = _columns(b_sorted)
    remaining = np.arange(b_sorted.shape[0])
    keep: list[int] = []
    while remaining.size and len(keep) < max_keep:
        i, rest = int(remaining[0]), remaining[1:]
        keep.append(i)
        remaining = rest[_iou(*cols, i, rest) <= iou_threshold]
    return keep


def batched_nms(
    boxes_xyxy: FloatArray,
    scores: FloatArray,
    class_ids: IntArray,
    iou_threshold: float,
    max_keep: int | None = None,
) -> IntArray:
    """NMS within each class: boxes of class c are shifted by c x (extent + 1) so classes never overlap."""
    if boxes_xyxy.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    extent = float(boxes_xyxy.max() - boxes_xyxy.min()) + 1.0
    shifted = boxes_xyxy + (class_ids.astype(np.float64) * extent)[:, None]
    return nms(shifted, scores, iou_threshold, max_keep)


def to_detections(
    xyxy_src: FloatArray, scores: FloatArray, class_ids: IntArray, src_w_px: int, src_h_px: int
) -> tuple[Detection2D, ...]:
    """Boxes in continuous source pixels -> Detection2D in pixel-index convention, clipped to the image."""
    b = xyxy_src.copy()
    b[:, 0::2] = np.clip(b[:, 0::2], 0.0, float(src_w_px))
    b[:, 1::2] = np.clip(b[:, 1::2], 0.0, float(src_h_px))
    u = ((b[:, 0] + b[:, 2]) / 2 - 0.5).tolist()
    v = ((b[:, 1] + b[:, 3]) / 2 - 0.5).tolist()
    size = (((b[:, 2] - b[:, 0]) + (b[:, 3] - b[:, 1])) / 2).tolist()
    conf = np.asarray(scores, dtype=np.float64).tolist()
    cls = np.asarray(class_ids).astype(int).tolist()
    # Python floats from tolist(): one conversion per array instead of one per element.
    return tuple(map(Detection2D, u, v, size, conf, cls))


# --- the detector ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ModelInfo:
    """What was read from the model and the runtime at construction (for logs and status())."""

    path: str
    provider: str
    providers: tuple[str, ...]
    input_name: str
    input_hw_px: tuple[int, int]
    input_dynamic: bool
    input_dtype: str
    output_name: str
    output_layout: str
    num_classes: int
    names: dict[int, str]
    stride_px: int


def parse_names(text: str) -> dict[int, str]:
    """Ultralytics stores `names` as a Python dict literal, e.g. "{0: 'hole'}"; {} if unreadable."""
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return {}
    if isinstance(value, dict):
        return {int(k): str(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return {i: str(v) for i, v in enumerate(value)}
    return {}


def parse_imgsz(text: str) -> tuple[int, int] | None:
    """Ultralytics `imgsz` metadata, "[640, 640]" or "640", as (height, width); None if absent or odd."""
    try:
        value = ast.literal_eval(text) if text else None
    except (ValueError, SyntaxError):
        return None
    if isinstance(value, int):
        value = [value, value]
    if (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(isinstance(v, int) and v > 0 for v in value)
    ):
        return int(value[0]), int(value[1])
    return None


def _provider_list(cfg: YoloConfig) -> list[tuple[str, dict[str, Any]]]:
    known = set(ort.get_all_providers())
    unknown = [p for p in cfg.providers if p not in known]
    if unknown:
        raise ModelError(
            f"onnx.providers: unknown execution provider {unknown[0]!r}; onnxruntime knows {sorted(known)}"
        )
    available = ort.get_available_providers()
    chosen = [p for p in cfg.providers if p in available]
    if not chosen:
        raise ModelError(
            f"onnx.providers: none of {list(cfg.providers)} is available in onnxruntime {ort.__version__}, "
            f"which offers {available}"
        )
    out: list[tuple[str, dict[str, Any]]] = []
    for p in chosen:
        opts: dict[str, Any] = {}
        if p == "TensorrtExecutionProvider":
            opts = {"device_id": cfg.device_id, "trt_fp16_enable": cfg.trt_fp16}
            if cfg.trt_cache_dir:
                opts |= {"trt_engine_cache_enable": True, "trt_engine_cache_path": cfg.trt_cache_dir}
        elif p == "CUDAExecutionProvider":
            opts = {"device_id": cfg.device_id}
        out.append((p, opts))
    return out


def _session_options(cfg: YoloConfig) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = cfg.intra_op_num_threads
    so.inter_op_num_threads = cfg.inter_op_num_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = _OPT_LEVELS[cfg.graph_optimization_level]
    spin = "1" if cfg.allow_spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", spin)
    so.add_session_config_entry("session.inter_op.allow_spinning", spin)
    so.log_severity_level = 3  # ORT warnings about unused initialisers etc. are not operator news
    return so


def _static_dim(d: Any) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


class YoloDetector:
    """onnxruntime session + letterbox + decode + NMS. `session.run` is thread-safe; one instance may serve several threads."""

    name = "onnx"

    def __init__(self, config: YoloConfig | None = None) -> None:
        cfg = config or YoloConfig()
        cfg.validate()
        self.config = cfg
        path = cfg.resolved_model_path()
        if not path.is_file():
            raise ModelError(f"onnx.model_path: model file not found: {path}")
        providers = _provider_list(cfg)
        try:
            self._session = ort.InferenceSession(str(path), _session_options(cfg), providers=providers)
        except Exception as e:
            # ORT raises its own exception types (InvalidProtobuf, Fail, NoSuchFile, ...) for bad files.
            raise ModelError(f"{path}: onnxruntime cannot load the model: {e}") from None
        used = tuple(self._session.get_providers())
        if used[0] != providers[0][0]:
            log.warning("onnx provider fell back", wanted=providers[0][0], using=used[0])

        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1:
            raise ModelError(f"{path}: expected 1 input (1x3xHxW image), found {[i.name for i in inputs]}")
        if len(outputs) != 1:
            raise ModelError(
                f"{path}: expected 1 output 1 x (4 + classes) x N (a detect export), found "
                f"{[(o.name, o.shape) for o in outputs]} (segmentation export?)"
            )
        inp, out = inputs[0], outputs[0]
        if inp.type not in _INPUT_DTYPES:
            raise ModelError(
                f"{path}: input {inp.name!r} is {inp.type}, expected tensor(float) or tensor(float16)"
            )
        shape = list(inp.shape)
        if (
            len(shape) != 4
            or _static_dim(shape[1]) not in (3, None)
            or _static_dim(shape[0]) not in (1, None)
        ):
            raise ModelError(f"{path}: input {inp.name!r} has shape {shape}, expected 1 x 3 x H x W")

        meta = self._session.get_modelmeta().custom_metadata_map
        task = meta.get("task", "detect")
        if task != "detect":
            raise ModelError(f"{path}: model task is {task!r} (metadata), expected 'detect'")
        names = parse_names(meta["names"]) if "names" in meta else {}
        stride = cfg.stride_px or _int_or(meta.get("stride"), DEFAULT_STRIDE_PX)

        model_h, model_w = _static_dim(shape[2]), _static_dim(shape[3])
        dynamic = model_h is None or model_w is None
        want = cfg.input_size_px
        if not dynamic:
            if want != (0, 0) and want != (model_h, model_w):
                raise ModelError(
                    f"onnx.input_size_px {want} differs from the model's static input {model_h}x{model_w} ({path})"
                )
            input_hw = (int(model_h), int(model_w))  # type: ignore[arg-type]
        elif want != (0, 0):
            input_hw = want
        else:
            # A dynamic ultralytics export still records the size it was trained and exported at.
            trained = parse_imgsz(meta.get("imgsz", ""))
            if trained is None:
                raise ModelError(
                    f"{path}: the model's input size is dynamic ({shape}) and has no 'imgsz' metadata; "
                    "set onnx.input_size_px, e.g. [320, 320]"
                )
            input_hw = trained
        if input_hw[0] % stride or input_hw[1] % stride:
            raise ModelError(
                f"input size {input_hw[0]}x{input_hw[1]} is not a multiple of the model stride {stride}"
            )

        self._input_name, self._output_name = inp.name, out.name
        self._input_dtype = _INPUT_DTYPES[inp.type]
        self._input_hw = input_hw
        self._rect = cfg.rect and dynamic
        self._stride = stride

        num_classes = cfg.num_classes or len(names)
        if cfg.num_classes and names and cfg.num_classes != len(names):
            raise ModelError(
                f"onnx.num_classes = {cfg.num_classes} but the model's names metadata lists {len(names)} classes"
            )
        # The first warm-up run shows the real output shape, also for dynamic-shape models.
        probe = self._run(np.full((input_hw[0], input_hw[1], 3), PAD_GREY, np.uint8))
        for _ in range(cfg.warmup_runs - 1):
            self._run(np.full((input_hw[0], input_hw[1], 3), PAD_GREY, np.uint8))
        if num_classes == 0:
            if probe.ndim != 3 or min(probe.shape[1:]) <= 4:
                raise ModelError(
                    f"{path}: output shape {probe.shape}, expected 1 x (4 + classes) x N; "
                    "without 'names' metadata set onnx.num_classes"
                )
            # 4 + C is the shorter side: a real model has far more anchors N than classes.
            num_classes = min(probe.shape[1:]) - 4
            log.warning("onnx classes inferred from output shape", num_classes=num_classes, shape=probe.shape)
        try:
            layout = output_layout(probe.shape, num_classes)
        except ValueError as e:
            raise ModelError(f"{path}: {e}") from None
        bad = [c for c in cfg.target_class_ids if c >= num_classes]
        if bad:
            raise ModelError(
                f"onnx.target_class_ids {list(cfg.target_class_ids)}: class {bad[0]} >= {num_classes} classes"
            )
        self._num_classes = num_classes
        self.info = ModelInfo(
            path=str(path),
            provider=used[0],
            providers=used,
            input_name=inp.name,
            input_hw_px=input_hw,
            input_dynamic=dynamic,
            input_dtype=inp.type,
            output_name=out.name,
            output_layout=layout,
            num_classes=num_classes,
            names=names or {i: str(i) for i in range(num_classes)},
            stride_px=stride,
        )
        log.info(
            "onnx detector ready",
            model=str(path),
            provider=used[0],
            input_hw_px=input_hw,
            dynamic=dynamic,
            layout=layout,
            num_classes=num_classes,
            names=self.info.names if num_classes <= 16 else "(see status)",
        )

    def with_runtime(self, config: YoloConfig) -> YoloDetector:
        """A detector sharing this one's session with new post-processing settings (live tuning);
        ConfigError when `config` differs in anything that needs a new session."""
        config.validate()
        changed = [
            f.name
            for f in dataclasses.fields(config)
            if f.name not in RUNTIME_FIELDS and getattr(config, f.name) != getattr(self.config, f.name)
        ]
        if changed:
            raise ConfigError(f"onnx.{changed[0]} cannot change while running (needs a restart)")
        twin = copy.copy(self)  # the session is shared: session.run is thread-safe
        twin.config = config
        return twin

    def _run(self, letterboxed_bgr: NDArray[np.uint8]) -> NDArray[Any]:
        x = input_tensor(letterboxed_bgr, self._input_dtype)
        return np.asarray(self._session.run([self._output_name], {self._input_name: x})[0])

    def geometry(self, src_hw_px: tuple[int, int]) -> Letterbox:
        """The letterbox this detector applies to an image of src_hw_px = (height, width)."""
        return letterbox_geometry(src_hw_px, self._input_hw, self._stride, self._rect)

    @property
    def supports_window(self) -> bool:
        """A window needs a model that takes smaller inputs (a dynamic-shape export)."""
        return self.info.input_dynamic

    def input_region(self, src_hw_px: tuple[int, int], window: Rect) -> Rect:
        """The network-input pixels (x, y, w, h) to run for a source `window`: the window's image in
        the full frame's letterbox, grown by `window_guard_px` and widened to whole strides of the full
        input's grid (so every cell sees what it sees in the full frame)."""
        box = self.geometry(src_hw_px)
        s, g = self._stride, self.config.window_guard_px
        x, y, w, h = window
        x0 = x * box.scale_x + box.pad_left_px - g
        y0 = y * box.scale_y + box.pad_top_px - g
        x1 = (x + w) * box.scale_x + box.pad_left_px + g
        y1 = (y + h) * box.scale_y + box.pad_top_px + g
        X0, Y0 = max(0, math.floor(x0 / s) * s), max(0, math.floor(y0 / s) * s)
        X1 = min(box.input_w_px, math.ceil(x1 / s) * s)
        Y1 = min(box.input_h_px, math.ceil(y1 / s) * s)
        return X0, Y0, max(0, X1 - X0), max(0, Y1 - Y0)

    def find(self, image: Any, window: Rect | None = None) -> tuple[Detection2D, ...]:
        """Targets in `image` (raw pixels, see module docstring); ValueError on an unusable image.

        With `window` (x, y, w, h, source px) and a dynamic-shape model, only the hits whose centres
        lie in it, from the network run on `input_region()` of the full frame's letterbox at the
        full frame's scale: the same hits as the full frame has there (the model was trained at that
        scale: a crop at native resolution would show it the hole larger than it knows it)."""
        cfg = self.config
        bgr = bgr_u8(image)
        box = self.geometry((bgr.shape[0], bgr.shape[1]))
        if window is None or not self.supports_window:
            raw = self._run(letterbox_image(bgr, box))
            offset = (0.0, 0.0)
        else:
            region = self.input_region((bgr.shape[0], bgr.shape[1]), window)
            if region[2] <= 0 or region[3] <= 0:
                return ()
            raw = self._run(letterbox_region(bgr, box, region))
            offset = (float(region[0]), float(region[1]))
        try:
            boxes, scores, cls = decode(
                raw, self._num_classes, cfg.conf_threshold, cfg.max_candidates, cfg.target_class_ids
            )
        except ValueError as e:
            raise RuntimeError(f"model output changed at run time: {e}") from None
        if offset != (0.0, 0.0):
            boxes = boxes + np.array([offset[0], offset[1], offset[0], offset[1]])
        if cfg.class_agnostic_nms:
            keep = nms(boxes, scores, cfg.iou_threshold, cfg.max_detections)
        else:
            keep = batched_nms(boxes, scores, cls, cfg.iou_threshold, cfg.max_detections)
        dets = to_detections(box.to_source(boxes[keep]), scores[keep], cls[keep], box.src_w_px, box.src_h_px)
        if window is not None and self.supports_window:
            return tuple(d for d in dets if inside(window, d.u_px, d.v_px))
        return dets

    def twin(self) -> YoloDetector:
        """This detector for another thread: onnxruntime's session.run is thread-safe."""
        return self

    def status(self) -> dict[str, Any]:
        return dataclasses.asdict(self.info)


def _int_or(text: str | None, default: int) -> int:
    """Metadata integers arrive as text ('32', '32.0'); anything else gives the default."""
    try:
        v = float(text) if text is not None else math.nan
    except ValueError:
        return default
    return int(v) if math.isfinite(v) and v > 0 else default
