"""Simulated scene: hole truth vs rendering through the lens, ToF geometry and NaN rules, motion blur,
exposure, seeds, config validation, and the coarse-node approximation the renderer relies on."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

from flightd.perception.camera import KannalaBrandtCamera
from flightd.schema import ConfigError, load
from flightd.sim import render
from flightd.sim.scene import DISTRACTOR_KINDS, FrameTruth, Scene, SceneConfig

# A small wall keeps set-up fast; noise off where a test looks at geometry.
SMALL_WALL: dict[str, Any] = {"texture_size_m": [3.0, 2.4], "texel_m": 0.003}
QUIET_CAMERA: dict[str, Any] = {"read_noise": 0.0, "full_well_e": 1e7}
STILL_LIGHT: dict[str, Any] = {"drift_amplitude": 0.0, "flicker_amplitude": 0.0}
NO_DISTRACTORS: dict[str, Any] = {k: {"density_per_m2": 0.0} for k in DISTRACTOR_KINDS}
HALF_CAMERA = KannalaBrandtCamera.thesis().scaled(0.5)


def make_config(**sections: Any) -> SceneConfig:
    """SceneConfig through the schema loader (as a scenario file would give it), small wall by default."""
    data: dict[str, Any] = {"wall": dict(SMALL_WALL)}
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return load(SceneConfig, data, source="test")


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)


def dark_centroid(g: np.ndarray, uv: tuple[float, float], radius_px: float) -> tuple[float, float]:
    """Centroid of the dark blob nearest to uv: threshold halfway between the window's darkest and face level."""
    u0, v0 = round(uv[0]), round(uv[1])
    r = max(4, math.ceil(radius_px))
    win = g[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
    level = 0.5 * (win.min() + np.percentile(win, 90))
    n, labels = cv2.connectedComponents((win < level).astype(np.uint8))
    assert n > 1, "no dark blob near the truth"
    darkest = np.unravel_index(np.argmin(win), win.shape)
    ys, xs = np.nonzero(labels == labels[darkest])
    return u0 - r + float(xs.mean()), v0 - r + float(ys.mean())


@pytest.fixture(scope="module")
def quiet_scene() -> Scene:
    """Full thesis camera, no sensor noise, no distractors, steady light."""
    cfg = make_config(camera=QUIET_CAMERA, lighting=STILL_LIGHT, distractors=NO_DISTRACTORS)
    return Scene(cfg, seed=3)


@pytest.fixture(scope="module")
def default_small() -> Scene:
    """Default knobs (noise, distractors) on a small wall, half-resolution thesis lens."""
    return Scene(make_config(), seed=11, camera=HALF_CAMERA)


# --- RGB geometry ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "view",
    [
        {"distance_m": 1.0},
        {"distance_m": 1.0, "offset_m": (0.5, 0.33)},  # near the upper-left corner: lens distortion matters
        {"distance_m": 1.5, "azimuth_deg": 40.0},
        {"distance_m": 2.0, "roll_deg": 30.0, "elevation_deg": 10.0, "offset_m": (-0.4, 0.2)},
    ],
)
def test_hole_is_rendered_where_the_lens_projects_it(quiet_scene: Scene, view: dict[str, Any]) -> None:
    # Given a camera looking at the target from some pose
    T = quiet_scene.view_of_target(**view)
    # When a frame is rendered
    image, truth = quiet_scene.render_rgb(T)
    t = truth.targets[0]
    assert t.visible
    g = grey(image)
    # Then the pixel at the projected hole centre is dark, and the dark blob there is centred on it
    face = np.percentile(
        g[round(t.uv_px[1]) - 30 : round(t.uv_px[1]) + 30, round(t.uv_px[0]) - 30 : round(t.uv_px[0]) + 30],
        90,
    )
    assert g[round(t.uv_px[1]), round(t.uv_px[0])] < 0.6 * face
    cu, cv = dark_centroid(g, t.uv_px, 1.2 * t.hole_diameter_px)
    assert math.hypot(cu - t.uv_px[0], cv - t.uv_px[1]) < 0.5


def test_corner_view_would_fail_without_the_lens_distortion(quiet_scene: Scene) -> None:
    # The corner case above only checks the lens if a pinhole projection lands elsewhere.
    cam = quiet_scene.camera
    T = quiet_scene.view_of_target(1.0, offset_m=(0.5, 0.33))
    p_world = quiet_scene.hole_positions_world()[0]
    p_cam = T[:3, :3].T @ (p_world - T[:3, 3])
    pinhole = np.array([cam.fx * p_cam[0] / p_cam[2] + cam.cx, cam.fy * p_cam[1] / p_cam[2] + cam.cy])
    _, truth = quiet_scene.render_rgb(T)
    assert np.linalg.norm(pinhole - np.array(truth.targets[0].uv_px)) > 5.0


