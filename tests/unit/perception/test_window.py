"""Track-guided detection window: the policy (when full frame, when window, how large) and the
detectors' window search, which must give the full frame's hits inside the window (to 0.01 px) and,
with the rest-of-frame search, every hit of the full frame exactly once.

Frames are simulator renders (flightd.sim.scene: the wall, its hole and look-alikes) at fixed seeds.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.app import make_perception
from flightd.bus import Bus
from flightd.config import load_profile
from flightd.harness import REPO_ROOT
from flightd.msgs import CameraFrame, Detection2D, Detections, MissionStatus
from flightd.perception.blob import BlobConfig, BlobDetector
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.detector import DetectorConfig, MeteredDetector
from flightd.perception.task import PerceptionTask
from flightd.perception.window import (
    WindowConfig,
    WindowPolicy,
    half_side_px,
    inside,
    window_rect,
)
from flightd.perception.yolo import YoloConfig, YoloDetector, letterbox_image, letterbox_region
from flightd.schema import ConfigError, load
from flightd.sim.scene import Scene, SceneConfig
from flightd.tracking.core import TargetState, TrackEstimate

CAM = KannalaBrandtCamera.thesis()
EXACT_PX = 0.01


@dataclass(frozen=True)
class Est:
    """A TrackEstimate's fields that the policy reads."""

    t_s: float = 10.0
    valid: bool = True
    confirmed: bool = True
    in_fov: bool = True
    p_cam_m: tuple[float, float, float] = (0.05, -0.02, 1.0)
    v_body_frd_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    var_world_m2: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    last_hit_t_s: float = 9.95


def policy(**cfg: object) -> WindowPolicy:
    return WindowPolicy(WindowConfig(**cfg), CAM)  # type: ignore[arg-type]


# --- policy ---------------------------------------------------------------------------------------


def test_full_frame_until_the_mission_is_past_acquisition() -> None:
    p = policy()
    for state in (None, "idle", "acquire", "recover", "abort", "retreat", "done"):
        assert p.plan(10.0, Est(), state).window is None, state
    for state in ("align", "approach", "contact", "hold"):
        assert p.plan(10.0, Est(), state).window is not None, state


@pytest.mark.parametrize(
    "est, reason",
    [
        (None, "no_target"),
        (Est(valid=False), "no_target"),
        (Est(confirmed=False), "no_target"),
        (Est(in_fov=False), "no_target"),
        (Est(last_hit_t_s=9.0), "stale"),  # the detector has not seen it for 1 s
        (Est(t_s=11.0), "stale"),  # estimate and frame 1 s apart
        (Est(last_hit_t_s=math.nan), "stale"),
        (Est(p_cam_m=(0.0, 0.0, -1.0)), "behind"),
        (Est(p_cam_m=(math.nan, 0.0, 1.0)), "behind"),
        (Est(p_cam_m=(0.0, 0.0, 0.05)), "too_large"),  # 5 cm from the lens: the target fills the view
        (Est(p_cam_m=(30.0, 0.0, 1.0)), "behind"),  # far outside the image
    ],
)
def test_full_frame_without_a_usable_target(est: Est | None, reason: str) -> None:
    plan = policy().plan(10.0, est, "align")
    assert plan.window is None and plan.reason == reason


def test_disabled_always_searches_the_full_frame() -> None:
    assert policy(enabled=False).plan(10.0, Est(), "align").reason == "disabled"


def test_window_is_centred_on_the_projected_estimate() -> None:
    est = Est()
    plan = policy().plan(10.0, est, "align")
    assert plan.window is not None
    uv, _ = CAM.project(np.asarray([est.p_cam_m]))
    u, v = uv[0]
    x, y, w, h = plan.window
    assert abs((x + (w - 1) / 2) - u) <= 1.0 and abs((y + (h - 1) / 2) - v) <= 1.0
    assert w * h < 0.05 * CAM.width * CAM.height  # a few percent of the frame at 1 m


def test_periodic_rest_of_frame_search() -> None:
    p = policy(full_every_s=0.5)
    plans = [
        p.plan(10.0 + 0.1 * k, replace(Est(), t_s=10.0 + 0.1 * k, last_hit_t_s=10.0 + 0.1 * k), "align")
        for k in range(11)
    ]
    assert all(pl.window is not None for pl in plans)
    assert [k for k, pl in enumerate(plans) if pl.rest] == [0, 5, 10]
    # a rest search that cannot start yet (the last one still runs) is taken at the next frame
    q = policy(full_every_s=0.5)
    assert not q.plan(10.0, Est(), "align", rest_possible=False).rest
    assert q.plan(10.05, Est(), "align").rest


