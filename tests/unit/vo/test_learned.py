"""Learned odometry: ONNX export parity with torch, preprocessing contract, shipped model on rendered motion."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from flightd.vo.learned import (
    MODEL_AUG_PATH,
    MODEL_NOAUG_PATH,
    SIDECAR_FORMAT,
    LearnedOdometry,
    PreprocessSpec,
    preprocess_frame,
    preprocess_pair,
)

SPEC = PreprocessSpec()
# shipped-model bounds (test_shipped_model_predicts_rendered_motion): mean per-pair errors
ROT_ERR_MEAN_MAX_DEG = 1.0
T_ERR_MEAN_MAX_M = 0.03
ROT_VS_NO_MOTION_MAX = 0.6
T_VS_NO_MOTION_MAX = 0.85


def _frame_arrays(h: int = 96, w: int = 128, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(500, 4000, (h, w)).astype(np.uint16)
    return color, depth


# ---------------------------------------------------------------- ONNX parity (needs torch)


def test_onnx_export_matches_torch_over_two_steps_with_carried_state(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    import onnxruntime as ort

    from tools.vo_net import VoNet, VoNetConfig, export_onnx

    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = VoNetConfig(widths=(8, 16, 32), heads=2, embed=32, hidden=16)
    model = VoNet(cfg).eval()
    # non-trivial BN statistics and mixing weights, so the parity check covers them
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        model.acmix.alpha.fill_(0.7)
        model.acmix.beta.fill_(1.3)
        model.head.weight.normal_(0.0, 0.1)
    path = tmp_path / "net.onnx"
    export_onnx(model, str(path))

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    h_t, c_t = model.init_state(1)
    h_o, c_o = h_t.numpy(), c_t.numpy()
    for step in range(2):
        x = rng.normal(0.0, 1.0, (1, 8, cfg.height_px, cfg.width_px)).astype(np.float32)
        with torch.no_grad():
            ref = model(torch.from_numpy(x), h_t, c_t)
        out = sess.run(None, {"x": x, "h_in": h_o, "c_in": c_o})
        for name, a, b in zip(("t_m", "q_wxyz", "h_out", "c_out"), out, ref, strict=True):
            np.testing.assert_allclose(a, b.numpy(), atol=1e-4, rtol=0, err_msg=f"{name} step {step}")
        assert abs(float(np.linalg.norm(out[1])) - 1.0) < 1e-5
        h_t, c_t = ref[2], ref[3]
        h_o, c_o = out[2], out[3]
    assert np.abs(h_o).max() > 1e-3  # the state really is carried (not all zeros)


# ---------------------------------------------------------------- preprocessing


def test_preprocess_encodes_rgb_and_inverse_depth() -> None:
    color, depth = _frame_arrays()
    depth[0, 0] = 0
    depth[0, 1] = 65535
    out = preprocess_frame(color, depth, SPEC)
    assert out.shape == (4, 96, 128) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, 5, 7], (color[5, 7, 0] / 255 - 0.5) / 0.25, atol=1e-6)
    np.testing.assert_allclose(out[3, 5, 7], SPEC.depth_ref_m / (depth[5, 7] * 1e-3), rtol=1e-5)
    assert out[3, 0, 0] == 0.0 and out[3, 0, 1] == 0.0


def test_preprocess_float_depth_nan_is_invalid_and_resize_ignores_invalid() -> None:
    color = np.full((192, 256, 3), 128, np.uint8)
    depth = np.full((192, 256), 2000.0, np.float32)
    depth[:, :128] = np.nan  # left half NaN
    depth[::2, 128:] = 0.0  # every other row of the right half invalid
    out = preprocess_frame(color, depth, SPEC)
    assert np.isfinite(out).all()
    assert (out[3, :, :64] == 0).all()
    # invalid pixels do not drag the area average towards 0
    np.testing.assert_allclose(out[3, :, 64:], 1.0, rtol=1e-5)


@pytest.mark.parametrize(
    ("color_shape", "depth_shape", "color_dtype", "match"),
    [
        ((96, 128), (96, 128), np.uint8, "H x W x 3"),
        ((96, 128, 4), (96, 128), np.uint8, "H x W x 3"),
        ((96, 128, 3), (96, 128), np.float32, "uint8"),
        ((96, 128, 3), (96, 128, 1), np.uint8, "depth_mm must be H x W"),
        ((96, 128, 3), (48, 64), np.uint8, "differs"),
        ((96, 96, 3), (96, 96), np.uint8, "aspect"),
        ((12, 16, 3), (12, 16), np.uint8, "too small"),
    ],
)
def test_preprocess_rejects_bad_shapes(
    color_shape: tuple[int, ...], depth_shape: tuple[int, ...], color_dtype: type, match: str
) -> None:
    color = np.zeros(color_shape, color_dtype)
    depth = np.zeros(depth_shape, np.uint16)
    with pytest.raises(ValueError, match=match):
        preprocess_frame(color, depth, SPEC)


def test_preprocess_pair_rejects_mismatched_frames() -> None:
    a = np.zeros((4, 96, 128), np.float32)
    assert preprocess_pair(a, a).shape == (1, 8, 96, 128)
    with pytest.raises(ValueError, match="4 x H x W"):
        preprocess_pair(a, np.zeros((4, 48, 64), np.float32))


def test_missing_or_foreign_sidecar_is_a_clear_error(tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"")
    with pytest.raises(ValueError, match="sidecar not found"):
        LearnedOdometry(model)
    (tmp_path / "m.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match=SIDECAR_FORMAT):
        LearnedOdometry(model)
    with pytest.raises(ValueError, match="not found"):
        LearnedOdometry(tmp_path / "absent.onnx")


def test_shipped_model_path_is_in_the_package() -> None:
    assert MODEL_AUG_PATH.parent.name == "models"


# ---------------------------------------------------------------- shipped models on rendered motion


def _rendered_sequences(n: int = 16, seeds: tuple[int, ...] = (7, 8, 9)) -> tuple[list[list], object]:
    from flightd.vo import synth
    from flightd.vo.dataset import SEVEN_SCENES

    intr = SEVEN_SCENES.scaled(0.5)  # 320 x 240, as the training renders
    scene = synth.RoomScene(4242)  # a room seed that neither training (1000+) nor validation (9000+) uses
    seqs = []
    for seed in seeds:
        poses = synth.random_trajectory(np.random.default_rng(seed), n, 30.0, scene=scene)
        seqs.append(list(synth.render_sequence(scene, poses, intr)))
    return seqs, intr


@pytest.fixture(scope="module")
def rendered() -> tuple[list[list], object]:
    return _rendered_sequences()


@pytest.mark.parametrize(
    ("path", "name"), [(MODEL_AUG_PATH, "learned"), (MODEL_NOAUG_PATH, "learned_no_aug")]
)
def test_shipped_model_predicts_rendered_motion(
    path: Path, name: str, rendered: tuple[list[list], object]
) -> None:
    from flightd.vo.estimator import RelativePoseEstimator
    from flightd.vo.poses import relative_pose, rotation_angle_rad

    seqs, intr = rendered
    odo = LearnedOdometry(path)
    assert isinstance(odo, RelativePoseEstimator) and odo.name == name
    rot_err, t_err, rot_true, t_true = [], [], [], []
    for frames in seqs:
        odo.reset()
        for a, b in itertools.pairwise(frames):
            rp = odo.estimate(a, b, intr)
            assert rp.ok and rp.inliers == 0
            assert rp.covariance_6x6 is not None and rp.covariance_6x6.shape == (6, 6)
            T_true = relative_pose(a.T_world_cam, b.T_world_cam)
            rot_err.append(np.degrees(rotation_angle_rad(np.linalg.inv(T_true) @ rp.T_prev_curr)))
            t_err.append(float(np.linalg.norm(rp.T_prev_curr[:3, 3] - T_true[:3, 3])))
            rot_true.append(np.degrees(rotation_angle_rad(T_true)))  # error of predicting "no motion"
            t_true.append(float(np.linalg.norm(T_true[:3, 3])))
    # Absolute bounds ~2x what the shipped models give here, and relative ones against predicting
    # "no motion" (an untrained or broken model lands at ~1x): the models are weak (see the sidecar's
    # "val"), so the relative bounds are what makes this test able to fail.
    assert np.mean(rot_err) < ROT_ERR_MEAN_MAX_DEG, (np.mean(rot_err), np.mean(rot_true))
    assert np.mean(t_err) < T_ERR_MEAN_MAX_M, (np.mean(t_err), np.mean(t_true))
    assert np.mean(rot_err) < ROT_VS_NO_MOTION_MAX * np.mean(rot_true), (np.mean(rot_err), np.mean(rot_true))
    assert np.mean(t_err) < T_VS_NO_MOTION_MAX * np.mean(t_true), (np.mean(t_err), np.mean(t_true))


def test_reset_zeroes_the_lstm_state(rendered: tuple[list[list], object]) -> None:
    (frames, *_), intr = rendered
    odo = LearnedOdometry(MODEL_AUG_PATH)
    h, c = odo.state
    assert not h.any() and not c.any()
    first = odo.estimate(frames[0], frames[1], intr)
    odo.estimate(frames[1], frames[2], intr)
    h, c = odo.state
    assert np.abs(h).max() > 0 and np.abs(c).max() > 0
    odo.reset()
    h, c = odo.state
    assert not h.any() and not c.any()
    again = odo.estimate(frames[0], frames[1], intr)  # same state, same input -> same output
    np.testing.assert_allclose(again.T_prev_curr, first.T_prev_curr, atol=1e-6)


def test_blank_depth_gives_not_ok_and_bad_frame_raises(rendered: tuple[list[list], object]) -> None:
    from flightd.vo.dataset import RgbdFrame

    (frames, *_), intr = rendered
    odo = LearnedOdometry(MODEL_AUG_PATH)
    a = frames[0]
    blank = RgbdFrame(1, a.color, np.full_like(a.depth_mm, 65535), a.T_world_cam)
    rp = odo.estimate(a, blank, intr)
    assert not rp.ok and "valid depth" in rp.reason
    np.testing.assert_array_equal(rp.T_prev_curr, np.eye(4))
    square = RgbdFrame(2, np.zeros((240, 240, 3), np.uint8), np.zeros((240, 240), np.uint16), a.T_world_cam)
    with pytest.raises(ValueError, match="aspect"):
        odo.estimate(a, square, intr)