def test_hole_diameter_in_truth_shrinks_with_distance(quiet_scene: Scene) -> None:
    sizes = [
        quiet_scene.render_rgb(quiet_scene.view_of_target(d))[1].targets[0].hole_diameter_px
        for d in (1.0, 2.0, 3.0)
    ]
    # 8 mm at f = 1210 px: ~9.7 px at 1 m, proportional to 1 / distance
    assert sizes[0] == pytest.approx(0.008 * 1210.19 / 1.0, rel=0.01)
    assert sizes[1] == pytest.approx(sizes[0] / 2.0, rel=0.01)
    assert sizes[2] == pytest.approx(sizes[0] / 3.0, rel=0.01)


def test_target_behind_camera_or_wall_is_not_visible(quiet_scene: Scene) -> None:
    # Given a camera turned away from the wall, and one behind the wall looking at it from the back
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])  # 180 deg about the camera's y axis
    away = quiet_scene.view_of_target(1.0) @ turn
    behind = quiet_scene.view_of_target(-1.0) @ turn  # 1 m behind the wall, facing its back
    for T in (away, behind):
        image, truth = quiet_scene.render_rgb(T)
        assert not truth.targets[0].visible
        assert image.shape == (1080, 1440, 3)
    # and a grazing view of the wall from its side is in the image but not "visible"
    assert not quiet_scene.render_rgb(quiet_scene.view_of_target(1.0, azimuth_deg=89.0))[1].targets[0].visible


def test_distractor_truth_points_at_dark_look_alikes() -> None:
    # Given many big dark dots and plug remnants (distinct from the board)
    dense = {
        "dark_dots": {"density_per_m2": 30.0, "diameter_m": [0.008, 0.012], "albedo": [0.05, 0.15]},
        "plug_remnants": {"density_per_m2": 10.0, "diameter_m": [0.01, 0.014], "albedo": [0.15, 0.25]},
        "markers": {"density_per_m2": 0.0},
        "screw_holes": {"density_per_m2": 0.0},
    }
    scene = Scene(
        make_config(camera=QUIET_CAMERA, distractors=dense, lighting=STILL_LIGHT), seed=5, camera=HALF_CAMERA
    )
    image, truth = scene.render_rgb(scene.view_of_target(0.8))
    g = grey(image)
    assert len(truth.distractor_index) >= 10
    checked = 0
    for (u, v), dia in zip(truth.distractor_uv_px, truth.distractor_diameter_px, strict=True):
        r = math.ceil(dia)
        if not (2 * r <= u < g.shape[1] - 2 * r and 2 * r <= v < g.shape[0] - 2 * r):
            continue
        ring = g[round(v) - 2 * r : round(v) + 2 * r + 1, round(u) - 2 * r : round(u) + 2 * r + 1]
        # Then the pixel at each truth position is much darker than its surroundings
        assert g[round(v), round(u)] < 0.75 * np.percentile(ring, 90)
        checked += 1
    assert checked >= 5


def test_masked_target_hides_the_block_outline_but_not_the_hole() -> None:
    # Given the same target plain and masked by a paper cut-out (thesis Table 4.2)
    plain = make_config(camera=QUIET_CAMERA, lighting=STILL_LIGHT, distractors=NO_DISTRACTORS)
    masked = make_config(
        camera=QUIET_CAMERA, lighting=STILL_LIGHT, distractors=NO_DISTRACTORS, targets=[{"masked": True}]
    )
    scenes = [Scene(c, seed=2, camera=HALF_CAMERA) for c in (plain, masked)]
    frames = [s.render_rgb(s.view_of_target(0.7))[0] for s in scenes]
    truth = scenes[1].render_rgb(scenes[1].view_of_target(0.7))[1].targets[0]
    g_plain, g_masked = grey(frames[0]), grey(frames[1])
    u, v = round(truth.uv_px[0]), round(truth.uv_px[1])
    # The block's shadow edge below it is dark in the plain frame; the paper covers it in the masked one
    half_block_px = 0.015 * HALF_CAMERA.fx / 0.7
    row = v + round(half_block_px) + 2
    assert g_masked[row, u - 3 : u + 4].mean() - g_plain[row, u - 3 : u + 4].mean() > 20.0
    # and the hole is as dark in both
    assert g_masked[v, u] == pytest.approx(g_plain[v, u], abs=12)
    assert g_masked[v, u] < 0.5 * g_masked[row, u]


