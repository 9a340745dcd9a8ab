"""Learned frame-to-frame odometry: the VbPET-style network (tools/vo_net.py) run through onnxruntime.

The network takes two stacked RGBD frames (prev, curr) at a low fixed resolution and regresses
T_prev_curr (pose of the current camera in the previous camera's optical frame, x right, y down,
z forward; metres) as a translation and a unit quaternion (w, x, y, z). An LSTM inside the network
carries temporal context from pair to pair; its state (h, c) is an explicit graph input and output,
kept here between `estimate` calls and zeroed by `reset()`.

`preprocess_frame` is the single implementation of the input encoding; tools/train_vo_net.py imports
it, so training and flight see identical tensors. Its constants live in the model's JSON sidecar
(<model>.json next to <model>.onnx), which the trainer writes and `LearnedOdometry` reads.

Encoding of one frame -> 4 x H x W float32:
- RGB: area-resized to W x H, (x / 255 - rgb_mean) / rgb_std.
- inverse depth: depth_ref_m / depth_m, invalid (0, 65535, NaN, inf, outside [depth_min_m,
  depth_max_m]) -> 0; resized as a validity-weighted area average (invalid pixels do not pull the
  average towards 0), cells with no valid source pixel -> 0.

torch is never imported here (the flight image has only onnxruntime).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import onnxruntime as ort

from flightd.log import get_logger
from flightd.vo.estimator import RelativePose, failed_pose
from flightd.vo.poses import pose_from_tq

if TYPE_CHECKING:
    from flightd.vo.dataset import Intrinsics, RgbdFrame

__all__ = [
    "MODEL_AUG_PATH",
    "MODEL_NOAUG_PATH",
    "LearnedOdometry",
    "PreprocessSpec",
    "preprocess_frame",
    "preprocess_pair",
]

log = get_logger("flightd.vo.learned")

_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
MODEL_AUG_PATH = _MODELS_DIR / "vo_net.onnx"  # trained with MbDA + sliding-window sub-sequences
MODEL_NOAUG_PATH = _MODELS_DIR / "vo_net_noaug.onnx"  # same recipe, consecutive frames only

DEPTH_INVALID_MM = 65535  # 7-Scenes marks missing depth with 65535 (and 0)
SIDECAR_FORMAT = "flightd-vo-net/1"
# Intrinsics whose normalised focal length differs more than this from the training camera's put
# the network outside what it has seen (image motion per radian scales with fx).
FX_MISMATCH_WARN = 0.05


@dataclass(frozen=True, slots=True)
class PreprocessSpec:
    """Input encoding constants (stored in the sidecar's "preprocess" section)."""

    width_px: int = 128
    height_px: int = 96
    rgb_mean: float = 0.5
    rgb_std: float = 0.25
    depth_ref_m: float = 2.0  # inverse depth is depth_ref_m / depth_m: ~1 at 2 m
    depth_min_m: float = 0.1
    depth_max_m: float = 20.0

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PreprocessSpec:
        known = PreprocessSpec.__dataclass_fields__
        return PreprocessSpec(**{k: v for k, v in d.items() if k in known})


def _check_aspect(h: int, w: int, spec: PreprocessSpec) -> None:
    # resizing must not stretch: the network's geometry assumes the training camera's aspect ratio
    if abs(w * spec.height_px - h * spec.width_px) > 0.02 * h * spec.width_px:
        raise ValueError(
            f"frame is {w}x{h} px (aspect {w / h:.3f}); the model expects aspect "
            f"{spec.width_px / spec.height_px:.3f} ({spec.width_px}x{spec.height_px} or a multiple)"
        )


def preprocess_frame(color: np.ndarray, depth_mm: np.ndarray, spec: PreprocessSpec) -> np.ndarray:
    """One RGBD frame -> 4 x H x W float32 (RGB normalised, scaled inverse depth; see module doc).

    color: H0 x W0 x 3 uint8 RGB. depth_mm: H0 x W0 z-depth in millimetres, uint16 (0 and 65535
    invalid) or float (NaN / inf / <= 0 invalid). Raises ValueError for wrong shapes or dtypes.
    """
    color = np.asarray(color)
    depth_mm = np.asarray(depth_mm)
    if color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"color must be H x W x 3 RGB, got shape {color.shape}")
    if color.dtype != np.uint8:
        raise ValueError(f"color must be uint8, got {color.dtype}")
    if depth_mm.ndim != 2:
        raise ValueError(f"depth_mm must be H x W, got shape {depth_mm.shape}")
    if depth_mm.shape != color.shape[:2]:
        raise ValueError(f"depth_mm shape {depth_mm.shape} differs from color shape {color.shape[:2]}")
    if not (np.issubdtype(depth_mm.dtype, np.integer) or np.issubdtype(depth_mm.dtype, np.floating)):
        raise ValueError(f"depth_mm must be an integer or float array, got {depth_mm.dtype}")
    h0, w0 = depth_mm.shape
    if h0 < spec.height_px // 4 or w0 < spec.width_px // 4:
        raise ValueError(f"frame {w0}x{h0} px is too small for a {spec.width_px}x{spec.height_px} input")
    _check_aspect(h0, w0, spec)
    size = (spec.width_px, spec.height_px)
    same = (w0, h0) == size

    rgb = color if same else cv2.resize(color, size, interpolation=cv2.INTER_AREA)
    rgb_n = (rgb.astype(np.float32) * np.float32(1.0 / 255.0) - np.float32(spec.rgb_mean)) / np.float32(
        spec.rgb_std
    )

    d_m = depth_mm.astype(np.float32) * np.float32(1e-3)
    valid = np.isfinite(d_m) & (d_m >= spec.depth_min_m) & (d_m <= spec.depth_max_m)
    if np.issubdtype(depth_mm.dtype, np.integer):
        valid &= depth_mm != DEPTH_INVALID_MM
    inv = np.zeros_like(d_m)
    np.divide(np.float32(spec.depth_ref_m), d_m, out=inv, where=valid)
    if not same:
        w = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        s = cv2.resize(inv, size, interpolation=cv2.INTER_AREA)
        inv = np.zeros_like(s)
        np.divide(s, w, out=inv, where=w > 1e-3)

    out = np.empty((4, spec.height_px, spec.width_px), np.float32)
    out[:3] = rgb_n.transpose(2, 0, 1)
    out[3] = inv
    return out


