"""Monocular learned odometry (RGB only, no depth) run through onnxruntime.

Two networks, trained by tools/train_vo_mono.py, share this runner:
- ``vbpet_mono``: VbPET-style. A small convolutional motion network over the stacked RGB pair, an
  ACMix-style block (convolution and multi-head self-attention over the same q/k/v projections,
  mixed by learned weights), 4/2/1 spatial pyramid average pooling, an LSTM cell for temporal context.
- ``deepvo_mono``: the DeepVO-style ablation. The same convolutional stem and LSTM cell, the feature
  map flattened (no attention, no pyramid pooling).

Both regress T_prev_curr (camera optical frame, x right, y down, z forward) as a translation in
metres and a rotation vector in radians. Monocular translation scale is learned from the scenes'
statistics only; the attitude is what the flight-level metric scores. The LSTM state (h, c) is an
explicit graph input and output, kept here between calls and zeroed by ``reset()``.

Encoding of one frame (``preprocess_rgb``, also used by the trainer): area-resized to W x H,
(x / 255 - rgb_mean) / rgb_std, channels first; a pair is [prev, curr] stacked to 6 channels.
torch is never imported here.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import onnxruntime as ort

from flightd.vo.estimator import RelativePose, failed_pose
from flightd.vo.ukf import exp_so3

if TYPE_CHECKING:
    from flightd.vo.dataset import Intrinsics, RgbdFrame

__all__ = ["MODEL_PATHS", "MonoOdometry", "MonoSpec", "model_path", "preprocess_rgb"]

_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
MODEL_PATHS = {
    "vbpet_mono": _MODELS_DIR / "vo_vbpet_mono.onnx",
    "deepvo_mono": _MODELS_DIR / "vo_deepvo_mono.onnx",
}
SIDECAR_FORMAT = "flightd-vo-mono/1"


def model_path(name: str) -> Path:
    if name not in MODEL_PATHS:
        raise ValueError(f"unknown monocular model {name!r}; known: {sorted(MODEL_PATHS)}")
    return MODEL_PATHS[name]


@dataclass(frozen=True, slots=True)
class MonoSpec:
    width_px: int = 96
    height_px: int = 72
    rgb_mean: float = 0.5
    rgb_std: float = 0.25

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> MonoSpec:
        return MonoSpec(**{k: v for k, v in d.items() if k in MonoSpec.__dataclass_fields__})


def preprocess_rgb(color: np.ndarray, spec: MonoSpec) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, height_px, width_px) float32, normalised."""
    if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"preprocess_rgb: expected (H, W, 3) uint8, got {color.shape} {color.dtype}")
    small = cv2.resize(color, (spec.width_px, spec.height_px), interpolation=cv2.INTER_AREA)
    x = (small.astype(np.float32) / 255.0 - spec.rgb_mean) / spec.rgb_std
    return np.ascontiguousarray(x.transpose(2, 0, 1))


class MonoOdometry:
    """Frame-to-frame motion from two RGB frames (depth is ignored)."""

    def __init__(
        self,
        model: str | Path,
        *,
        name: str | None = None,
        intra_op_num_threads: int = 1,
    ) -> None:
        path = Path(model)
        side = path.with_suffix(".json")
        if not path.is_file():
            raise ValueError(f"monocular odometry model not found: {path} (tools/train_vo_mono.py)")
        if not side.is_file():
            raise ValueError(f"monocular odometry sidecar not found: {side}")
        meta = json.loads(side.read_text())
        if meta.get("format") != SIDECAR_FORMAT:
            raise ValueError(f"{side}: format is {meta.get('format')!r}, expected {SIDECAR_FORMAT!r}")
        self.meta: dict[str, Any] = meta
        self.spec = MonoSpec.from_dict(meta["preprocess"])
        self.hidden = int(meta["hidden"])
        self.name = name or str(meta.get("name", path.stem))
        so = ort.SessionOptions()
        so.intra_op_num_threads = intra_op_num_threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self._session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        names_in = [i.name for i in self._session.get_inputs()]
        names_out = [o.name for o in self._session.get_outputs()]
        if names_in != ["x", "h_in", "c_in"] or names_out != ["t_m", "rotvec", "h_out", "c_out"]:
            raise ValueError(f"{path}: unexpected graph inputs {names_in} / outputs {names_out}")
        cov = meta.get("covariance_6x6_diag")
        self._cov = np.diag(np.asarray(cov, np.float64)) if cov is not None else None
        self._h = np.zeros((1, self.hidden), np.float32)
        self._c = np.zeros((1, self.hidden), np.float32)
        self._cache: tuple[RgbdFrame, np.ndarray] | None = None

    def reset(self) -> None:
        self._h[:] = 0.0
        self._c[:] = 0.0
        self._cache = None

    def estimate(self, prev: RgbdFrame, curr: RgbdFrame, intrinsics: Intrinsics) -> RelativePose:
        if self._cache is not None and self._cache[0] is prev:
            a = self._cache[1]
        else:
            a = preprocess_rgb(prev.color, self.spec)
        b = preprocess_rgb(curr.color, self.spec)
        self._cache = (curr, b)
        x = np.concatenate([a, b])[None]
        t, rv, h, c = self._session.run(None, {"x": x, "h_in": self._h, "c_in": self._c})
        if not (np.isfinite(h).all() and np.isfinite(c).all()):
            self.reset()
            return failed_pose("non-finite network state (LSTM reset)")
        self._h, self._c = h, c
        if not (np.isfinite(t).all() and np.isfinite(rv).all()):
            return failed_pose("non-finite network output")
        T = np.eye(4)
        T[:3, :3] = exp_so3(rv[0].astype(np.float64))
        T[:3, 3] = t[0].astype(np.float64)
        return RelativePose(T, None if self._cov is None else self._cov.copy(), 0, True)
