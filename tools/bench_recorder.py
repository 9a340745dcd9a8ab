#!/usr/bin/env python3
"""Benchmark of the flight recorder with lossless replay inputs (`record.replay_inputs: true`).

Offers 1440x1080 camera frames and 640x480 ToF clouds at `--rate` Hz each and 200 Hz odometry to a
RecorderTask for `--seconds`, in real time on one asyncio loop as the daemon does, and reports how
many frames reached the file, how many the writer FIFO dropped, the file size, and the per-frame
cost of the viewable and the lossless copies. The images are smooth gradients with sensor-like
noise, which compress about as a rendered sim frame does. No assertions: this reports.

    .venv/bin/python tools/bench_recorder.py --seconds 4 --json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from flightd.bus import Bus
from flightd.msgs import CameraFrame, Odometry, ToFFrame
from flightd.record.inputs import CAMERA, TOF, read_inputs
from flightd.record.mcap_log import McapRecorder, pack_replay_input
from flightd.record.task import PACK_ZSTD_LEVEL, RecorderTask


def frames(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:1080, 0:1440]
    grey = 120 + 60 * np.sin(xx / 200.0) * np.cos(yy / 150.0) + rng.normal(0, 3, (1080, 1440))
    rgb = np.clip(np.stack([grey, grey * 0.95, grey * 0.9], axis=-1), 0, 255).astype(np.uint8)
    v, u = np.mgrid[0:480, 0:640]
    z = (2.0 + 0.001 * u + rng.normal(0, 0.01, u.shape)).astype(np.float32)
    cloud = np.stack([(u - 320) / 500 * z, (v - 240) / 500 * z, z], axis=-1).astype(np.float32)
    cloud[rng.random(z.shape) < 0.05] = np.nan
    return rgb, cloud


def cost_ms(fn, n: int = 5) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e3


async def offered(seconds: float, rate_hz: float, rgb: np.ndarray, cloud: np.ndarray, out: Path) -> dict:
    bus = Bus()
    rec = RecorderTask(bus, out, ("camera", "tof", "odometry"), replay_inputs=True)
    cam, tof, odo = (
        bus.topic("camera", CameraFrame),
        bus.topic("tof", ToFFrame),
        bus.topic("odometry", Odometry),
    )
    path = rec.start()
    t0 = time.perf_counter()
    n_odo = int(seconds * 200)
    every = max(1, round(200 / rate_hz))
    offered_frames = 0
    for i in range(n_odo):
        t = i / 200
        odo.publish(Odometry(t, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
        if i % every == 0:
            cam.publish(CameraFrame(t, i, rgb))
            tof.publish(ToFFrame(t, i, cloud))
            offered_frames += 1
        await asyncio.sleep(max(0.0, t0 + t - time.perf_counter()))
    await rec.stop()
    kept = {CAMERA: 0, TOF: 0, "odometry": 0}
    for kind, _ in read_inputs(path):
        kept[kind] = kept.get(kind, 0) + 1
    return {
        "offered_per_stream": offered_frames,
        "kept_camera": kept[CAMERA],
        "kept_tof": kept[TOF],
        "kept_odometry": kept["odometry"],
        "offered_odometry": n_odo,
        "write_dropped": rec.write_dropped,
        "file_mb": round(path.stat().st_size / 1e6, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=30.0, help="camera and ToF rate, Hz")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rgb, cloud = frames()
    with tempfile.TemporaryDirectory() as d:
        plain = McapRecorder(Path(d) / "p.mcap")
        costs = {
            "camera_viewable_ms": cost_ms(lambda: plain.record("/camera", CameraFrame(0.0, 0, rgb))),
            "tof_viewable_ms": cost_ms(lambda: plain.record("/tof", ToFFrame(0.0, 0, cloud))),
            "camera_lossless_pack_ms": cost_ms(
                lambda: pack_replay_input(CameraFrame(0.0, 0, rgb), PACK_ZSTD_LEVEL)
            ),
            "tof_lossless_pack_ms": cost_ms(
                lambda: pack_replay_input(ToFFrame(0.0, 0, cloud), PACK_ZSTD_LEVEL)
            ),
            "camera_lossless_mb": len(pack_replay_input(CameraFrame(0.0, 0, rgb), PACK_ZSTD_LEVEL)) / 1e6,
            "tof_lossless_mb": len(pack_replay_input(ToFFrame(0.0, 0, cloud), PACK_ZSTD_LEVEL)) / 1e6,
        }
        plain.close()
        run = asyncio.run(offered(args.seconds, args.rate, rgb, cloud, Path(d)))
    figures = {k: round(v, 2) for k, v in costs.items()} | run
    for k, v in figures.items():
        print(f"{k:<26} {v}")
    if args.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
