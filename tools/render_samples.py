"""Render sample frames of the simulated scene to PNG files, time the renderers, optionally score a blob detector.

    .venv/bin/python tools/render_samples.py --out /tmp/scene_samples            # PNGs + timings
    .venv/bin/python tools/render_samples.py --out /tmp/s --annotate             # truth circles drawn too
    .venv/bin/python tools/render_samples.py --blob-eval 60                      # thesis Table 4.1 style rates

Views (thesis 4.1 scenarios): perpendicular at 1 / 2 / 3 m, angled (azimuth 50 deg at 2 m), rotated
(roll 90 deg at 2 m, turning about the optical axis), a lateral move at 1 m (motion blur), the
masked target of thesis Table 4.2, and a ToF depth image (with a rotor-arm polygon) as a colour map.

--blob-eval N renders N frames per distance (1 / 2 / 3 m, perpendicular) from jittered hand-held
poses and motions, runs cv2.SimpleBlobDetector with the thesis Table A.1 parameters, and prints
the true-positive rate (a keypoint within max(4 px, hole diameter) of the true hole centre) and
the mean number of keypoints in true-positive frames, next to the thesis's numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.sim.scene import FrameTruth, Scene, SceneConfig

THESIS_BLOB = {1.0: (89.66, 3.66), 2.0: (81.82, 14.18), 3.0: (46.15, 10.13)}  # Table 4.1: rate %, detections


def blob_detector() -> cv2.SimpleBlobDetector:
    """OpenCV SimpleBlobDetector with the thesis Table A.1 parameters."""
    p = cv2.SimpleBlobDetector_Params()
    p.minThreshold, p.maxThreshold, p.thresholdStep = 50, 200, 10
    p.minRepeatability = 2
    p.minDistBetweenBlobs = 10
    p.filterByArea, p.minArea, p.maxArea = True, 12, 500
    p.filterByCircularity, p.minCircularity, p.maxCircularity = True, 0.70, 1.00
    p.filterByConvexity, p.minConvexity, p.maxConvexity = True, 0.75, 1.00
    p.filterByInertia, p.minInertiaRatio, p.maxInertiaRatio = True, 0.40, 1.00
    return cv2.SimpleBlobDetector_create(p)


def annotate(image: np.ndarray, truth: FrameTruth, keypoints: list[cv2.KeyPoint] | None = None) -> np.ndarray:
    """Truth hole centres (green), distractors (yellow) and detector keypoints (red) drawn on a copy."""
    out = image.copy()
    for (u, v), dia in zip(truth.distractor_uv_px, truth.distractor_diameter_px, strict=True):
        cv2.circle(out, (round(u), round(v)), max(6, round(dia)), (0, 200, 255), 1, cv2.LINE_AA)
    for t in truth.targets:
        if t.in_image:
            cv2.circle(
                out, (round(t.uv_px[0]), round(t.uv_px[1])), max(8, round(t.hole_diameter_px)), (0, 255, 0), 2
            )
    for k in keypoints or []:
        cv2.circle(
            out, (round(k.pt[0]), round(k.pt[1])), max(4, round(k.size / 2)), (0, 0, 255), 1, cv2.LINE_AA
        )
    return out


def median_ms(fn: object, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def render_views(scene: Scene, masked: Scene, out: Path, annotate_truth: bool, repeats: int) -> None:
    views: dict[str, dict[str, Any]] = {
        "close_1m": dict(T=scene.view_of_target(1.0)),
        "medium_2m": dict(T=scene.view_of_target(2.0)),
        "far_3m": dict(T=scene.view_of_target(3.0)),
        "angled_2m_az50": dict(T=scene.view_of_target(2.0, azimuth_deg=50.0)),
        "rotated_2m_roll90": dict(T=scene.view_of_target(2.0, roll_deg=90.0), w=(0.0, 0.0, 1.5)),
        "moving_1m_0p5mps": dict(T=scene.view_of_target(1.0, offset_m=(0.15, 0.1)), v=(0.0, 0.5, 0.0)),
    }
    detector = blob_detector()
    for name, view in views.items():
        args = dict(
            v_cam_world_mps=view.get("v", (0.0, 0.0, 0.0)),
            w_cam_radps=view.get("w", (0.0, 0.0, 0.0)),
            t_s=1.0,
        )
        image, truth = scene.render_rgb(view["T"], **args)
        ms = median_ms(lambda view=view, args=args: scene.render_rgb(view["T"], **args), repeats)
        t = truth.targets[0]
        print(
            f"{name:20s} {ms:6.1f} ms/frame  hole at ({t.uv_px[0]:7.1f}, {t.uv_px[1]:6.1f}) px, "
            f"{t.hole_diameter_px:4.1f} px wide, streak {t.streak_px:4.1f} px, {len(truth.distractor_index)} distractors in view"
        )
        if annotate_truth:
            image = annotate(image, truth, list(detector.detect(image)))
        cv2.imwrite(str(out / f"{name}.png"), image)
    image, truth = masked.render_rgb(masked.view_of_target(1.0), t_s=1.0)
    cv2.imwrite(str(out / "masked_1m.png"), annotate(image, truth) if annotate_truth else image)

    fast = Scene(
        dataclasses.replace(scene.config, camera=dataclasses.replace(scene.config.camera, render_scale=0.5)),
        seed=scene.seed,
    )
    T2 = fast.view_of_target(2.0)
    fast.render_rgb(T2)
    print(f"{'fast path 0.5x, 2 m':20s} {median_ms(lambda: fast.render_rgb(T2), repeats):6.1f} ms/frame")
    cv2.imwrite(str(out / "medium_2m_fast_path.png"), fast.render_rgb(T2, t_s=1.0)[0])

    # ToF: looking at the target from 1.5 m at 20 deg, the rotor arm across the lower right corner
    T_tof = scene.view_of_target(1.5, azimuth_deg=20.0)
    points = scene.render_tof(T_tof, t_s=1.0)
    ms = median_ms(lambda: scene.render_tof(T_tof, t_s=1.0), repeats)
    z = points[..., 2]
    print(
        f"{'ToF 640x480':20s} {ms:6.1f} ms/frame  {np.isnan(z).mean() * 100:.1f} % NaN, z {np.nanmin(z):.3f}..{np.nanmax(z):.3f} m"
    )
    finite = np.isfinite(z)
    lo, hi = float(np.nanmin(z)), float(np.nanmax(z))
    grey = np.zeros(z.shape, dtype=np.uint8)
    grey[finite] = np.clip(255.0 * (z[finite] - lo) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
    vis = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    vis[~finite] = 0
    cv2.imwrite(str(out / "tof_depth_1p5m.png"), vis)


def blob_eval(scene: Scene, frames: int, seed: int) -> None:
    """Thesis Table 4.1 style: rate of frames with a keypoint on the hole, keypoints per true-positive frame."""
    rng = np.random.default_rng(seed)
    detector = blob_detector()
    cam = scene.camera
    print(f"\nblob detector (Table A.1), {frames} frames per distance; thesis Table 4.1 in brackets")
    for dist in (1.0, 2.0, 3.0):
        tp, dets_tp, seen = 0, [], 0
        for _ in range(frames):
            # hand-held video: the hole anywhere in the central 80 % of the image, a little off-axis, moving
            d = dist * rng.uniform(0.9, 1.1)
            half_w = 0.4 * cam.width / cam.fx * d
            half_h = 0.4 * cam.height / cam.fy * d
            T = scene.view_of_target(
                d,
                azimuth_deg=rng.normal(0.0, 8.0),
                elevation_deg=rng.normal(0.0, 5.0),
                offset_m=(rng.uniform(-half_w, half_w), rng.uniform(-half_h, half_h)),
            )
            image, truth = scene.render_rgb(
                T,
                v_cam_world_mps=rng.normal(0.0, 0.15, 3),
                w_cam_radps=rng.normal(0.0, 0.15, 3),
                t_s=float(rng.uniform(0.0, 100.0)),
            )
            t = truth.targets[0]
            if not t.visible:
                continue
            seen += 1
            kps = detector.detect(image)
            radius = max(4.0, t.hole_diameter_px)
            if any(math.hypot(k.pt[0] - t.uv_px[0], k.pt[1] - t.uv_px[1]) <= radius for k in kps):
                tp += 1
                dets_tp.append(len(kps))
        rate = 100.0 * tp / max(seen, 1)
        mean_dets = statistics.mean(dets_tp) if dets_tp else float("nan")
        ref_rate, ref_dets = THESIS_BLOB[dist]
        print(
            f"  {dist:.0f} m: detect rate {rate:5.1f} % ({ref_rate:5.1f} %), "
            f"detections per TP frame {mean_dets:5.2f} ({ref_dets:5.2f}), {seen} frames with the hole in view"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("scene_samples"), help="output directory for PNGs")
    ap.add_argument("--seed", type=int, default=1, help="scene seed")
    ap.add_argument("--repeats", type=int, default=7, help="renders per timing (median)")
    ap.add_argument("--annotate", action="store_true", help="draw truth and blob keypoints on the samples")
    ap.add_argument(
        "--blob-eval",
        type=int,
        default=0,
        metavar="N",
        help="score the blob detector on N frames per distance",
    )
    ap.add_argument("--no-samples", action="store_true", help="skip the sample PNGs (with --blob-eval)")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    scene = Scene(SceneConfig(), seed=args.seed)
    print(
        f"scene set-up {1e3 * (time.perf_counter() - t0):.0f} ms, {len(scene.distractors)} distractors on the wall"
    )
    if not args.no_samples:
        args.out.mkdir(parents=True, exist_ok=True)
        cfg = scene.config
        masked_cfg = dataclasses.replace(
            cfg, targets=tuple(dataclasses.replace(t, masked=True) for t in cfg.targets)
        )
        arm = ((470.0, 480.0), (640.0, 300.0), (640.0, 480.0))
        scene_arm = Scene(
            dataclasses.replace(cfg, tof=dataclasses.replace(cfg.tof, arm_polygon_px=arm)), seed=args.seed
        )
        render_views(scene_arm, Scene(masked_cfg, seed=args.seed), args.out, args.annotate, args.repeats)
        print(f"PNGs in {args.out}")
    if args.blob_eval > 0:
        blob_eval(scene, args.blob_eval, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