def test_hole_rim_darkens_a_ring_round_the_hole() -> None:
    base = {"camera": QUIET_CAMERA, "lighting": STILL_LIGHT, "distractors": NO_DISTRACTORS}
    frames = []
    for rim_m in (0.0, 0.002):
        scene = Scene(
            make_config(**base, targets=[{"rim_width_m": rim_m, "rim_albedo": 0.3}]),
            seed=2,
            camera=HALF_CAMERA,
        )
        image, truth = scene.render_rgb(scene.view_of_target(0.6))
        frames.append(grey(image))
    u, v = (round(c) for c in truth.targets[0].uv_px)
    ring_px = round((0.004 + 0.001) * HALF_CAMERA.fx / 0.6)  # 1 mm outside the hole edge
    plain, rimmed = frames[0][v, u + ring_px], frames[1][v, u + ring_px]
    assert rimmed < plain - 40
    assert frames[1][v, u + 3 * ring_px] == pytest.approx(
        frames[0][v, u + 3 * ring_px], abs=2
    )  # face unchanged


def test_graded_hole_wall_brightens_an_oblique_view_but_not_the_bottom() -> None:
    base = {"camera": QUIET_CAMERA, "lighting": STILL_LIGHT, "distractors": NO_DISTRACTORS}
    scenes = [
        Scene(
            make_config(**base, targets=[{"hole_wall_opening_albedo": op, "hole_wall_albedo": 0.12}]),
            seed=2,
            camera=HALF_CAMERA,
        )
        for op in (0.0, 0.8)
    ]
    # head-on the bottom fills the opening's centre: unchanged by the wall's grading
    head_on = [grey(s.render_rgb(s.view_of_target(0.5))[0]) for s in scenes]
    t0 = scenes[0].render_rgb(scenes[0].view_of_target(0.5))[1].targets[0]
    u, v = (round(c) for c in t0.uv_px)
    assert head_on[1][v, u] == pytest.approx(head_on[0][v, u], abs=3)
    # at 35 deg most of the opening shows side wall: brighter near the opening, a dark crescent left
    oblique, face = [], []
    for s in scenes:
        image, truth = s.render_rgb(s.view_of_target(0.5, azimuth_deg=35.0))
        t = truth.targets[0]
        g = grey(image)
        u, v = (round(c) for c in t.uv_px)
        r = max(2, round(0.35 * t.hole_diameter_px))
        oblique.append(g[v - r : v + r + 1, u - r : u + r + 1])
        face.append(g[v, u + round(1.5 * t.hole_diameter_px)])
    assert oblique[1].mean() > oblique[0].mean() + 15
    assert oblique[1].min() < 0.7 * face[1]


def test_two_targets_each_get_truth_and_a_dark_hole() -> None:
    targets = [{"position_m": [-0.15, 0.0]}, {"position_m": [0.2, 0.05], "rotation_deg": 30.0}]
    scene = Scene(
        make_config(camera=QUIET_CAMERA, distractors=NO_DISTRACTORS, targets=targets),
        seed=1,
        camera=HALF_CAMERA,
    )
    image, truth = scene.render_rgb(scene.view_of_target(1.0))
    g = grey(image)
    assert [t.index for t in truth.targets] == [0, 1]
    for t in truth.targets:
        assert t.visible
        cu, cv = dark_centroid(g, t.uv_px, 1.2 * t.hole_diameter_px)
        assert math.hypot(cu - t.uv_px[0], cv - t.uv_px[1]) < 0.5


def test_fast_path_renders_full_size_frames_with_the_hole_in_place() -> None:
    cfg = make_config(camera={**QUIET_CAMERA, "render_scale": 0.5}, distractors=NO_DISTRACTORS)
    scene = Scene(cfg, seed=1)
    image, truth = scene.render_rgb(scene.view_of_target(1.0, offset_m=(0.2, -0.1)))
    assert image.shape == (1080, 1440, 3)
    t = truth.targets[0]
    cu, cv = dark_centroid(grey(image), t.uv_px, 1.2 * t.hole_diameter_px)
    assert math.hypot(cu - t.uv_px[0], cv - t.uv_px[1]) < 0.8


