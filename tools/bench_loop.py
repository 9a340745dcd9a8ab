#!/usr/bin/env python3
"""Benchmark: control-loop period at 200 Hz, with and without perception-like load in the process.

The loop is the daemon's own: an asyncio task that, every 5 ms, steps the real ControlCore, puts
the setpoint through the real flavour encoder and MavCodec, and sends it over a real UDP socket to
a loopback sink. Load cases, each measured side by side in one run:
  idle      - nothing else in the process
  opencv    - a worker thread runs OpenCV continuously (Gaussian blur + SimpleBlobDetector on a
              1440x1080 frame, the perception issue's work), as the daemon will in its executor
  python    - a worker thread runs pure-Python arithmetic (what the design says never to do), for contrast
Prints p50 / p99 / max of |period - 5 ms| and missed slots (periods > 1.5x nominal), a table and,
with --json, one JSON line.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import itertools

import numpy as np

from flightd.control.core import ControlCore, CoreConfig
from flightd.control.limits import Limits
from flightd.control.plan import PlanStep
from flightd.link.codec import MavCodec
from flightd.link.flavours import Px4Flavour
from flightd.msgs import Autopilot, Odometry, SetpointKind, VehicleStatus

RATE_HZ = 200.0


def opencv_worker(stop: threading.Event, counter: list[int]) -> None:
    import cv2

    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    frame = (rng.random((1080, 1440)) * 255).astype(np.uint8)
    params = cv2.SimpleBlobDetector_Params()
    params.filterByArea = True
    params.minArea = 20
    det = cv2.SimpleBlobDetector_create(params)
    while not stop.is_set():
        blurred = cv2.GaussianBlur(frame, (5, 5), 1.5)
        det.detect(blurred)
        counter[0] += 1


def python_worker(stop: threading.Event, counter: list[int]) -> None:
    while not stop.is_set():
        acc = 0.0
        for i in range(20000):
            acc += math.sin(i) * 1e-3
        counter[0] += 1


async def control_loop(seconds: float) -> list[float]:
    core = ControlCore(
        CoreConfig(
            SetpointKind.ACCELERATION,
            2.0,
            2.5,
            1.0,
            Limits(3.0, 1.0, math.radians(30), 20.0),
            0.2,
            0.5,
            1.0,
            True,
            10.0,
        ),
        [PlanStep("hold", duration_s=1e9)],
    )
    flavour, codec = Px4Flavour(), MavCodec(1, 191)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=sink.getsockname())
    period = 1.0 / RATE_HZ
    stamps: list[float] = []
    t0 = time.monotonic()
    next_t = t0
    vehicle = VehicleStatus(0.0, Autopilot.PX4, True, "OFFBOARD", 0, 0, 4)
    while True:
        now = time.monotonic()
        if now - t0 >= seconds:
            break
        stamps.append(now)
        t = now - t0
        odom = Odometry(
            t, (0.01 * math.sin(t), 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        )
        res = core.step(t, odom, vehicle, True)
        if res.setpoint is not None:
            for m in flavour.setpoint_messages(res.setpoint, int(t * 1000)):
                tr.sendto(codec.encode(m))
        try:  # drain the sink so the socket buffer never fills
            while True:
                sink.recv(4096)
        except BlockingIOError:
            pass
        next_t += period
        await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    tr.close()
    sink.close()
    return [b - a for a, b in itertools.pairwise(stamps)]


def measure(case: str, seconds: float) -> dict[str, float | str]:
    stop = threading.Event()
    counter = [0]
    worker = {"opencv": opencv_worker, "python": python_worker}.get(case)
    th = threading.Thread(target=worker, args=(stop, counter), daemon=True) if worker else None
    if th:
        th.start()
        time.sleep(0.3)
    try:
        periods = asyncio.run(control_loop(seconds))
    finally:
        stop.set()
        if th:
            th.join(timeout=5)
    nominal = 1.0 / RATE_HZ
    err_ms = sorted(abs(p - nominal) * 1e3 for p in periods)
    q = statistics.quantiles(err_ms, n=100)
    return {
        "case": case,
        "steps": len(periods) + 1,
        "rate_hz": round(len(periods) / sum(periods), 1),
        "p50_ms": round(statistics.median(err_ms), 3),
        "p99_ms": round(q[98], 3),
        "max_ms": round(err_ms[-1], 3),
        "missed": sum(1 for p in periods if p > 1.5 * nominal),
        "worker_iterations_per_s": round(counter[0] / seconds, 1),
    }


def median_row(case: str, rs: list[dict[str, float | str]]) -> dict[str, float | str]:
    out: dict[str, float | str] = {"case": case, "repeats": len(rs)}
    for k in ("rate_hz", "p50_ms", "p99_ms", "max_ms", "missed", "worker_iterations_per_s"):
        out[k] = round(statistics.median(float(r[k]) for r in rs), 3)
    out["p99_ms_each"] = ",".join(str(r["p99_ms"]) for r in rs)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="per case")
    ap.add_argument("--cases", default="idle,opencv,python")
    ap.add_argument(
        "--repeats", type=int, default=3, help="interleaved repeats per case; medians are reported"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--switch-interval-ms",
        type=float,
        default=None,
        help="GIL switch interval; default: what the daemon sets (flightd.app.GIL_SWITCH_INTERVAL_S)",
    )
    args = ap.parse_args()
    from flightd.app import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(
        GIL_SWITCH_INTERVAL_S if args.switch_interval_ms is None else args.switch_interval_ms / 1e3
    )
    try:
        from tqdm import tqdm
    except ImportError:  # progress is a nicety

        def tqdm(x, **_k):  # type: ignore[no-redef]
            return x

    cases = args.cases.split(",")
    runs: dict[str, list[dict[str, float | str]]] = {c: [] for c in cases}
    # Interleave the cases so that a noisy neighbour on the machine hits all of them alike.
    for _rep, case in tqdm(
        [(r, c) for r in range(args.repeats) for c in cases], desc="runs", disable=args.json
    ):
        runs[case].append(measure(case, args.seconds))
    rows = [median_row(case, runs[case]) for case in cases]
    if args.json:
        print(
            json.dumps(
                {
                    "bench": "control_loop",
                    "nominal_hz": RATE_HZ,
                    "switch_interval_ms": sys.getswitchinterval() * 1e3,
                    "results": rows,
                }
            )
        )
        return 0
    print(
        f"\ncontrol loop at {RATE_HZ:.0f} Hz, period error |T - 5 ms| ({args.seconds:g} s per case, "
        f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms)"
    )
    print(f"medians of {args.repeats} interleaved runs per case")
    print(
        f"{'case':<8} {'rate Hz':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'missed':>7} {'worker it/s':>12}"
        "  p99 of each run"
    )
    for r in rows:
        print(
            f"{r['case']:<8} {r['rate_hz']:>8} {r['p50_ms']:>8} {r['p99_ms']:>8} {r['max_ms']:>8} "
            f"{r['missed']:>7} {r['worker_iterations_per_s']:>12}  {r['p99_ms_each']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
