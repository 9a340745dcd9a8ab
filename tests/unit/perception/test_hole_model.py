"""The packaged hole detector (flightd/models/hole_yolo.onnx, tools/train_hole_detector.py) finds the hole.

The shipped model runs through YoloDetector unchanged (default config: the packaged path) on freshly
rendered full 1440 x 1080 frames of the simulated scene, close range, a scene seed the model was not
trained on. A hit is a detection within max(4 px, hole diameter) of the true hole centre, as in the
evaluation of the training tool.
"""

from __future__ import annotations

import math

import pytest

from flightd.perception.yolo import PACKAGED_MODEL, YoloConfig, YoloDetector
from flightd.sim.scene import Scene, SceneConfig

# (distance m, azimuth deg, elevation deg, roll deg, offset (x_W, y_W) m): close range, hand-held poses
VIEWS = (
    (1.0, 0.0, 0.0, 0.0, (0.0, 0.0)),
    (1.2, 20.0, -10.0, 35.0, (0.15, -0.1)),
    (0.8, -15.0, 10.0, -60.0, (-0.1, 0.08)),
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(SceneConfig(), seed=424242)


@pytest.fixture(scope="module")
def detector() -> YoloDetector:
    assert PACKAGED_MODEL.is_file(), f"packaged model missing: {PACKAGED_MODEL}"
    return YoloDetector(YoloConfig())


def test_packaged_model_contract(detector: YoloDetector) -> None:
    info = detector.info
    assert info.path == str(PACKAGED_MODEL)
    assert info.names == {0: "hole"}
    assert info.input_hw_px == (720, 960)
    assert info.output_layout == "channels_first"
    assert PACKAGED_MODEL.stat().st_size < 15e6


@pytest.mark.parametrize("view", VIEWS)
def test_finds_the_hole_at_close_range(scene: Scene, detector: YoloDetector, view: tuple) -> None:
    d, az, el, roll, offset = view
    image, truth = scene.render_rgb(scene.view_of_target(d, az, el, roll, offset_m=offset), t_s=0.5)
    target = truth.targets[0]
    assert target.visible
    dets = detector.find(image)
    tol = max(4.0, target.hole_diameter_px)
    dist = [math.hypot(h.u_px - target.uv_px[0], h.v_px - target.uv_px[1]) for h in dets]
    assert dets, "no detection"
    best = min(range(len(dets)), key=dist.__getitem__)
    assert dist[best] <= tol, f"nearest detection {dist[best]:.1f} px from the hole (tolerance {tol:.1f})"
    # the hole is the most confident detection (every hit scored above YoloConfig's default 0.25),
    # the box fits the hole's size, and distractors do not crowd the frame
    assert dets[0] is dets[best]
    assert 0.4 * target.hole_diameter_px <= dets[best].size_px <= 2.5 * max(target.hole_diameter_px, 4.0)
    assert len(dets) <= 2
