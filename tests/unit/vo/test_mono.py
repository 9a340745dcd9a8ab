"""Monocular odometry networks: ACMix / SPP shapes, ONNX parity with torch, the shipped models."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from flightd.vo.dataset import SEVEN_SCENES, RgbdFrame
from flightd.vo.mono import MODEL_PATHS, MonoOdometry, MonoSpec, preprocess_rgb

from ..tool_loader import load_tool

SPEC = MonoSpec()


def _tool() -> ModuleType:
    pytest.importorskip("torch")
    return load_tool("train_vo_mono", "_vo_tool_train_vo_mono")


def test_preprocess_rgb_shape_and_normalisation() -> None:
    img = np.full((240, 320, 3), 255, np.uint8)
    x = preprocess_rgb(img, SPEC)
    assert x.shape == (3, SPEC.height_px, SPEC.width_px) and x.dtype == np.float32
    np.testing.assert_allclose(x, (1.0 - SPEC.rgb_mean) / SPEC.rgb_std)
    with pytest.raises(ValueError):
        preprocess_rgb(img[..., 0], SPEC)


def test_vbpet_has_acmix_and_4_2_1_pyramid_and_deepvo_has_neither() -> None:
    tool = _tool()
    import torch

    vb = tool.MonoNet("vbpet", SPEC)
    dv = tool.MonoNet("deepvo", SPEC)
    assert any(isinstance(m, tool.ACMix) for m in vb.modules())
    assert not any(isinstance(m, tool.ACMix | tool.SPP) for m in dv.modules())
    feat = torch.zeros(2, 64, SPEC.height_px // 8, SPEC.width_px // 8)
    assert tool.SPP((4, 2, 1))(feat).shape == (2, 64 * 21)
    # The attention branch sees the whole map: a change in one corner moves the opposite corner.
    torch.manual_seed(0)
    acmix = tool.ACMix(64, 9, 12).eval()
    a = torch.randn(1, 64, 9, 12)
    b = a.clone()
    b[..., 0, 0] += 5.0
    with torch.no_grad():
        d = (acmix(a) - acmix(b))[..., -1, -1].abs().max()
    assert float(d) > 1e-4


@pytest.mark.parametrize("arch", ["vbpet", "deepvo"])
def test_onnx_export_matches_torch_over_two_steps_with_carried_state(arch: str, tmp_path: Path) -> None:
    tool = _tool()
    import torch

    from flightd.vo.ukf import exp_so3

    torch.manual_seed(0)
    net = tool.MonoNet(arch, SPEC).eval()
    info = {"val": {"covariance_6x6_diag": [1e-4] * 3 + [1e-5] * 3}}
    tool.export(net, SPEC, tmp_path / "m.onnx", info)
    assert (tmp_path / "m.onnx").stat().st_size < 15_000_000
    est = MonoOdometry(tmp_path / "m.onnx", name=f"{arch}_mono")
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(3)]
    depth = np.zeros((240, 320), np.uint16)  # ignored: monocular
    frames = [RgbdFrame(i, im, depth, np.eye(4)) for i, im in enumerate(imgs)]
    intr = SEVEN_SCENES.scaled(0.5)
    got = [est.estimate(frames[0], frames[1], intr), est.estimate(frames[1], frames[2], intr)]
    assert all(r.ok for r in got)
    np.testing.assert_allclose(np.diag(got[0].covariance_6x6), info["val"]["covariance_6x6_diag"])
    exported = tool.Exported(net)
    h = torch.zeros(1, net.hidden)
    c = torch.zeros(1, net.hidden)
    enc = [torch.from_numpy(preprocess_rgb(im, SPEC)) for im in imgs]
    with torch.no_grad():
        for k in range(2):
            t, rv, h, c = exported(torch.cat([enc[k], enc[k + 1]])[None], h, c)
            want = np.eye(4)
            want[:3, :3] = exp_so3(rv[0].double().numpy())
            want[:3, 3] = t[0].double().numpy()
            np.testing.assert_allclose(got[k].T_prev_curr, want, atol=1e-5)
    est.reset()
    again = est.estimate(frames[0], frames[1], intr)
    np.testing.assert_allclose(again.T_prev_curr, got[0].T_prev_curr, atol=1e-6)


def test_training_tool_runs_and_writes_a_model(tmp_path: Path) -> None:
    tool = _tool()
    args = tool.parse_args(
        [
            "--arch",
            "deepvo",
            "--augment",
            "none",
            "--steps",
            "2",
            "--batch",
            "2",
            "--train-rooms",
            "1",
            "--val-rooms",
            "1",
            "--cache",
            str(tmp_path / "cache"),
            "--out",
            str(tmp_path / "d.onnx"),
        ]
    )
    res = tool.train(args)
    meta = json.loads((tmp_path / "d.json").read_text())
    assert meta["format"] == "flightd-vo-mono/1" and meta["train"]["augment"] == "none"
    assert res["val"]["pairs"] > 0 and res["train_samples"] == 15  # 121 frames, windows of 9, stride 8
    assert MonoOdometry(tmp_path / "d.onnx").name == "deepvo_mono"


@pytest.mark.parametrize("name", sorted(MODEL_PATHS))
def test_shipped_model_is_small_and_sees_rotation(name: str) -> None:
    path = MODEL_PATHS[name]
    if not path.is_file():
        pytest.skip(f"{path.name} not trained in this checkout")
    assert path.stat().st_size <= 15_000_000
    from flightd.vo.synth import RoomScene, T_world_cam_from_body

    est = MonoOdometry(path)
    scene = RoomScene(20_001, size_m=(8.0, 6.0, 3.0))
    intr = SEVEN_SCENES.scaled(0.5)
    yaw_rate = 0.4 / 15.0  # rad per frame at 15 fps
    frames = []
    for k in range(6):
        T = T_world_cam_from_body([4.0, 3.0, -1.5], 0.0, 0.0, 0.3 + k * yaw_rate)
        frames.append(RgbdFrame(k, scene.render(T, intr)[0], np.zeros((240, 320), np.uint16), T))
    yaws = []
    for k in range(1, 6):
        r = est.estimate(frames[k - 1], frames[k], intr)
        assert r.ok
        # camera y is down: a yaw to the right is a positive rotation about camera y
        from flightd.vo.ukf import log_so3

        yaws.append(log_so3(r.T_prev_curr[:3, :3])[1])
    assert np.mean(yaws) == pytest.approx(yaw_rate, rel=0.5)


def test_augmentation_sweep_reports_both_settings_with_spread(tmp_path: Path) -> None:
    tool = _tool()
    args = tool.parse_args(
        [
            "--sweep",
            "0,1",
            "--steps",
            "1",
            "--batch",
            "1",
            "--train-rooms",
            "1",
            "--val-rooms",
            "1",
            "--cache",
            str(tmp_path / "cache"),
        ]
    )
    res = tool.sweep(args)
    s = res["summary"]
    assert set(s) == {"none", "mbda+sliding"}
    assert s["mbda+sliding"]["train_samples"] > 3 * s["none"]["train_samples"]  # same frames, more samples
    for aug in s:
        g = s[aug]["gap_rot_err_deg"]
        assert len(g["per_seed"]) == 2 and g["std"] == pytest.approx(np.std(g["per_seed"]))
