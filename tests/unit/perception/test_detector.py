"""The daemon-facing detector: registry and profile section, frame stamping, counters and latency,
and the promise that detect() never raises — bad images and failing cores give empty Detections."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from flightd.msgs import Detection2D, Detections
from flightd.perception.detector import (
    DETECTOR_TYPES,
    Detector,
    DetectorConfig,
    MeteredDetector,
    _log_now,
    make_detector,
)
from flightd.perception.yolo import ModelError
from flightd.schema import ConfigError, load


class FakeTimer:
    """Returns 10.0, 10.0 + step, 10.0 + 2 step, ...: each detect() then takes exactly `step` seconds."""

    def __init__(self, step_s: float) -> None:
        self.t_s, self.step_s = 10.0 - step_s, step_s

    def __call__(self) -> float:
        self.t_s += self.step_s
        return self.t_s


class ScriptedCore:
    """A core that returns or raises what it is told, frame by frame."""

    name = "scripted"

    def __init__(self, script: list[Any]) -> None:
        self.script = list(script)

    def find(self, image: Any) -> tuple[Detection2D, ...]:
        step = self.script.pop(0)
        if isinstance(step, Exception):
            raise step
        return tuple(step)


def hole_frame(centres: list[tuple[int, int]]) -> np.ndarray:
    frame = np.full((480, 640, 3), 190, np.uint8)
    for u, v in centres:
        cv2.circle(frame, (u, v), 7, (40, 40, 40), -1, cv2.LINE_AA)
    return frame


def test_blob_profile_section_builds_a_working_detector() -> None:
    # Given: the profile's detector section with one override
    cfg = load(
        DetectorConfig, {"type": "blob", "blob": {"max_area_px2": 400}}, source="p.yaml", path="detector"
    )
    det = make_detector(cfg, timer=FakeTimer(0.004))
    assert isinstance(det, Detector)
    # When
    out = det.detect(hole_frame([(100, 100), (400, 300)]), t_s=12.5, frame_id=7)
    # Then: the frame's stamps, the detector's name, its hits and the measured latency
    assert isinstance(out, Detections)
    assert (out.t_s, out.frame_id, out.detector, out.latency_s) == (12.5, 7, "blob", pytest.approx(0.004))
    assert sorted((round(d.u_px), round(d.v_px)) for d in out.items) == [(100, 100), (400, 300)]
    s = det.status()
    assert (s["frames"], s["empty_frames"], s["bad_frames"], s["errors"], s["detections"]) == (1, 0, 0, 0, 2)


def test_default_profile_is_the_blob_detector() -> None:
    assert make_detector(DetectorConfig()).name == "blob"


def test_registry_and_profile_choices_agree() -> None:
    assert set(DETECTOR_TYPES) == {"blob", "onnx"}
    with pytest.raises(ConfigError, match=r"detector.type = 'yolo' is not one of \['blob', 'onnx'\]"):
        load(DetectorConfig, {"type": "yolo"}, source="p.yaml", path="detector")
    with pytest.raises(ConfigError, match=r"detector\.blob\.min_area: unknown key"):
        load(DetectorConfig, {"blob": {"min_area": 3}}, source="p.yaml", path="detector")


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (None, "image is None"),
        (np.full((480, 640, 3), np.nan, np.float32), "dtype is float32"),
        (np.zeros((0, 0, 3), np.uint8), "image is empty"),
        ("frame.png", "must be a numpy array"),
        (np.zeros((480, 640, 5), np.uint8), "shape"),
    ],
)
def test_bad_images_give_empty_detections_and_are_counted(image: Any, reason: str) -> None:
    det = make_detector(DetectorConfig())
    out = det.detect(image, t_s=1.0, frame_id=3)
    assert (out.items, out.t_s, out.frame_id) == ((), 1.0, 3)
    s = det.status()
    assert (s["frames"], s["bad_frames"], s["errors"], s["empty_frames"]) == (1, 1, 0, 0)
    assert reason in s["last_error"]


def test_a_failing_core_gives_empty_detections_and_counts_errors() -> None:
    hit = Detection2D(1.0, 2.0, 3.0, 0.5)
    det = MeteredDetector(
        ScriptedCore([[hit], RuntimeError("onnxruntime: CUDA failure"), [], ValueError("bad"), [hit, hit]]),
        timer=FakeTimer(0.01),
    )
    outs = [det.detect(np.zeros((4, 4), np.uint8), t_s=float(i), frame_id=i) for i in range(5)]
    assert [len(o.items) for o in outs] == [1, 0, 0, 0, 2]
    s = det.status()
    assert (s["frames"], s["errors"], s["bad_frames"], s["empty_frames"], s["detections"]) == (5, 1, 1, 1, 3)
    assert s["last_error"] == "bad image: bad"
    assert s["latency_p50_ms"] == pytest.approx(10.0) and s["latency_max_ms"] == pytest.approx(10.0)


def test_latency_percentiles_cover_a_recent_window() -> None:
    class Ramp:
        """Latencies 1, 2, ..., 300 ms."""

        def __init__(self) -> None:
            self.calls = 0

        def __call__(self) -> float:
            self.calls += 1
            frame, end = divmod(self.calls - 1, 2)
            return frame * 1.0 + end * (frame + 1) * 1e-3

    det = MeteredDetector(ScriptedCore([[]] * 300), timer=Ramp())
    for i in range(300):
        det.detect(None, float(i), i)
    s = det.status()
    # the window holds the last 256 frames: 45 .. 300 ms
    assert s["latency_p50_ms"] == pytest.approx(np.percentile(np.arange(45, 301), 50))
    assert s["latency_p99_ms"] == pytest.approx(np.percentile(np.arange(45, 301), 99))
    assert s["latency_max_ms"] == pytest.approx(300.0)


def test_status_before_any_frame() -> None:
    s = make_detector(DetectorConfig()).status()
    assert (s["frames"], s["latency_p50_ms"], s["last_error"]) == (0, 0.0, "")


def test_log_at_decades_only() -> None:
    assert [n for n in range(1, 2001) if _log_now(n)] == [1, 10, 100, 1000]


def test_onnx_profile_section(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    # Given: a 256x320 model (4:3 input) answering one box at the input centre
    out = np.array([[[160.0], [128.0], [32.0], [32.0], [0.8]]], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Constant", [], ["output0"], value=numpy_helper.from_array(out))],
        "g",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 256, 320])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 5, 1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, {"names": "{0: 'hole'}"})
    path = tmp_path / "hole_yolo.onnx"
    onnx.save(model, str(path))
    cfg = load(
        DetectorConfig, {"type": "onnx", "onnx": {"model_path": str(path)}}, source="p.yaml", path="detector"
    )
    det = make_detector(cfg)
    # When: a 1440x1080 frame (scale 2/9, 8 px bars top and bottom)
    res = det.detect(np.zeros((1080, 1440, 3), np.uint8), t_s=2.0, frame_id=1)
    # Then: the box centre maps to the image centre
    (hit,) = res.items
    assert (res.detector, hit.u_px, hit.v_px, hit.size_px) == ("onnx", 719.5, 539.5, 144.0)
    assert det.status()["core"]["input_hw_px"] == (256, 320)
    assert det.detect(None, 3.0, 2).items == ()


def test_onnx_profile_without_a_model_stops_start_up(tmp_path: Path) -> None:
    cfg = load(DetectorConfig, {"type": "onnx", "onnx": {"model_path": str(tmp_path / "missing.onnx")}})
    with pytest.raises(ModelError, match="model file not found"):
        make_detector(cfg)
