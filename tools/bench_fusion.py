#!/usr/bin/env python3
"""Benchmark of the depth fusion (flightd.perception.depth): cost and accuracy on a synthetic wall.

Scene: the default rig (flightd.perception.extrinsics), a flat wall `--distance-m` ahead of the
body turned `--yaw-deg`, the arm at `--tilt-deg`; a 640x480 pinhole ToF cloud of it with 1 % range
noise and `--nan` NaN pixels (scattered, or clumped with `--blobs`). Figures, medians over
`--repeats` interleaved rounds, one thread (cv2.setNumThreads(1)):

- fusion_ms at the thesis's 59x45 output and at the default output (160x120, 7.2x the pixels),
  and with cv2.inpaint instead of the pyramid fill for comparison;
- normal_ms: the plane fit (RANSAC + refit) plus its move into the camera frame;
- depth error against the analytic plane (ray-plane intersection of every pixel): median and
  mean (bias) and p95 in mm over the pixels that have depth, and the fraction that has depth;
- the plane fit's depth error over the same pixels;
- micro-benchmarks of the z-buffer ("nearest surface wins") variants and of the hole fills on
  the default output, which chose the ones the module uses.

Issue floors, printed beside the figures (no assertion: this reports): fusion < 1.2 ms at 59x45,
< 6 ms at the >= 4x output, median depth error < 2 mm.

    .venv/bin/python tools/bench_fusion.py --repeats 50 --json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.msgs import ToFFrame, WallPlane
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.depth import (
    FILL_EPS,
    THESIS_OUTPUT_PX,
    DepthFusion,
    FusionConfig,
    NormalEstimation,
    PlaneFitConfig,
    lift_on_plane,
    synthetic_wall_cloud,
)
from flightd.perception.extrinsics import RigExtrinsics, inv_T, transform_plane

FLOORS = {"fusion_ms_thesis": 1.2, "fusion_ms_default": 6.0, "median_err_mm": 2.0}


def interleaved(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median ms of each case, the cases taking turns so machine noise hits them alike."""
    for f in cases.values():
        f()  # warm caches and allocator
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for k, f in cases.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def analytic_depth(camera: KannalaBrandtCamera, n_cam: np.ndarray, d_cam: float) -> np.ndarray:
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    p, ok = lift_on_plane(WallPlane(0.0, tuple(n_cam), d_cam, 1.0, True), camera, uv)
    return np.where(ok, p[:, 2], np.nan).reshape(camera.height, camera.width)


