#!/usr/bin/env python3
"""Fit pinhole intrinsics (fx, fy, cx, cy) of a ToF camera from one of its own structured clouds.

Thesis A.3.2: every valid point (x, y, z) at pixel (u, v) of a structured cloud satisfies
u = fx x/z + cx and v = fy y/z + cy, so one capture of anything determines the intrinsics by a
linear least-squares fit per axis (flightd.perception.depth.fit_pinhole_intrinsics; x/z is
regressed on the exact pixel index so noise in the cloud does not bias the focal length). No
calibration target is needed.

Input: a .npy file holding an (H, W, 3) array in the ToF optical frame (x right, y down,
z forward), metres or any unit (the fit is scale-free), NaN for invalid pixels.

    .venv/bin/python tools/fit_tof_intrinsics.py capture.npy
    .venv/bin/python tools/fit_tof_intrinsics.py capture.npy --json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.perception.depth import fit_pinhole_intrinsics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cloud", type=Path, help=".npy file with an (H, W, 3) structured point cloud")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument(
        "--outlier-sigmas",
        type=float,
        default=5.0,
        help="drop points whose reprojection residual exceeds this many robust sigmas (default 5)",
    )
    args = ap.parse_args(argv)
    try:
        cloud = np.load(args.cloud, allow_pickle=False)
    except (OSError, ValueError) as e:
        print(f"{args.cloud}: cannot read a .npy array ({e})", file=sys.stderr)
        return 2
    try:
        fit = fit_pinhole_intrinsics(cloud, outlier_sigmas=args.outlier_sigmas)
    except ValueError as e:
        print(f"{args.cloud}: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(asdict(fit)))
        return 0
    print(f"ToF intrinsics from {args.cloud} ({fit.width}x{fit.height}, {fit.n_points} points used)")
    for name in ("fx", "fy", "cx", "cy"):
        print(f"  {name:<3} {getattr(fit, name):12.4f} px")
    print(f"  rms {fit.rms_px:12.4f} px (reprojection residual)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