def test_full_frame_counts_as_the_periodic_search() -> None:
    p = policy(full_every_s=0.5)
    assert p.plan(10.0, Est(), "acquire").window is None
    assert not p.plan(10.1, Est(), "align").rest  # the full frame 0.1 s ago covered it
    assert p.plan(10.5, replace(Est(), t_s=10.5, last_hit_t_s=10.45), "align").rest


@settings(max_examples=200, deadline=None)
@given(
    z=st.floats(0.2, 5.0),
    sigma=st.floats(0.0, 0.2),
    speed=st.floats(0.0, 3.0),
    dt=st.floats(0.0, 0.2),
    age=st.floats(0.0, 0.5),
)
def test_window_grows_with_uncertainty_speed_and_age(
    z: float, sigma: float, speed: float, dt: float, age: float
) -> None:
    cfg = WindowConfig()
    base = Est(t_s=10.0, last_hit_t_s=10.0, var_world_m2=(0.0, 0.0, 0.0))
    h0 = half_side_px(cfg, base, 10.0, CAM.fx, z)
    est = Est(
        t_s=10.0 + dt,
        last_hit_t_s=10.0 - age,
        var_world_m2=(sigma**2, 0.0, 0.0),
        v_body_frd_mps=(speed, 0.0, 0.0),
    )
    h = half_side_px(cfg, est, 10.0, CAM.fx, z)
    assert h >= h0 >= cfg.min_half_px
    expected = h0 + CAM.fx * (cfg.n_sigma * sigma + speed * dt) / z + cfg.growth_px_per_s * age
    assert h == pytest.approx(max(cfg.min_half_px, expected), rel=1e-9)


@settings(max_examples=300, deadline=None)
@given(
    u=st.floats(-100.0, 1600.0),
    v=st.floats(-100.0, 1200.0),
    half=st.floats(1.0, 400.0),
)
def test_window_rect_covers_the_square_inside_the_image(u: float, v: float, half: float) -> None:
    rect = window_rect(u, v, half, CAM.width, CAM.height)
    if rect is None:
        assert u + half < 0 or v + half < 0 or u - half >= CAM.width or v - half >= CAM.height
        return
    x, y, w, h = rect
    assert x >= 0 and y >= 0 and x + w <= CAM.width and y + h <= CAM.height and w > 0 and h > 0
    # every image pixel of the square is in the rect
    for px, py in ((u - half, v - half), (u + half, v + half), (u, v)):
        cx, cy = min(max(px, 0.0), CAM.width - 1.0), min(max(py, 0.0), CAM.height - 1.0)
        if abs(cx - u) <= half and abs(cy - v) <= half:
            assert inside(rect, math.floor(cx), math.floor(cy))


def test_profile_keys_are_checked_with_one_clear_line() -> None:
    cfg = load(DetectorConfig, {"window": {"full_every_s": 1.0, "states": ["approach"]}})
    assert cfg.window.full_every_s == 1.0 and cfg.window.states == ("approach",)
    with pytest.raises(ConfigError, match=r"window\.states.*'landing' is not a mission state"):
        load(DetectorConfig, {"window": {"states": ["landing"]}})
    with pytest.raises(ConfigError, match=r"window\.margin_px"):
        load(DetectorConfig, {"window": {"margin_px": -1}})
    with pytest.raises(ConfigError, match=r"window.*unknown key"):
        load(DetectorConfig, {"window": {"margin": 3}})


# --- detectors: a window gives the full frame's hits inside it ------------------------------------

VIEWS = (
    (1.2, 20.0, -10.0, 35.0, (0.15, -0.1)),
    (1.0, 0.0, 0.0, 0.0, (0.0, 0.0)),
    (2.0, -15.0, 10.0, -60.0, (-0.1, 0.08)),
)


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    scene = Scene(SceneConfig(), seed=424242)
    return [
        scene.render_rgb(scene.view_of_target(d, az, el, roll, offset_m=off), t_s=0.5)[0]
        for d, az, el, roll, off in VIEWS
    ]