def error_stats(depth: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    err = depth.astype(np.float64) - truth
    known = np.isfinite(err)
    e = err[known]
    if e.size == 0:
        return {"median_err_mm": math.nan, "bias_mm": math.nan, "p95_err_mm": math.nan, "coverage": 0.0}
    return {
        "median_err_mm": float(np.median(np.abs(e)) * 1e3),
        "bias_mm": float(np.mean(e) * 1e3),
        "p95_err_mm": float(np.percentile(np.abs(e), 95) * 1e3),
        "coverage": float(known.mean()),
    }


def zbuffer_variants(idx: np.ndarray, z: np.ndarray, n_px: int, repeats: int) -> dict[str, float]:
    """Per-pixel nearest depth, four ways; all must agree."""

    def minimum_at() -> np.ndarray:
        out = np.full(n_px, np.inf, dtype=np.float32)
        np.minimum.at(out, idx, z)
        return out

    def argsort_unique() -> np.ndarray:
        order = np.argsort(z, kind="stable")
        first = np.unique(idx[order], return_index=True)
        out = np.full(n_px, np.inf, dtype=np.float32)
        out[first[0]] = z[order][first[1]]
        return out

    def lexsort_first() -> np.ndarray:
        order = np.lexsort((z, idx))
        i_s = idx[order]
        head = np.ones(len(i_s), dtype=bool)
        head[1:] = i_s[1:] != i_s[:-1]
        out = np.full(n_px, np.inf, dtype=np.float32)
        out[i_s[head]] = z[order][head]
        return out

    def packed_key_sort() -> np.ndarray:
        # Z as its float32 bit pattern (monotone for positive floats) in the low 32 bits
        key = (idx.astype(np.int64) << 32) | z.view(np.int32).astype(np.int64)
        key.sort()
        i_s = key >> 32
        head = np.ones(len(key), dtype=bool)
        head[1:] = i_s[1:] != i_s[:-1]
        out = np.full(n_px, np.inf, dtype=np.float32)
        out[i_s[head]] = (key[head] & 0xFFFFFFFF).astype(np.int32).view(np.float32)
        return out

    variants = {
        "minimum.at": minimum_at,
        "argsort+unique": argsort_unique,
        "lexsort": lexsort_first,
        "packed-key sort": packed_key_sort,
    }
    ref = minimum_at()
    for name, f in variants.items():
        if not np.array_equal(f(), ref):
            raise AssertionError(f"z-buffer variant {name} disagrees with np.minimum.at")
    return interleaved(variants, repeats)  # type: ignore[arg-type]


def fill_variants(fusion: DepthFusion, cloud: np.ndarray, T: np.ndarray, repeats: int) -> dict[str, float]:
    """Hole fills on the default output's smoothed sums (same input for each)."""
    plan = fusion._plan(cloud.shape[:2])
    idx, z = fusion._bin_points(fusion._subsample(cloud, plan), T)
    n_px = fusion.camera.width * fusion.camera.height
    hw = (fusion.camera.height, fusion.camera.width)
    w = np.bincount(idx, minlength=n_px).astype(np.float32).reshape(hw)
    q = np.bincount(idx, weights=1.0 / z, minlength=n_px).astype(np.float32).reshape(hw)
    num, den = fusion._blur(q), fusion._blur(w)
    gap = den <= FILL_EPS
    raw_q = np.where(gap, 0.0, num / np.maximum(den, FILL_EPS)).astype(np.float32)
    mask = gap.astype(np.uint8)

    def dilate_nearest() -> np.ndarray:
        # iterative 3x3 max-dilation of the valid values into the gaps (a nearest-like fill)
        val, ok = raw_q.copy(), ~gap
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(16):
            if ok.all():
                break
            grown = cv2.dilate(np.where(ok, val, 0.0).astype(np.float32), kernel)
            new = ~ok & (grown > 0)
            val[new] = grown[new]
            ok |= new
        return val

    variants: dict[str, Callable[[], object]] = {
        "pyramid (push-pull)": lambda: fusion._fill_pyramid(num, den),
        "cv2.inpaint telea r3": lambda: cv2.inpaint(raw_q, mask, 3, cv2.INPAINT_TELEA),
        "cv2.inpaint ns r3": lambda: cv2.inpaint(raw_q, mask, 3, cv2.INPAINT_NS),
        "dilate nearest": dilate_nearest,
    }
    out = interleaved(variants, repeats)
    out["gap_fraction"] = float(gap.mean())
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)
    camera = KannalaBrandtCamera.thesis()
    rig = RigExtrinsics()
    yaw = math.radians(args.yaw_deg)
    n_body, d_body = np.array([-math.cos(yaw), -math.sin(yaw), 0.0]), args.distance_m
    n_tof, d_tof = transform_plane(n_body, d_body, inv_T(rig.T_body_tof()))
    rng = np.random.default_rng(args.seed)
    cloud = synthetic_wall_cloud(n_tof, d_tof, rng=rng, nan_fraction=args.nan, nan_blobs=args.blobs)
    tof = ToFFrame(0.0, 0, cloud)
    angle = math.radians(args.tilt_deg)
    n_cam, d_cam = transform_plane(n_body, d_body, inv_T(rig.T_body_cam(angle)))

    default = FusionConfig()
    configs = {
        "thesis": FusionConfig(width_px=THESIS_OUTPUT_PX[0], height_px=THESIS_OUTPUT_PX[1]),
        "default": default,
        "default_inpaint": FusionConfig(fill="inpaint"),
    }
    fusions = {k: DepthFusion(c, camera, rig) for k, c in configs.items()}
    normal = NormalEstimation(PlaneFitConfig(), camera, rig)
    cases: dict[str, Callable[[], object]] = {
        f"fusion_{k}": partial(f.fuse, tof, angle) for k, f in fusions.items()
    }
    cases["normal"] = lambda: normal.estimate(tof, angle)
    ms = interleaved(cases, args.repeats)

    results: dict[str, Any] = {
        "scene": {
            "distance_m": args.distance_m,
            "yaw_deg": args.yaw_deg,
            "tilt_deg": args.tilt_deg,
            "nan": args.nan,
            "blobs": args.blobs,
            "noise_rel": 0.01,
            "tof": "640x480 pinhole fx=fy=525",
        },
        "machine": platform.processor() or platform.machine(),
        "repeats": args.repeats,
    }
    for k, f in fusions.items():
        fused = f.fuse(tof, angle)
        truth = analytic_depth(f.camera, n_cam, d_cam)
        results[k] = {
            "output_px": f"{f.camera.width}x{f.camera.height}",
            "stride": fused.stride,
            "points_kept_pct": 100.0 * fused.n_points / (cloud.shape[0] * cloud.shape[1]),
            "fusion_ms": ms[f"fusion_{k}"],
            "coverage_raw": fused.coverage_raw,
            "outliers_masked": fused.n_outliers,
            **error_stats(fused.depth_m, truth),
        }
    plane = normal.estimate(tof, angle)
    f_default = fusions["default"]
    v, u = np.mgrid[0 : f_default.camera.height, 0 : f_default.camera.width]
    uv_full = np.stack(
        [
            (u.ravel() + 0.5) * camera.width / f_default.camera.width - 0.5,
            (v.ravel() + 0.5) * camera.height / f_default.camera.height - 0.5,
        ],
        axis=1,
    )
    z_plane, _ = plane.depth_at(uv_full)
    results["normal"] = {
        "normal_ms": ms["normal"],
        "valid": plane.valid,
        "inlier_ratio": plane.plane.inlier_ratio,
        "normal_err_deg": math.degrees(math.acos(min(1.0, abs(float(np.dot(plane.plane.n_cam, n_cam)))))),
        **error_stats(
            z_plane.reshape(f_default.camera.height, -1), analytic_depth(f_default.camera, n_cam, d_cam)
        ),
    }
    if not args.skip_micro:
        plan = f_default._plan(cloud.shape[:2])
        idx, z = f_default._bin_points(f_default._subsample(cloud, plan), rig.T_cam_tof(angle))
        results["zbuffer_ms"] = zbuffer_variants(
            idx, z, f_default.camera.width * f_default.camera.height, args.repeats
        )
        results["fill_ms"] = fill_variants(f_default, cloud, rig.T_cam_tof(angle), args.repeats)
    results["floors"] = {
        "fusion_ms_thesis < 1.2": results["thesis"]["fusion_ms"] < FLOORS["fusion_ms_thesis"],
        "fusion_ms_default < 6": results["default"]["fusion_ms"] < FLOORS["fusion_ms_default"],
        "median_err_mm < 2 (both)": max(
            results["thesis"]["median_err_mm"], results["default"]["median_err_mm"]
        )
        < FLOORS["median_err_mm"],
    }
    return results


