"""The detector interface the daemon sees, its profile section and the registry of implementations.

    detector:
      type: blob            # or onnx
      blob: {min_area_px2: 12, max_area_px2: 500}
      onnx: {model_path: flightd/models/hole_yolo.onnx, input_size_px: [0, 0]}  # [0, 0]: from the model

`make_detector(config)` looks `type` up in DETECTOR_TYPES, builds that core (BlobDetector or
YoloDetector: pure, raising on bad input) and wraps it in a MeteredDetector, which is what a perception
task calls: `detect(image, t_s, frame_id) -> msgs.Detections`.

Error regime (STYLE 10): construction raises (ConfigError / ModelError with expected versus found), so
start-up stops; `detect()` never raises. An unusable image (None, not uint8, NaN-carrying float image,
wrong shape, zero size) returns empty Detections and counts `bad_frames`; an unexpected failure inside
the core (e.g. onnxruntime) returns empty Detections, counts `errors` and is logged with its traceback
at the 1st, 10th, 100th ... occurrence. `status()` reports the counters and latency percentiles.

Frames: Detection2D coordinates are raw (distorted) full-resolution pixels of the RGB image,
pixel-index convention (centre of the top-left pixel = (0, 0)). Time: `t_s` and `frame_id` are copied
from the camera frame; `latency_s` is the compute time of this call on `timer` (a perf counter by
default), the only field that is not a pure function of the inputs.

detect() is blocking, GIL-releasing work (OpenCV, onnxruntime): run it in an executor thread, one
thread per MeteredDetector (its counters are not locked).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np

from flightd.log import get_logger
from flightd.msgs import Detection2D, Detections
from flightd.perception.blob import BlobConfig, BlobDetector
from flightd.perception.window import Rect, WindowConfig, inside
from flightd.perception.yolo import YoloConfig, YoloDetector
from flightd.schema import ConfigError, param, section
from flightd.tracking.identity import BlockEvidenceConfig, block_evidence

log = get_logger("flightd.perception.detector")

LATENCY_WINDOW_FRAMES = 256  # percentiles in status() cover about the last 25 s at 10 Hz


@runtime_checkable
class Detector(Protocol):
    """What a perception task calls. Never raises on bad pixel data (see module docstring)."""

    name: str

    def detect(self, image: Any, t_s: float, frame_id: int) -> Detections: ...

    def status(self) -> dict[str, Any]: ...


class DetectorCore(Protocol):
    """A pure detector: hits of one image in raw full-resolution pixels; ValueError on an unusable image.
    With `window`, only the hits inside it, as the full frame has them (flightd.perception.window)."""

    name: str

    def find(self, image: Any, window: Rect | None = None) -> tuple[Detection2D, ...]: ...


DETECTOR_TYPES: dict[str, Callable[[DetectorConfig], DetectorCore]] = {
    "blob": lambda c: BlobDetector(c.blob),
    "onnx": lambda c: YoloDetector(c.onnx),
}


@dataclass(frozen=True)
class DetectorConfig:
    type: str = param("blob", doc="which detector runs", choices=tuple(DETECTOR_TYPES))
    blob: BlobConfig = section(BlobConfig, "OpenCV SimpleBlobDetector (thesis Table A.1)")
    onnx: YoloConfig = section(YoloConfig, "ONNX YOLOv8 / YOLO11 detect export through onnxruntime")
    block: BlockEvidenceConfig = section(
        BlockEvidenceConfig, "each hit's confidence: evidence of the target's block round it"
    )
    window: WindowConfig = section(
        WindowConfig, "after acquisition, search a window round the followed target's predicted pixel"
    )


class MeteredDetector:
    """Wraps a DetectorCore: stamps frames, times them, counts frames / empty / bad / errors."""

    def __init__(
        self,
        core: DetectorCore,
        *,
        timer: Callable[[], float] = time.perf_counter,
        block: BlockEvidenceConfig | None = None,
    ) -> None:
        self.core = core
        self.block = block if block is not None and block.enabled else None
        self.name = core.name
        self._timer = timer
        self.frames = 0  # every call to detect()
        self.empty_frames = 0  # good frames with no hit
        self.bad_frames = 0  # unusable images (empty result)
        self.errors = 0  # unexpected failures of the core (empty result)
        self.detections = 0  # hits over all frames
        self.last_error = ""
        self._latency_s: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW_FRAMES)
        self._latency_max_s = 0.0
        self.window_frames = 0  # frames searched in a window only
        self.window_misses = 0  # ... that found nothing there and searched the full frame too
        self.rest_frames = 0  # rest-of-frame searches (detect_rest)
        self.rest_errors = 0
        self._rest_core: Any = None
        self._rest_for: Any = None

    def supports_window(self) -> bool:
        """Whether the core can search a window exactly (blob: bounded blob size; ONNX: dynamic model)."""
        core = self.core
        guard = getattr(core, "guard_px", None)
        if callable(guard):
            return guard() is not None
        return bool(getattr(core, "supports_window", False))

    def detect(self, image: Any, t_s: float, frame_id: int, window: Rect | None = None) -> Detections:
        """The frame's hits; with `window`, those inside it, and when the window has none, the full
        frame's (a search of the whole same frame: a miss never costs the target a frame)."""
        self.frames += 1
        t0 = self._timer()
        items: tuple[Detection2D, ...] = ()
        # One read of the core per frame: a retune swaps in a new immutable core between frames
        # (swap_core), so a frame never sees half of the old settings and half of the new.
        core = self.core
        try:
            if window is not None:
                self.window_frames += 1
                items = core.find(image, window)
                if not items:
                    self.window_misses += 1
                    items = core.find(image)
            else:
                items = core.find(image)
            items = self._scored(image, items)
        except ValueError as e:
            self.bad_frames += 1
            self.last_error = f"bad image: {e}"
            if _log_now(self.bad_frames):
                log.warning(
                    "detector skipped a bad image", detector=self.name, reason=str(e), count=self.bad_frames
                )
        except Exception as e:  # the daemon keeps running; the task publishes an empty result instead
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            if _log_now(self.errors):
                log.exception("detector failed", detector=self.name, count=self.errors)
        else:
            self.detections += len(items)
            if not items:
                self.empty_frames += 1
        latency_s = self._timer() - t0
        self._latency_s.append(latency_s)
        self._latency_max_s = max(self._latency_max_s, latency_s)
        return Detections(t_s=t_s, frame_id=frame_id, detector=self.name, items=items, latency_s=latency_s)

    def _scored(self, image: Any, items: tuple[Detection2D, ...]) -> tuple[Detection2D, ...]:
        if self.block is None or not items:
            return items
        cfg = self.block
        return tuple(
            replace(d, confidence=block_evidence(image, d.u_px, d.v_px, d.size_px, cfg)) for d in items
        )

    def detect_rest(self, image: Any, t_s: float, frame_id: int, window: Rect) -> Detections:
        """The hits outside `window` (the rest of a frame whose window was searched), on another
        thread than detect(): a core of its own where the core is not thread-safe. Never raises; its
        counters are separate (`rest_*`)."""
        core = self.core
        if self._rest_for is not core:
            twin = getattr(core, "twin", None)
            self._rest_core, self._rest_for = (twin() if callable(twin) else core), core
        items: tuple[Detection2D, ...] = ()
        try:
            hits = self._rest_core.find(image)
            items = self._scored(image, tuple(d for d in hits if not inside(window, d.u_px, d.v_px)))
        except Exception as e:  # as detect(): an empty batch instead
            self.rest_errors += 1
            if _log_now(self.rest_errors):
                log.warning("rest-of-frame search failed", detector=self.name, error=str(e))
        self.rest_frames += 1
        return Detections(t_s=t_s, frame_id=frame_id, detector=self.name, items=items)

    def retuned_core(self, config: DetectorConfig) -> DetectorCore:
        """A new core for `config`, sharing what cannot change live (the onnxruntime session);
        raises ConfigError for settings that cannot apply (the caller keeps the old core)."""
        if config.type != self.name:
            raise ConfigError(f"detector type {config.type!r} cannot change while running ({self.name})")
        if config.type == "onnx":
            return cast(YoloDetector, self.core).with_runtime(config.onnx)
        return DETECTOR_TYPES[config.type](config)

    def swap_core(self, core: DetectorCore) -> None:
        """Hand a new core to the detector thread: its next frame uses it (an atomic reference swap)."""
        self.core = core

    def status(self) -> dict[str, Any]:
        lat = np.asarray(self._latency_s, dtype=np.float64)
        p50, p99 = (float(x) for x in np.percentile(lat, [50, 99])) if lat.size else (0.0, 0.0)
        out: dict[str, Any] = {
            "detector": self.name,
            "frames": self.frames,
            "empty_frames": self.empty_frames,
            "bad_frames": self.bad_frames,
            "errors": self.errors,
            "detections": self.detections,
            "last_error": self.last_error,
            "latency_p50_ms": p50 * 1e3,
            "latency_p99_ms": p99 * 1e3,
            "latency_max_ms": self._latency_max_s * 1e3,
            "window_frames": self.window_frames,
            "window_misses": self.window_misses,
            "rest_frames": self.rest_frames,
        }
        core_status = getattr(self.core, "status", None)
        if callable(core_status):
            out["core"] = core_status()
        return out


def _log_now(count: int) -> bool:
    """Log the 1st, 10th, 100th, ... occurrence: loud at first, never a log flood at 10 Hz."""
    digits = str(count)
    return digits[0] == "1" and digits[1:] == "0" * (len(digits) - 1)


def make_detector(
    config: DetectorConfig, *, timer: Callable[[], float] = time.perf_counter
) -> MeteredDetector:
    """The profile's detector, ready to run; raises ConfigError / ModelError if it cannot be built."""
    build = DETECTOR_TYPES[config.type]
    return MeteredDetector(build(config), timer=timer, block=config.block)
