"""ToF intrinsics fitted from a structured cloud itself (thesis A.3.2), core and CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightd.perception.depth import fit_pinhole_intrinsics, synthetic_wall_cloud

TOOL = Path(__file__).resolve().parents[3] / "tools" / "fit_tof_intrinsics.py"
TRUE = {"fx": 531.7, "fy": 522.4, "cx": 322.3, "cy": 236.8}


def cloud_of(n: list[float], d_m: float, rng: np.random.Generator, **kw: float) -> np.ndarray:
    """`synthetic_wall_cloud` seen through the TRUE intrinsics."""
    return synthetic_wall_cloud(
        n,
        d_m,
        rng=rng,
        fx=TRUE["fx"],
        fy=TRUE["fy"],
        cx=TRUE["cx"],
        cy=TRUE["cy"],
        **kw,  # type: ignore[arg-type]
    )


def noisy_cloud(seed: int) -> np.ndarray:
    # A tilted wall seen by a ToF with off-nominal intrinsics: 1 % range noise, 20 % NaN, then
    # 2 mm isotropic noise on every coordinate (so x/z itself is noisy) and a few wild points.
    rng = np.random.default_rng(seed)
    cloud = cloud_of([0.3, -0.2, -1.0], 1.4, rng, nan_fraction=0.2).astype(np.float64)
    cloud += rng.normal(0.0, 0.002, cloud.shape)
    wild = rng.random(cloud.shape[:2]) < 0.002
    cloud[wild, 0] += rng.uniform(-0.5, 0.5, wild.sum())
    return cloud


def test_fit_recovers_the_intrinsics_from_a_noisy_cloud() -> None:
    fit = fit_pinhole_intrinsics(noisy_cloud(0))
    assert (fit.width, fit.height) == (640, 480)
    assert fit.fx == pytest.approx(TRUE["fx"], rel=1e-3)
    assert fit.fy == pytest.approx(TRUE["fy"], rel=1e-3)
    assert fit.cx == pytest.approx(TRUE["cx"], abs=0.3)
    assert fit.cy == pytest.approx(TRUE["cy"], abs=0.3)
    assert 0.6 * 640 * 480 < fit.n_points < 0.8 * 640 * 480  # the NaN and the wild points are out
    assert fit.rms_px < 2.0


def test_fit_is_exact_without_noise() -> None:
    cloud = cloud_of([0.0, 0.0, -1.0], 2.0, np.random.default_rng(1), noise_rel=0.0)
    fit = fit_pinhole_intrinsics(cloud)
    for k, v in TRUE.items():
        assert getattr(fit, k) == pytest.approx(v, abs=1e-3)


@pytest.mark.parametrize(
    "cloud",
    [
        np.full((48, 64, 3), np.nan),
        np.zeros((48, 64)),
        np.ones((1, 64, 3)),  # a single row: cy and fy are undetermined
    ],
    ids=["all-nan", "not-structured", "one-row"],
)
def test_fit_refuses_clouds_that_cannot_determine_it(cloud: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"cloud|points|row"):
        fit_pinhole_intrinsics(cloud)


def test_cli_prints_the_fit(tmp_path: Path) -> None:
    path = tmp_path / "capture.npy"
    np.save(path, noisy_cloud(2).astype(np.float32))
    out = subprocess.run(
        [sys.executable, str(TOOL), str(path), "--json"], capture_output=True, text=True, check=True
    )
    got = json.loads(out.stdout)
    assert got["fx"] == pytest.approx(TRUE["fx"], rel=1e-3)
    assert got["cy"] == pytest.approx(TRUE["cy"], abs=0.3)
    table = subprocess.run([sys.executable, str(TOOL), str(path)], capture_output=True, text=True, check=True)
    assert "fx" in table.stdout and "px" in table.stdout
    # an unusable cloud exits non-zero with a message naming the file
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((4, 4, 3), np.nan))
    res = subprocess.run([sys.executable, str(TOOL), str(bad)], capture_output=True, text=True)
    assert res.returncode == 1 and "bad.npy" in res.stderr