def print_table(r: dict[str, Any]) -> None:
    s = r["scene"]
    print(
        f"wall {s['distance_m']} m, yaw {s['yaw_deg']} deg, tilt {s['tilt_deg']} deg, "
        f"{100 * s['nan']:.0f} % NaN{' (blobs)' if s['blobs'] else ''}, 1 % noise; "
        f"medians of {r['repeats']} rounds, 1 thread"
    )
    print(
        f"{'case':<16}{'output':>9}{'stride':>7}{'kept%':>7}{'ms':>8}{'med mm':>8}{'bias mm':>8}{'p95 mm':>8}{'cover':>7}{'outl':>6}"
    )
    for k in ("thesis", "default", "default_inpaint"):
        c = r[k]
        print(
            f"{k:<16}{c['output_px']:>9}{c['stride']:>7}{c['points_kept_pct']:>7.1f}{c['fusion_ms']:>8.3f}"
            f"{c['median_err_mm']:>8.2f}{c['bias_mm']:>8.2f}{c['p95_err_mm']:>8.2f}{c['coverage']:>7.3f}"
            f"{c['outliers_masked']:>6}"
        )
    n = r["normal"]
    print(
        f"{'normal (plane)':<16}{'':>9}{'':>7}{'':>7}{n['normal_ms']:>8.3f}{n['median_err_mm']:>8.2f}"
        f"{n['bias_mm']:>8.2f}{n['p95_err_mm']:>8.2f}{n['coverage']:>7.3f}   normal err {n['normal_err_deg']:.3f} deg"
    )
    for group in ("zbuffer_ms", "fill_ms"):
        if group in r:
            print(group + ": " + ", ".join(f"{k} {v:.3f}" for k, v in r[group].items()))
    print("floors: " + ", ".join(f"{k}: {'ok' if v else 'MISSED'}" for k, v in r["floors"].items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="depth fusion cost and accuracy on a synthetic wall")
    ap.add_argument("--repeats", type=int, default=50, help="interleaved rounds per case (median)")
    ap.add_argument("--distance-m", type=float, default=1.2, help="wall distance ahead of the body")
    ap.add_argument("--yaw-deg", type=float, default=20.0, help="wall turned by this about body z")
    ap.add_argument("--tilt-deg", type=float, default=0.0, help="arm tilt (positive looks down)")
    ap.add_argument("--nan", type=float, default=0.15, help="fraction of NaN ToF pixels")
    ap.add_argument("--blobs", action="store_true", help="clumped NaN holes instead of scattered ones")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-micro", action="store_true", help="skip the z-buffer / fill micro-benchmarks")
    ap.add_argument("--json", action="store_true", help="also print one line of JSON")
    args = ap.parse_args(argv)
    r = run(args)
    print_table(r)
    if args.json:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
