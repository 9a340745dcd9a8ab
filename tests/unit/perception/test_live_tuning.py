"""Detector and depth settings as live parameters: a PARAM_SET changes what the next frame gives,
refused values change nothing, and a frame in flight finishes on the settings it started with."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flightd import console
from flightd.app import build
from flightd.config import Profile
from flightd.msgs import CameraFrame, Detection2D
from flightd.perception import task as task_module
from flightd.perception.detector import DetectorConfig, MeteredDetector
from flightd.perception.yolo import YoloConfig
from flightd.schema import ConfigError, load
from tests.unit.perception.test_yolo import bright_spot, brightest_pixel_model, detector
from tests.unit.record import replay_scene as scene

pytestmark = pytest.mark.timeout(60)


def app_profile(port: int = 14560, depth: str = "plane") -> Profile:
    return load(
        Profile,
        {
            "camera": {
                "width_px": 320,
                "height_px": 240,
                "fx": 300.0,
                "fy": 300.0,
                "cx": 159.5,
                "cy": 119.5,
                "k": [0, 0, 0, 0],
            },
            "perception": {
                "enabled": True,
                "detector": {"type": "blob", "blob": {"min_area_px2": 20, "max_area_px2": 400}},
                "depth": {"method": depth},
            },
            "operator": {"enabled": True, "url": f"udpin:127.0.0.1:{port}"},
        },
    )


def frame(i: int = 0) -> CameraFrame:
    return CameraFrame(1.0 + i, i, scene.image(np.random.default_rng(i)))


def test_a_param_set_changes_the_next_frame_through_the_daemon_wiring() -> None:
    app = build(app_profile())
    assert app.perception is not None and app.operator is not None
    params, perception = app.operator.params, app.perception
    assert len(perception.process_camera(frame()).points) == 3
    # When the smallest blob area goes above the holes' area (~113 px^2)
    ok, reason = params.set("DET_MIN_AREA", 200.0)
    # Then the very next frame finds nothing, and the table and the running core agree
    assert ok, reason
    assert perception.process_camera(frame(1)).points == ()
    assert perception.detector.core.config.min_area_px2 == 200.0  # type: ignore[attr-defined]
    # and back
    assert params.set("DET_MIN_AREA", 20.0)[0]
    assert len(perception.process_camera(frame(2)).points) == 3


@pytest.fixture
def wired() -> Any:
    app = build(app_profile())
    assert app.perception is not None and app.operator is not None
    return app.operator.params, app.perception


def test_out_of_range_and_inconsistent_values_are_refused_and_change_nothing(wired: Any) -> None:
    params, perception = wired
    core = perception.detector.core
    for name, value, why in (
        ("DET_MIN_AREA", 2e8, "outside"),
        ("DET_MIN_AREA", 500.0, "must not exceed"),  # above DET_MAX_AREA (400)
        ("DET_BLOB_COLOR", 128, "0 (dark) or 255"),
        ("DET_THR_MIN", 250.0, "below threshold_max"),
        ("YOLO_CONF", 1.5, "outside"),
        ("PLN_MAX_DEPTH", 0.05, "outside"),
    ):
        old = params.get(name)
        ok, reason = params.set(name, value)
        assert not ok and why in reason, (name, reason)
        assert params.get(name) == old
    assert perception.detector.core is core  # no new core was handed over
    assert len(perception.process_camera(frame()).points) == 3


def test_a_setting_the_running_objects_cannot_take_is_rolled_back(
    wired: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    params, perception = wired
    core, depth = perception.detector.core, perception.depth

    def refuse(*_a: Any, **_k: Any) -> Any:
        raise ValueError("depth backend refuses")

    monkeypatch.setattr(task_module, "NormalEstimation", refuse)
    ok, reason = params.set("PLN_INL_ABS", 0.02)
    assert not ok and "depth backend refuses" in reason
    assert params.get("PLN_INL_ABS") == 0.01 and perception.depth is depth
    # A combined change (as a future multi-value set would make) is all or nothing too
    cfg = params.config.perception
    new_det = DetectorConfig(type="blob", blob=cfg.detector.blob.__class__(min_area_px2=50.0))
    with pytest.raises(ValueError, match="refuses"):
        perception.retune(new_det, load(type(cfg.depth), {"plane": {"inlier_abs_m": 0.03}}))
    assert perception.detector.core is core and perception.depth is depth


def test_depth_fusion_thresholds_reach_the_running_fusion() -> None:
    app = build(app_profile(depth="fusion"))
    assert app.perception is not None and app.operator is not None
    before = app.perception.depth
    assert app.operator.params.set("FUS_MAX_DEPTH", 1.5)[0]
    assert app.perception.depth is not before
    assert app.perception.depth.config.max_depth_m == 1.5  # type: ignore[union-attr]


class GatedCore:
    """A detector core whose find() waits for the test: a frame stays in flight."""

    name = "blob"

    def __init__(self, label: float, gate: threading.Event | None = None) -> None:
        self.label, self.gate = label, gate
        self.entered = threading.Event()

    def find(self, image: Any) -> tuple[Detection2D, ...]:
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(5.0)
        return (Detection2D(self.label, 0.0, 1.0, 1.0),)


async def test_a_frame_in_flight_finishes_on_the_old_core_and_the_next_uses_the_new() -> None:
    app = build(app_profile())
    perception = app.perception
    assert perception is not None
    gate = threading.Event()
    old, new = GatedCore(1.0, gate), GatedCore(2.0)
    perception.detector = MeteredDetector(old)
    results: list[float] = []
    task = asyncio.create_task(perception.run())
    sub = perception.t_det.subscribe()
    try:
        perception.camera.publish(frame(0))
        assert await asyncio.to_thread(old.entered.wait, 5.0)
        perception.detector.swap_core(new)  # while frame 0 is inside old.find()
        gate.set()
        results.append((await asyncio.wait_for(sub.next(), 5.0)).items[0].u_px)
        perception.camera.publish(frame(1))
        results.append((await asyncio.wait_for(sub.next(), 5.0)).items[0].u_px)
    finally:
        task.cancel()
    assert results == [1.0, 2.0]


def test_yolo_thresholds_retune_without_a_new_session(tmp_path: Path) -> None:
    path = brightest_pixel_model(tmp_path / "m.onnx", 20.0, [(60.0, 60.0, 20.0, 20.0, 0.5)])
    det = MeteredDetector(detector(path))
    img = bright_spot((320, 320), 200.0, 150.0, 4.0)
    assert len(det.detect(img, 0.0, 0).items) == 2
    det.swap_core(
        det.retuned_core(
            DetectorConfig(type="onnx", onnx=YoloConfig(model_path=str(path), conf_threshold=0.6))
        )
    )
    assert len(det.detect(img, 0.0, 1).items) == 1
    assert det.core._session is not None  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="cannot change while running"):
        det.retuned_core(
            DetectorConfig(type="onnx", onnx=YoloConfig(model_path=str(path), input_size_px=(640, 640)))
        )
    with pytest.raises(ConfigError, match="type"):
        det.retuned_core(DetectorConfig(type="blob"))


async def test_param_set_over_mavlink_retunes_the_detector(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    app = build(app_profile(port))
    assert app.operator is not None and app.perception is not None
    await app.operator.start()
    serve = asyncio.create_task(app.operator.run())
    client = console.OperatorClient(f"udpout:127.0.0.1:{port}")
    await client.open()
    try:
        assert await client.find_daemon(3.0)
        row = await client.param_get("DET_MIN_AREA", 3.0)
        assert row is not None and row.value == 20.0
        ok, answer, reason = await client.param_set(row, 200.0, 3.0)
        assert ok and answer is not None and answer.value == 200.0, reason
        assert app.perception.process_camera(frame()).points == ()
        # refused: the old value comes back with the reason
        ok, answer, reason = await client.param_set(row, 1e9, 3.0)
        assert not ok and answer is not None and answer.value == 200.0 and "outside" in reason
    finally:
        await client.close()
        serve.cancel()