def preprocess_pair(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Two encoded frames (4 x H x W each) -> the network input 1 x 8 x H x W (prev first)."""
    if prev.shape != curr.shape or prev.ndim != 3 or prev.shape[0] != 4:
        raise ValueError(f"encoded frames must both be 4 x H x W, got {prev.shape} and {curr.shape}")
    return np.concatenate([prev, curr], axis=0)[None]


def _providers(requested: tuple[str, ...]) -> list[str]:
    available = ort.get_available_providers()
    chosen = [p for p in requested if p in available]
    if not chosen:
        raise ValueError(
            f"none of the execution providers {list(requested)} is available in onnxruntime "
            f"{ort.__version__}, which offers {available}"
        )
    return chosen


class LearnedOdometry:
    """RelativePoseEstimator backed by the ONNX VbPET-style network; keeps the LSTM state between calls.

    Call `estimate(prev, curr, intrinsics)` on consecutive frame pairs of one stream; `reset()` when
    the stream restarts (the LSTM state then starts from zero again).
    """

    def __init__(
        self,
        model_path: str | Path = MODEL_AUG_PATH,
        *,
        sidecar_path: str | Path | None = None,
        name: str | None = None,
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        intra_op_num_threads: int = 1,
        min_valid_depth_fraction: float = 0.05,
    ) -> None:
        path = Path(model_path)
        side = Path(sidecar_path) if sidecar_path is not None else path.with_suffix(".json")
        if not path.is_file():
            raise ValueError(f"learned odometry model not found: {path}")
        if not side.is_file():
            raise ValueError(f"learned odometry sidecar not found: {side} (written by tools/train_vo_net.py)")
        meta = json.loads(side.read_text())
        if meta.get("format") != SIDECAR_FORMAT:
            raise ValueError(f"{side}: format is {meta.get('format')!r}, expected {SIDECAR_FORMAT!r}")
        if intra_op_num_threads < 0:
            raise ValueError(
                f"intra_op_num_threads must be >= 0 (0 = ORT default), is {intra_op_num_threads}"
            )
        self.meta: dict[str, Any] = meta
        self.spec = PreprocessSpec.from_dict(meta["preprocess"])
        self.hidden = int(meta["hidden"])
        self.name = name or str(meta.get("name", "learned"))
        self.min_valid_depth_fraction = min_valid_depth_fraction

        so = ort.SessionOptions()
        so.intra_op_num_threads = intra_op_num_threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self._session = ort.InferenceSession(str(path), so, providers=_providers(providers))
        names_in = [i.name for i in self._session.get_inputs()]
        names_out = [o.name for o in self._session.get_outputs()]
        if names_in != ["x", "h_in", "c_in"] or names_out != ["t_m", "q_wxyz", "h_out", "c_out"]:
            raise ValueError(
                f"{path}: expected inputs [x, h_in, c_in] and outputs [t_m, q_wxyz, h_out, c_out], "
                f"found {names_in} and {names_out}"
            )
        x_shape = self._session.get_inputs()[0].shape
        want = [1, 8, self.spec.height_px, self.spec.width_px]
        if list(x_shape) != want:
            raise ValueError(f"{path}: input x is {x_shape}, the sidecar says {want}")

        cov = meta.get("covariance_6x6_diag")
        self._cov = np.diag(np.asarray(cov, np.float64)) if cov is not None else None
        self._fx_norm = meta.get("intrinsics_norm", {}).get("fx_over_width")
        self._warned_fx = False
        self._h = np.zeros((1, self.hidden), np.float32)
        self._c = np.zeros((1, self.hidden), np.float32)
        # the previous call's encoded `curr`, reused when the next call's `prev` is that frame
        self._cache: tuple[RgbdFrame, np.ndarray] | None = None

    def reset(self) -> None:
        """Zero the LSTM state and drop the cached frame."""
        self._h[:] = 0.0
        self._c[:] = 0.0
        self._cache = None

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the LSTM state (h, c), each 1 x hidden."""
        return self._h.copy(), self._c.copy()

    def _encode(self, frame: RgbdFrame) -> np.ndarray:
        if self._cache is not None and self._cache[0] is frame:
            return self._cache[1]
        return preprocess_frame(frame.color, frame.depth_mm, self.spec)

    def _check_intrinsics(self, intrinsics: Intrinsics) -> None:
        if self._fx_norm is None or self._warned_fx:
            return
        fx_norm = float(intrinsics.fx) / float(intrinsics.width)
        if abs(fx_norm / float(self._fx_norm) - 1.0) > FX_MISMATCH_WARN:
            log.warning(
                "camera differs from the training camera",
                fx_over_width=round(fx_norm, 4),
                trained_fx_over_width=round(float(self._fx_norm), 4),
            )
            self._warned_fx = True

    def estimate(self, prev: RgbdFrame, curr: RgbdFrame, intrinsics: Intrinsics) -> RelativePose:
        """T_prev_curr from the network; ok=False (identity) for too little valid depth or a non-finite output."""
        self._check_intrinsics(intrinsics)
        a = self._encode(prev)
        b = preprocess_frame(curr.color, curr.depth_mm, self.spec)
        self._cache = (curr, b)
        x = preprocess_pair(a, b)
        t_m, q, h, c = self._session.run(None, {"x": x, "h_in": self._h, "c_in": self._c})
        if not (np.isfinite(h).all() and np.isfinite(c).all()):
            self.reset()
            return failed_pose("non-finite network state (LSTM reset)")
        self._h, self._c = h, c
        if not (np.isfinite(t_m).all() and np.isfinite(q).all()):
            return failed_pose("non-finite network output")
        valid = min(float(np.mean(a[3] > 0)), float(np.mean(b[3] > 0)))
        if valid < self.min_valid_depth_fraction:
            return failed_pose(f"valid depth {valid:.1%} < {self.min_valid_depth_fraction:.0%}")
        T = pose_from_tq(t_m[0].astype(np.float64), q[0].astype(np.float64))
        cov = None if self._cov is None else self._cov.copy()
        return RelativePose(T, cov, 0, True)