# --- motion blur, exposure, seeds -----------------------------------------------------------------


def test_motion_blur_grows_with_velocity(quiet_scene: Scene) -> None:
    # Given the camera at 1 m moving sideways (east, i.e. along the image x axis) at increasing speed
    T = quiet_scene.view_of_target(1.0)
    energies, contrasts, streaks = [], [], []
    for v_mps in (0.0, 0.3, 1.0):
        image, truth = quiet_scene.render_rgb(T, v_cam_world_mps=(0.0, v_mps, 0.0), exposure_s=0.008)
        t = truth.targets[0]
        g = grey(image)
        u, v = round(t.uv_px[0]), round(t.uv_px[1])
        win = g[v - 12 : v + 13, u - 20 : u + 21]
        energies.append(float(np.sum(np.diff(win, axis=1) ** 2)))
        contrasts.append(float(np.percentile(win, 90) - win.min()))
        streaks.append(t.streak_px)
    # Then the horizontal gradient energy and the hole's contrast fall, and the truth streak is v T f / d
    assert energies[0] > 1.3 * energies[1] > 1.3 * energies[2]
    assert contrasts[0] >= contrasts[1] > contrasts[2]
    assert streaks[0] == 0.0
    assert streaks[2] == pytest.approx(1.0 * 0.008 * 1210.19 / 1.0, rel=0.02)


def contrast(g: np.ndarray, uv: tuple[float, float] | np.ndarray, r: int) -> float:
    u, v = round(float(uv[0])), round(float(uv[1]))
    win = g[v - r : v + r + 1, u - r : u + r + 1]
    return float(np.percentile(win, 90) - win.min())


def test_rotation_about_the_optical_axis_blurs_the_edges_not_the_centre() -> None:
    # Given dark dots all over the view and a spin about the optical axis (thesis ROTATED scenario)
    dots = {
        **NO_DISTRACTORS,
        "dark_dots": {"density_per_m2": 40.0, "diameter_m": [0.008, 0.012], "albedo": [0.05, 0.1]},
    }
    scene = Scene(
        make_config(camera=QUIET_CAMERA, lighting=STILL_LIGHT, distractors=dots), seed=5, camera=HALF_CAMERA
    )
    T = scene.view_of_target(1.0)
    still, truth = scene.render_rgb(T)
    spun, truth_spun = scene.render_rgb(T, w_cam_radps=(0.0, 0.0, 3.0))
    g0, g1 = grey(still), grey(spun)
    cam = scene.camera
    # Then the hole at the centre keeps its contrast and has no streak,
    hole = truth.targets[0].uv_px
    assert contrast(g1, hole, 8) == pytest.approx(contrast(g0, hole, 8), rel=0.1)
    assert truth_spun.targets[0].streak_px < 0.2
    # while dots far from the centre (streak 3 rad/s x 8 ms x radius > dot size) lose much of theirs
    ratios = []
    for uv in truth.distractor_uv_px:
        radius_px = math.hypot(uv[0] - cam.cx, uv[1] - cam.cy)
        if radius_px > 250 and 12 <= uv[0] < cam.width - 12 and 12 <= uv[1] < cam.height - 12:
            ratios.append(contrast(g1, uv, 10) / contrast(g0, uv, 10))
    assert len(ratios) >= 5
    assert float(np.median(ratios)) < 0.7


@pytest.mark.parametrize(("streak", "spread_px2"), [((6.0, 0.0), 36.0 / 12.0 + 1.0 / 6.0), ((0.0, 0.0), 0.0)])
def test_uniform_motion_blur_kernel_is_a_centred_box(streak: tuple[float, float], spread_px2: float) -> None:
    # A point blurred by a box of length L gains variance L^2 / 12 along it (+ 1/6 px^2 from bilinear
    # splatting of the samples between pixels), and keeps its centre.
    img = np.zeros((64, 64), dtype=np.float32)
    img[32, 32] = 1.0
    nodes = render.coarse_node_uv(64, 64, 8)
    out = render.motion_blur(img, np.broadcast_to(np.array(streak), nodes.shape).copy(), nodes, 8)
    xs = np.arange(64)
    px = out.sum(axis=0)
    mean = float((px * xs).sum() / px.sum())
    var = float((px * (xs - mean) ** 2).sum() / px.sum())
    assert out.sum() == pytest.approx(1.0, rel=1e-4)
    assert mean == pytest.approx(32.0, abs=0.05)
    assert var == pytest.approx(spread_px2, abs=0.08)