def windows_round(hits: tuple[Detection2D, ...], size_px: int) -> list[tuple[int, int, int, int]]:
    """Windows centred on, beside and just clear of each hit (its edge near the hit)."""
    out = []
    for d in hits:
        for du, dv in ((0, 0), (-0.6 * size_px, 0.3 * size_px), (0.45 * size_px, -0.45 * size_px)):
            x, y = round(d.u_px + du - size_px / 2), round(d.v_px + dv - size_px / 2)
            x, y = min(max(x, 0), CAM.width - size_px), min(max(y, 0), CAM.height - size_px)
            out.append((x, y, size_px, size_px))
    return out


def assert_same(window_hits: tuple[Detection2D, ...], full_inside: list[Detection2D]) -> None:
    assert len(window_hits) == len(full_inside)
    key = lambda d: (round(d.u_px), round(d.v_px))  # noqa: E731
    for a, b in zip(sorted(window_hits, key=key), sorted(full_inside, key=key), strict=True):
        assert abs(a.u_px - b.u_px) <= EXACT_PX and abs(a.v_px - b.v_px) <= EXACT_PX
        assert abs(a.size_px - b.size_px) <= EXACT_PX and abs(a.confidence - b.confidence) <= 1e-4


@pytest.mark.parametrize("downscale", [1.0, 0.5])
def test_blob_window_equals_the_full_frame_inside_it(frames: list[np.ndarray], downscale: float) -> None:
    det = BlobDetector(BlobConfig(downscale=downscale))
    checked = 0
    for img in frames:
        full = det.find(img)
        assert full
        for win in windows_round(full, 160):
            assert_same(det.find(img, win), [d for d in full if inside(win, d.u_px, d.v_px)])
            checked += 1
    assert checked >= 9


def test_blob_window_needs_bounded_blobs() -> None:
    assert BlobDetector(BlobConfig()).guard_px() is not None
    assert BlobDetector(BlobConfig(filter_by_area=False)).guard_px() is None


@pytest.fixture(scope="module")
def yolo() -> YoloDetector:
    return YoloDetector(YoloConfig())


def test_packaged_model_takes_windows(yolo: YoloDetector) -> None:
    assert yolo.supports_window and yolo.info.input_hw_px == (720, 960)


def test_letterbox_region_is_the_full_letterbox_cut(frames: list[np.ndarray], yolo: YoloDetector) -> None:
    img = frames[0]
    box = yolo.geometry(img.shape[:2])
    full = letterbox_image(img, box)
    for x, y, w, h in (
        (16, 32, 256, 192),
        (0, 0, 960, 720),
        (944, 704, 16, 16),
        (480, 0, 480, 160),
        (0, 352, 96, 368),
    ):
        assert np.array_equal(letterbox_region(img, box, (x, y, w, h)), full[y : y + h, x : x + w])


def test_onnx_window_equals_the_full_frame_inside_it(frames: list[np.ndarray], yolo: YoloDetector) -> None:
    checked = 0
    for img in frames:
        full = yolo.find(img)
        assert full
        for win in windows_round(full, 160):
            region = yolo.input_region(img.shape[:2], win)
            assert region[0] % 16 == 0 and region[1] % 16 == 0 and region[2] % 16 == 0
            assert region[2] * region[3] < 0.2 * 960 * 720  # a fraction of the full input
            assert_same(yolo.find(img, win), [d for d in full if inside(win, d.u_px, d.v_px)])
            checked += 1
    assert checked >= 9


@pytest.mark.parametrize("kind", ["blob", "onnx"])
def test_window_and_rest_give_every_full_frame_hit_once(frames: list[np.ndarray], kind: str) -> None:
    det = MeteredDetector(BlobDetector() if kind == "blob" else YoloDetector(YoloConfig()))
    for img in frames:
        full = det.detect(img, 0.0, 0).items
        win = windows_round(full, 200)[0]
        got = det.detect(img, 0.0, 0, win).items + det.detect_rest(img, 0.0, 0, win).items
        assert_same(got, list(full))


def test_a_window_that_finds_nothing_searches_the_full_frame(frames: list[np.ndarray]) -> None:
    det = MeteredDetector(BlobDetector())
    img = frames[1]
    full = det.detect(img, 0.0, 0).items
    empty = (0, 0, 40, 40)
    assert not BlobDetector().find(img, empty)
    got = det.detect(img, 0.0, 0, empty)
    assert_same(got.items, list(full))
    assert det.window_frames == 1 and det.window_misses == 1