def test_non_uniform_motion_blur_spreads_each_point_along_its_own_streak() -> None:
    # Given points at the centre and at the edge of a rotation-like streak field
    size, step = 128, 8
    nodes = render.coarse_node_uv(size, size, step)
    rel = nodes - 63.5
    streak = 0.12 * np.stack([-rel[..., 1], rel[..., 0]], axis=-1)  # tangential, 0 at the centre
    img = np.zeros((size, size), dtype=np.float32)
    img[63, 63] = img[63, 113] = 1.0  # centre, and 49.5 px right of it: streak ~ (0, 6) px
    out = render.motion_blur(img, streak, nodes, step)
    # Then the centre stays a point and the edge point becomes a vertical line of ~6 px
    assert out[60:67, 60:67].sum() == pytest.approx(1.0, abs=0.05)
    assert out[63, 63] > 0.5
    edge = out[50:77, 108:119]
    ys = np.arange(50, 77)
    py = edge.sum(axis=1)
    mean = float((py * ys).sum() / py.sum())
    var = float((py * (ys - mean) ** 2).sum() / py.sum())
    assert edge.sum() == pytest.approx(1.0, abs=0.05)
    assert mean == pytest.approx(63.0, abs=0.3)
    assert var == pytest.approx((0.12 * 49.5) ** 2 / 12.0, rel=0.35)


def test_exposure_scales_brightness_through_the_tone_curve() -> None:
    scene = Scene(
        make_config(camera=QUIET_CAMERA, lighting={**STILL_LIGHT, "specular_level": 0.0}),
        seed=4,
        camera=HALF_CAMERA,
    )
    T = scene.view_of_target(1.0)
    patch = (slice(40, 120), slice(40, 120))  # board, away from the target
    means = [grey(scene.render_rgb(T, exposure_s=e)[0])[patch].mean() for e in (0.002, 0.004, 0.008)]
    assert means[0] < means[1] < means[2] < 250
    # display ~ exposure^(1 / gamma): doubling the exposure brightens by 2^(1/2.2)
    assert means[2] / means[1] == pytest.approx(2 ** (1 / 2.2), rel=0.05)
    assert means[1] / means[0] == pytest.approx(2 ** (1 / 2.2), rel=0.05)


def test_same_seed_gives_identical_frames_in_any_order() -> None:
    cfg = make_config()
    a, b = Scene(cfg, seed=9, camera=HALF_CAMERA), Scene(cfg, seed=9, camera=HALF_CAMERA)
    T = a.view_of_target(2.0, azimuth_deg=10.0)
    args: dict[str, Any] = {"v_cam_world_mps": (0.1, 0.2, 0.0), "w_cam_radps": (0.0, 0.1, 0.5)}
    a1 = a.render_rgb(T, t_s=1.0, **args)[0]
    a2 = a.render_rgb(T, t_s=2.0, **args)[0]
    b2 = b.render_rgb(T, t_s=2.0, **args)[0]
    b1 = b.render_rgb(T, t_s=1.0, **args)[0]
    assert np.array_equal(a1, b1)
    assert np.array_equal(a2, b2)
    assert np.array_equal(a.render_tof(T, t_s=1.0), b.render_tof(T, t_s=1.0), equal_nan=True)
    assert np.array_equal(a.distractors.xy_m, b.distractors.xy_m)


def test_different_seed_or_time_gives_different_noise() -> None:
    cfg = make_config(lighting=STILL_LIGHT)
    a, b = Scene(cfg, seed=1, camera=HALF_CAMERA), Scene(cfg, seed=2, camera=HALF_CAMERA)
    T = a.view_of_target(1.0)
    assert not np.array_equal(a.render_rgb(T)[0], b.render_rgb(T)[0])
    # Same scene, two instants, light steady: the frames differ by sensor noise only, of the expected size
    f1, f2 = grey(a.render_rgb(T, t_s=0.0)[0]), grey(a.render_rgb(T, t_s=0.5)[0])
    diff = (f1 - f2)[40:200, 40:200]
    assert abs(diff.mean()) < 0.3
    # at signal ~0.6 of full scale: shot std sqrt(0.6 / 6000) = 0.010, read 0.003 -> ~1.5 DN after the
    # tone curve's slope there, so the difference of two frames has std ~2 DN
    assert 1.0 < diff.std() < 4.0
    quiet = Scene(make_config(camera=QUIET_CAMERA, lighting=STILL_LIGHT), seed=1, camera=HALF_CAMERA)
    q1, q2 = (quiet.render_rgb(T, t_s=t)[0].astype(int) for t in (0.0, 0.5))
    assert np.abs(q1 - q2).max() <= 1 and np.abs(q1 - q2).mean() < 0.05  # residual shot noise at 1e7 e-