# --- the perception task: the window from the bus's estimate and mission state ---------------------


def _estimate_at(u_px: float, v_px: float, z_m: float, t_s: float) -> TrackEstimate:
    ray = CAM.unproject(np.asarray([[u_px, v_px]]))[0]
    p = tuple(float(c) for c in ray / ray[2] * z_m)
    return TrackEstimate(
        t_s=t_s,
        track_id=1,
        valid=True,
        state=TargetState.FOUND,
        confirmed=True,
        selected=True,
        p_world_ned_m=(0.0, 0.0, 0.0),
        p_body_frd_m=(0.0, 0.0, 0.0),
        p_cam_m=p,  # type: ignore[arg-type]
        v_body_frd_mps=(0.0, 0.0, 0.0),
        var_world_m2=(1e-6, 1e-6, 1e-6),
        distance_m=z_m,
        in_fov=True,
        hits=20,
        last_hit_t_s=t_s - 0.05,
    )


def _mission(state: str) -> MissionStatus:
    nan = math.nan
    return MissionStatus(1.0, state, "", "", nan, nan, 1.0, False, False, 1.0)


def _two_holes() -> np.ndarray:
    img = np.full((CAM.height, CAM.width, 3), 215, np.uint8)
    cv2.circle(img, (700, 500), 4, (30, 30, 30), -1, lineType=cv2.LINE_AA)  # the target
    cv2.circle(img, (200, 900), 4, (30, 30, 30), -1, lineType=cv2.LINE_AA)  # a look-alike
    return img


@pytest.fixture
def perception() -> Iterator[tuple[Bus, PerceptionTask]]:
    profile = load_profile(REPO_ROOT / "profiles" / "sitl.yaml", {"perception": {"enabled": True}})
    bus = Bus()
    task = make_perception(profile, bus)
    yield bus, task
    task._det_pool.shutdown(wait=True)
    task._rest_pool.shutdown(wait=True)


def test_lockstep_frames_search_the_window_and_merge_the_periodic_rest(
    perception: tuple[Bus, PerceptionTask],
) -> None:
    bus, task = perception
    img = _two_holes()
    bus.topic("mission_status", MissionStatus).publish(_mission("acquire"))
    bus.topic("target_estimate", TrackEstimate).publish(_estimate_at(700.0, 500.0, 1.0, 1.0))
    full = task.submit_camera(CameraFrame(1.0, 1, img)).result(timeout=20).items
    assert len(full) == 2  # acquiring: the full frame
    bus.topic("mission_status", MissionStatus).publish(_mission("align"))
    got = []
    for k in range(6):
        t = 1.1 + 0.1 * k
        bus.topic("target_estimate", TrackEstimate).publish(_estimate_at(700.0, 500.0, 1.0, t))
        got.append(task.submit_camera(CameraFrame(t, 2 + k, img)).result(timeout=20).items)
    # the first windowed frame is 0.1 s after the full one: window only (the target), and the rest
    # of the frame again 0.5 s after that full frame, merged into the same batch
    assert [len(g) for g in got] == [1, 1, 1, 1, 2, 1]
    assert all(abs(g[0].u_px - 700) < 2 and abs(g[0].v_px - 500) < 2 for g in got)
    assert_same(got[4], list(full))
    assert task.window is not None and task.window.reasons == {"mission": 1, "window": 5, "periodic": 1}


async def test_live_loop_publishes_the_window_first_and_the_rest_after(
    perception: tuple[Bus, PerceptionTask],
) -> None:
    bus, task = perception
    img = _two_holes()
    bus.topic("mission_status", MissionStatus).publish(_mission("approach"))
    bus.topic("target_estimate", TrackEstimate).publish(_estimate_at(700.0, 500.0, 1.0, 1.0))
    sub = bus.topic("detections", Detections).subscribe()
    runner = asyncio.create_task(task.run())
    try:
        bus.topic("camera", CameraFrame).publish(CameraFrame(1.0, 1, img))
        async with asyncio.timeout(20):
            first = await sub.next()
            second = await sub.next()
    finally:
        runner.cancel()
    assert first.frame_id == second.frame_id == 1
    assert [(round(d.u_px), round(d.v_px)) for d in first.items] == [(700, 500)]
    assert [(round(d.u_px), round(d.v_px)) for d in second.items] == [(200, 900)]
    assert task.rest_batches == 1