def test_brightness_drift_and_flicker_change_frames_over_time() -> None:
    scene = Scene(
        make_config(camera=QUIET_CAMERA, lighting={"drift_amplitude": 0.2, "drift_period_s": 4.0}),
        seed=1,
        camera=HALF_CAMERA,
    )
    T = scene.view_of_target(1.0)
    means = [grey(scene.render_rgb(T, t_s=t)[0])[40:120, 40:120].mean() for t in (0.0, 1.0, 2.0, 3.0)]
    assert max(means) - min(means) > 10.0


def test_exposure_averages_the_lamp_flicker(default_small: Scene) -> None:
    # 3 % flicker at 100 Hz: a 5 ms exposure keeps sinc(0.5) = 64 % of it, a 10 ms one (sinc(1) = 0) none
    times = np.linspace(0.0, 0.01, 9)
    short = [default_small.brightness_gain(float(t), 0.005) for t in times]
    long = [default_small.brightness_gain(float(t), 0.01) for t in times]
    assert max(short) - min(short) > 0.03
    assert max(long) - min(long) < 1e-3


# --- ToF ------------------------------------------------------------------------------------------


def wall_range_m(scene: Scene, T_world_tof: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic range and incidence angle (deg) of every ToF pixel's ray on the wall plane."""
    tc = scene.tof_camera
    u, v = np.meshgrid(np.arange(tc.width), np.arange(tc.height))
    rays = np.stack([(u - tc.cx) / tc.fx, (v - tc.cy) / tc.fy, np.ones(u.shape)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    p0, n_out = scene.wall_plane_world()
    d_world = rays @ T_world_tof[:3, :3].T
    c = T_world_tof[:3, 3]
    denom = d_world @ n_out
    with np.errstate(divide="ignore"):
        rng = np.where(denom < 0, ((p0 - c) @ n_out) / denom, np.inf)
    incidence = np.degrees(np.arccos(np.clip(-denom, -1.0, 1.0)))
    return rng, incidence


def tof_scene(**tof: Any) -> Scene:
    return Scene(
        make_config(tof={"dropout_fraction": 0.0, **tof}, distractors=NO_DISTRACTORS),
        seed=6,
        camera=HALF_CAMERA,
    )


@pytest.mark.parametrize("azimuth_deg", [0.0, 35.0])
def test_tof_cloud_lies_on_the_wall_plane_within_the_noise(azimuth_deg: float) -> None:
    scene = tof_scene(noise_fraction=0.01)
    T = scene.view_of_target(1.5, azimuth_deg=azimuth_deg, offset_m=(-1.0, 0.0))  # target out of view
    points = scene.render_tof(T)
    assert points.shape == (480, 640, 3) and points.dtype == np.float32
    expected, _ = wall_range_m(scene, T)
    got = np.linalg.norm(points, axis=-1)
    ok = np.isfinite(got)
    assert ok.mean() > 0.95
    rel = got[ok] / expected[ok] - 1.0
    # noise proportional to distance: relative std 1 %, no bias
    assert rel.std() == pytest.approx(0.01, rel=0.05)
    assert abs(rel.mean()) < 3 * 0.01 / math.sqrt(ok.sum()) + 1e-4
    # points lie along their pixel rays (pinhole intrinsics recoverable, thesis A.3.2)
    tc = scene.tof_camera
    u = points[..., 0] / points[..., 2] * tc.fx + tc.cx
    assert np.nanmax(np.abs(u - np.arange(640)[None, :])) < 1e-3


def test_tof_sees_the_block_proud_of_the_wall_and_into_the_hole() -> None:
    scene = tof_scene(noise_fraction=0.0)
    T = scene.view_of_target(0.5)
    z = scene.render_tof(T)[..., 2]
    tc = scene.tof_camera
    wall_z = 0.5 + 0.01  # the view distance is to the hole opening, 1 cm proud of the wall
    u_c, v_c = round(tc.cx), round(tc.cy)
    face_px = round(0.01 * tc.fx / 0.5)  # 1 cm right of the hole centre: on the block face
    assert z[v_c, u_c] == pytest.approx(
        wall_z, abs=1e-6
    )  # hole bottom is the wall (hole as deep as the block)
    assert z[v_c, u_c + face_px] == pytest.approx(0.5, abs=1e-6)
    assert z[v_c, u_c + 4 * face_px] == pytest.approx(wall_z, abs=1e-6)


def test_tof_nan_when_too_close_or_too_far() -> None:
    scene = tof_scene(noise_fraction=0.0)
    # wall 9 cm in front (< min range 0.1 m) at the centre, farther at the image corners; target out of view
    for distance_m, near_centre_nan in ((0.08, True), (8.8, False)):
        T = scene.view_of_target(distance_m, offset_m=(-1.0, 0.0))
        nan = np.isnan(scene.render_tof(T)[..., 2])
        expected, _ = wall_range_m(scene, T)
        clear = (np.abs(expected - 0.1) > 1e-6) & (np.abs(expected - 10.0) > 1e-6)
        assert np.array_equal(nan[clear], ((expected < 0.1) | (expected > 10.0))[clear])
        assert nan[240, 320] == near_centre_nan
        assert 0.01 < nan.mean() < 0.99  # both sides of the limit are in the image


def test_tof_nan_at_grazing_incidence() -> None:
    scene = tof_scene(noise_fraction=0.0, max_incidence_deg=60.0)
    T = scene.view_of_target(1.0, azimuth_deg=50.0, offset_m=(-1.0, 0.0))
    nan = np.isnan(scene.render_tof(T)[..., 2])
    _, incidence = wall_range_m(scene, T)
    clear = np.abs(incidence - 60.0) > 0.05  # ignore the boundary itself
    assert nan[clear & (incidence > 60.0)].all()
    assert not nan[clear & (incidence < 60.0)].any()
    assert 0.1 < nan.mean() < 0.9


def test_tof_nan_on_reflective_markers() -> None:
    markers_only = {**NO_DISTRACTORS, "markers": {"density_per_m2": 3.0}}
    scene = Scene(
        make_config(distractors=markers_only, tof={"dropout_fraction": 0.0}), seed=8, camera=HALF_CAMERA
    )
    ds = scene.distractors
    i = int(np.argmin(np.hypot(*ds.xy_m.T)))  # the marker nearest the wall origin
    T = scene.view_of_target(
        0.6, offset_m=(float(ds.xy_m[i, 0]), float(ds.xy_m[i, 1]))
    )  # straight in front of it
    z = scene.render_tof(T)[..., 2]
    tc = scene.tof_camera
    # the camera's optical axis hits the wall at the marker (the view targets the hole 1 cm proud: tiny offset)
    r_px = ds.r_outer_m[i] * tc.fx / 0.61
    v, u = round(tc.cy), round(tc.cx)
    assert np.isnan(z[v, u])
    assert np.isfinite(z[v, u + math.ceil(2.0 * r_px) + 2])
    assert np.isnan(z).mean() < 0.05


@pytest.mark.parametrize("mode", ["nan", "points"])
def test_tof_rotor_arm_polygon(mode: str) -> None:
    arm = [[400.0, 480.0], [640.0, 280.0], [640.0, 480.0]]
    scene = tof_scene(noise_fraction=0.0, arm_polygon_px=arm, arm_mode=mode, arm_range_m=0.2)
    points = scene.render_tof(scene.view_of_target(1.0, offset_m=(-1.0, 0.0)))
    inside = np.zeros((480, 640), dtype=np.uint8)
    cv2.fillPoly(inside, [np.array(arm, dtype=np.int32)], 1)
    core = cv2.erode(inside, np.ones((3, 3), np.uint8)).astype(bool)  # away from the rasterised edge
    outside = ~cv2.dilate(inside, np.ones((3, 3), np.uint8)).astype(bool)
    rng = np.linalg.norm(points, axis=-1)
    if mode == "nan":
        assert np.isnan(rng[core]).all()
    else:
        assert np.allclose(rng[core], 0.2, atol=1e-5)
    assert np.isfinite(rng[outside]).all()


def test_tof_random_dropout_fraction() -> None:
    scene = tof_scene(dropout_fraction=0.1)
    nan = np.isnan(scene.render_tof(scene.view_of_target(1.0, offset_m=(-1.0, 0.0)))[..., 2])
    assert nan.mean() == pytest.approx(0.1, abs=0.005)


def test_tof_specular_cone_on_the_glossy_board() -> None:
    scene = tof_scene(noise_fraction=0.0, specular_cone_deg=5.0)
    T = scene.view_of_target(1.0, offset_m=(-1.0, 0.0))
    nan = np.isnan(scene.render_tof(T)[..., 2])
    _, incidence = wall_range_m(scene, T)
    assert nan[incidence < 4.9].all()
    assert not nan[incidence > 5.1].any()


# --- config and the renderer's approximations -----------------------------------------------------


def test_config_loads_nested_overrides_and_rejects_bad_values() -> None:
    cfg = make_config(
        distractors={"markers": {"density_per_m2": 2.5}}, tof={"arm_polygon_px": [[0, 0], [10, 0], [0, 10]]}
    )
    assert cfg.distractors.markers.density_per_m2 == 2.5
    assert cfg.distractors.markers.sphere  # other marker defaults kept
    assert cfg.tof.arm_polygon_px == ((0.0, 0.0), (10.0, 0.0), (0.0, 10.0))
    with pytest.raises(ConfigError, match=r"distractors\.dark_dots: diameter_m = .* min <= max"):
        make_config(distractors={"dark_dots": {"diameter_m": [0.01, 0.005]}})
    with pytest.raises(ConfigError, match=r"targets\[0\].*must lie inside the block"):
        make_config(targets=[{"hole_offset_m": [0.014, 0.0]}])
    with pytest.raises(ConfigError, match=r"camera.supersample = 20 is outside \[1, 8\]"):
        make_config(camera={"supersample": 20})
    with pytest.raises(ConfigError, match=r"tof.arm_mode"):
        make_config(tof={"arm_mode": "blur"})
    with pytest.raises(ValueError, match=r"4x4"):
        Scene(make_config(), camera=HALF_CAMERA).render_rgb(np.eye(3))


def test_coarse_nodes_interpolate_bilinear_fields_exactly() -> None:
    nodes = render.coarse_node_uv(100, 60, 8)
    field = 0.3 * nodes[..., 0] - 0.7 * nodes[..., 1] + 5.0
    full = render.upsample_nodes(field, 8, 100, 60)
    u, v = np.meshgrid(np.arange(100), np.arange(60))
    assert np.abs(full - (0.3 * u - 0.7 * v + 5.0)).max() < 1e-3


def test_interpolated_wall_coordinates_match_exact_ray_casting(quiet_scene: Scene) -> None:
    # The renderer samples the wall texture at bilinearly interpolated node coordinates; through the
    # fisheye lens and at an angle that must stay well under a pixel of error.
    cam = quiet_scene.camera
    T = quiet_scene.view_of_target(1.2, azimuth_deg=35.0, roll_deg=20.0)
    T_wall_cam = quiet_scene.T_wall_world @ T
    R, c = T_wall_cam[:3, :3], T_wall_cam[:3, 3]

    def wall_xy(rays: np.ndarray) -> np.ndarray:
        d = rays @ R.T
        t = -c[2] / d[..., 2]
        return c[:2] + t[..., None] * d[..., :2]

    nodes = render.coarse_node_uv(cam.width, cam.height, 8)
    node_xy = wall_xy(cam.unproject(nodes.reshape(-1, 2)).reshape(*nodes.shape[:2], 3))
    approx = render.upsample_nodes(node_xy, 8, cam.width, cam.height)
    exact = wall_xy(cam.ray_map())
    err_m = np.linalg.norm(approx - exact, axis=-1)
    footprint_m = np.linalg.norm(np.diff(exact, axis=1), axis=-1)  # one pixel step along u
    err_px = err_m[:, :-1] / footprint_m
    # ~0.01 px typically; the worst, at the most grazing corner, stays far below a pixel
    assert np.median(err_px) < 0.02
    assert np.percentile(err_px, 99) < 0.1
    assert err_px.max() < 0.25


def test_frame_truth_lists_only_distractors_in_the_image(default_small: Scene) -> None:
    image, truth = default_small.render_rgb(default_small.view_of_target(2.0))
    assert isinstance(truth, FrameTruth)
    cam = default_small.camera
    assert len(truth.distractor_index) > 0
    assert truth.distractor_uv_px.shape == (len(truth.distractor_index), 2)
    assert (truth.distractor_uv_px[:, 0] >= 0).all() and (truth.distractor_uv_px[:, 0] <= cam.width - 1).all()
    assert set(truth.distractor_kind) <= set(DISTRACTOR_KINDS)
    assert image.shape == (cam.height, cam.width, 3) and image.dtype == np.uint8
