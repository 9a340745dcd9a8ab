#!/usr/bin/env python3
"""flightd benchmarks, one entry point. Figures are printed, never asserted.

tools/bench.py perception [--json] [--repeats N] [--model PATH]
    median ms per frame, single-threaded (cv2.setNumThreads(1), onnxruntime intra_op = 1):
    blob_ms at 1440x1080 and 640x480 on a frame rendered by the simulator's scene, onnx_ms at 320
    and 640 input (the shipped model when it matches, else a YOLOv8n-shaped stand-in), fusion_ms for
    a 640x480 ToF cloud rendered by the scene, normal_ms (plane fit), and pipeline_hz of the whole
    chain at the default profile (blob detector + full fusion + 3D lift, one core).
tools/bench.py tracking [--json] [--seconds S] [--update M] [--scenario all|thesis|distractors|all_tracked]
    the target estimator on a synthetic hover 1.5 m from the wall: odometry at 200 Hz, a detection
    batch (1 true + 8 outliers) at 10 Hz. Median us per odometry sample (on_odometry + predict,
    odom_us), per detection batch (detect_us), the longest single call of either (max_call_us,
    track initialisation included), means and p99s, and the median of the mission controller's step
    (mission_us). Scenarios (TRACKING_SCENARIOS): `thesis` (the outliers fall anywhere, as the
    thesis's blob detector's did: the floors' setting, printed at the top level), `distractors`
    (they repeat at fixed spots) and `all_tracked` (each repeating one is tracked too).
    --baseline REF [--pairs N]: REF's tracker (git show REF:flightd/tracking/core.py) and this one,
    alternately in one process, medians of both and of the per-pair ratios.
tools/bench.py latency [--json] [--seconds S] [--load N ...] [--detector blob|onnx ...] [--runs R]
    capture -> setpoint latency in a real SITL mission: `flightd sim` (rendering, peg-insertion
    scenario) and `flightd run` (sitl_mission profile) as processes on loopback, as `flightd demo`
    runs them, for S wall seconds from the daemon's start; then the daemon's `top` over the operator
    link gives p50 / p99 / max of every stage (flightd.latency), in autopilot milliseconds. Each
    --load N runs N busy processes (one spinning Python each) beside it, killed at the end; each
    --detector picks perception.detector.type (onnx: the profile's model, by default the packaged
    flightd/models/hole_yolo.onnx). Every (detector, load) pair runs R times, interleaved, and the
    medians over the runs are printed with every run's figures. --set KEY=VALUE overrides the
    daemon's profile; --variant NAME=KEY=VALUE,... also runs with those overrides, interleaved.
    --baseline REF: the same runs with REF's code too (git archive REF into a temporary folder, its
    own tools/bench.py latency in a subprocess), alternating with this tree's run by run, so both
    see the same machine: variants "baseline" and "current".
tools/bench.py loop [...]      the 200 Hz control-loop period benchmark (tools/bench_loop.py)
tools/bench.py link [...]      MAVLink loopback throughput (tools/bench_link.py)
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import runpy
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))


def median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    xs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        xs.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(xs), 3)


def perception(args: argparse.Namespace) -> dict[str, Any]:
    import cv2
    import numpy as np

    cv2.setNumThreads(1)
    from flightd.config import Profile
    from flightd.msgs import Detections, ToFFrame
    from flightd.perception.blob import BlobConfig, BlobDetector
    from flightd.perception.camera import KannalaBrandtCamera
    from flightd.perception.depth import DepthFusion, DepthLookup, NormalEstimation
    from flightd.perception.extrinsics import RigExtrinsics
    from flightd.perception.yolo import ModelError, YoloConfig, YoloDetector
    from flightd.schema import load
    from flightd.sim.scene import Scene, SceneConfig

    profile = load(Profile, {})
    scene = Scene(SceneConfig(), seed=args.seed)
    T_world_cam = scene.view_of_target(2.0, azimuth_deg=10.0, elevation_deg=5.0)
    frame, _truth = scene.render_rgb(T_world_cam, t_s=1.0)
    vga = cv2.resize(frame, (640, 480), interpolation=cv2.INTER_AREA)
    rig = RigExtrinsics(profile.perception.rig)
    # ToF pose: the body is where the camera's arm puts it (tilt 0), the ToF rigid on it
    T_world_body = T_world_cam @ np.linalg.inv(rig.T_body_cam(0.0))
    cloud = scene.render_tof(T_world_body @ rig.T_body_tof(), 1.0)
    tof = ToFFrame(1.0, 1, cloud)
    cam = KannalaBrandtCamera.thesis()
    out: dict[str, Any] = {
        "bench": "perception",
        "repeats": args.repeats,
        "threads": 1,
        "tof_nan_fraction": round(float(np.isnan(cloud[..., 2]).mean()), 3),
    }

    blob = BlobDetector(BlobConfig())
    out["blob_ms_1440x1080"] = median_ms(lambda: blob.find(frame), args.repeats)
    out["blob_ms_640x480"] = median_ms(lambda: blob.find(vga), args.repeats)

    model = Path(args.model) if args.model else ROOT / "flightd" / "models" / "hole_yolo.onnx"
    with tempfile.TemporaryDirectory() as tmp:
        for size in (320, 640):
            det = None
            if model.exists():
                try:
                    det = YoloDetector(YoloConfig(model_path=str(model), input_size_px=(size, size)))
                    out[f"onnx_model_{size}"] = str(model.name)
                except ModelError:
                    det = None  # a static export of another size
            if det is None:
                import bench_detectors

                path = Path(tmp) / f"standin_{size}.onnx"
                bench_detectors.yolo_like_model(path, (size, size))
                det = YoloDetector(YoloConfig(model_path=str(path)))
                out[f"onnx_model_{size}"] = "YOLOv8n-shaped stand-in (random weights)"
            out[f"onnx_ms_{size}"] = median_ms(functools.partial(det.find, frame), max(5, args.repeats // 4))

    if model.exists():  # the shipped model at its own (static) input size
        det = YoloDetector(YoloConfig(model_path=str(model)))
        h, w = det.info.input_hw_px
        out["onnx_shipped_input"] = f"{w}x{h}"
        out["onnx_ms_shipped"] = median_ms(lambda: det.find(frame), max(5, args.repeats // 4))

    fusion = DepthFusion(profile.perception.depth.fusion, cam, rig)
    plane = NormalEstimation(profile.perception.depth.plane, cam, rig)
    out["fusion_ms"] = median_ms(lambda: fusion.fuse(tof, 0.0), args.repeats)
    out["fusion_output_px"] = (
        f"{profile.perception.depth.fusion.width_px}x{profile.perception.depth.fusion.height_px}"
    )
    out["normal_ms"] = median_ms(lambda: plane.estimate(tof, 0.0), args.repeats)

    # The chain at the default profile, one core: detect, fuse the ToF frame, lift the detections.
    lookup = DepthLookup(profile.perception.depth.lookup)

    def chain() -> None:
        items = blob.find(frame)
        lookup.push(fusion.fuse(tof, 0.0))
        lookup.lift(Detections(1.0, 1, "blob", items))

    chain_ms = median_ms(chain, args.repeats)
    out["pipeline_ms"] = chain_ms
    out["pipeline_hz"] = round(1e3 / chain_ms, 1)
    return out


TRACKING_SCENARIOS = {
    # thesis 4.2: the blob detector's ~8.5 outliers per true detection fall anywhere on the wall
    "thesis": "1 true + 8 outliers drawn anywhere on the visible wall each frame, default tracker",
    # look-alikes that repeat (screw holes, dark dots): tracks of their own, up to max_tracks (4)
    "distractors": "1 true + 8 look-alikes at fixed spots, default tracker (max_tracks 4)",
    # the heaviest case: every detection confirms a track of its own each frame
    "all_tracked": "1 true + 8 look-alikes at fixed spots, max_tracks 16: 9 track updates per frame",
}


def tracking_run(
    scenario: str, seconds: float, update: str | None, seed: int, core: Any = None
) -> dict[str, Any]:
    """One scenario; `core` is the module with TargetTracker and TrackerConfig (default: this tree's)."""
    import math

    import numpy as np

    from flightd.control.limits import Limits
    from flightd.control.policies import PoliciesConfig
    from flightd.mission.controller import MissionController
    from flightd.mission.core import MissionCommand, MissionCommandKind, MissionConfig
    from flightd.msgs import Detections3D, Odometry, TargetPoint, WallPlane
    from flightd.perception.extrinsics import RigExtrinsics, apply_T, inv_T

    if core is None:
        import flightd.tracking.core as core
    TargetTracker, TrackerConfig = core.TargetTracker, core.TrackerConfig

    rng = np.random.default_rng(seed)
    rig = RigExtrinsics()
    T_bc = rig.T_body_cam(0.0)
    T_cb = inv_T(T_bc)
    kw: dict[str, Any] = {"update": update} if update else {}
    if scenario == "all_tracked":
        kw["max_tracks"] = 16
    cfg = TrackerConfig(**kw)
    tracker = TargetTracker(cfg)
    hole_w = np.array([1.5, 0.0, -1.5])
    fixed_outliers_w = np.column_stack(
        [np.full(8, 1.5), rng.uniform(-0.8, 0.8, 8), -1.5 + rng.uniform(-0.6, 0.6, 8)]
    )
    odom_us: list[float] = []
    detect_us: list[float] = []
    mission_us: list[float] = []
    ctrl = MissionController(MissionConfig(), PoliciesConfig(), rig, Limits(3.0, 1.0, math.radians(30), 10.0))
    n = int(seconds * 200)
    fid = 0
    for k in range(n):
        t = k / 200.0
        p = (0.05 * math.sin(0.7 * t), 0.05 * math.sin(0.5 * t), -1.5 + 0.03 * math.sin(0.9 * t))
        odo = Odometry(t, p, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        t0 = time.perf_counter()
        tracker.on_odometry(odo)
        est = tracker.predict(t)
        odom_us.append((time.perf_counter() - t0) * 1e6)
        if k % 20 == 0:
            if scenario == "thesis":
                outliers_w = np.column_stack(
                    [np.full(8, 1.5), rng.uniform(-0.75, 0.75, 8), -1.5 + rng.uniform(-0.75, 0.75, 8)]
                )
            else:
                outliers_w = fixed_outliers_w
            pts = []
            for q in (hole_w + rng.normal(0, 0.005, 3), *outliers_w):
                pc = apply_T(T_cb, q - np.asarray(p))
                pts.append(TargetPoint(tuple(pc.tolist()), True, 0.0, 0.0, 1.0))
            dets = Detections3D(t, fid, tuple(pts))
            t0 = time.perf_counter()
            tracker.on_detections(dets, T_bc)
            detect_us.append((time.perf_counter() - t0) * 1e6)
            fid += 1
            ctrl.on_plane(WallPlane(t, (0.0, 0.0, -1.0), 1.5 - 0.45 - p[0], 0.9, True), 0.0)
        if k % 4 == 0:
            cmds = (MissionCommand(MissionCommandKind.ENGAGE),) if k == 0 else ()
            t0 = time.perf_counter()
            ctrl.step(t, odo, est, 0.0, 0.0, True, cmds)
            mission_us.append((time.perf_counter() - t0) * 1e6)
    st = tracker.status()
    return {
        "update": cfg.update,
        "odom_us": round(statistics.median(odom_us), 2),
        "detect_us": round(statistics.median(detect_us), 2),
        "max_call_us": round(max(max(odom_us), max(detect_us)), 1),
        "odom_mean_us": round(statistics.fmean(odom_us), 2),
        "detect_mean_us": round(statistics.fmean(detect_us), 2),
        "odom_p99_us": round(float(np.percentile(odom_us, 99)), 2),
        "detect_p99_us": round(float(np.percentile(detect_us, 99)), 2),
        "mission_us": round(statistics.median(mission_us), 1),
        "odometry_samples": len(odom_us),
        "detection_batches": len(detect_us),
        "tracks": st.tracks,
        "selected_error_m": round(math.dist(est.p_world_ned_m, hole_w.tolist()), 4) if est.valid else None,
    }


def tracker_core_at(ref: str) -> Any:
    """flightd/tracking/core.py as it was at git `ref`, imported as a module of its own."""
    import importlib.util
    import subprocess

    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{ref}:flightd/tracking/core.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp(prefix="bench-baseline-")) / "tracking_core_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("tracking_core_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


TRACKING_FIGURES = ("odom_us", "detect_us", "detect_mean_us", "max_call_us")


def tracking(args: argparse.Namespace) -> dict[str, Any]:
    """The floor scenario's figures at the top level (thesis), every scenario under `scenarios`.
    With --baseline REF each scenario runs REF's tracker and this one alternately, `--pairs` times,
    and reports both medians and the median of the per-pair ratios (side by side in one process)."""
    from tqdm import tqdm

    names = list(TRACKING_SCENARIOS) if args.scenario == "all" else [args.scenario]
    if not args.baseline:
        runs = {
            name: tracking_run(name, args.seconds, args.update, args.seed)
            for name in tqdm(names, disable=args.json)
        }
        head = runs.get("thesis", runs[names[0]])
        return {"scenario": "thesis" if "thesis" in runs else names[0], **head, "scenarios": runs}
    base = tracker_core_at(args.baseline)
    out: dict[str, Any] = {"baseline": args.baseline, "pairs": args.pairs, "scenarios": {}}
    for name in tqdm(names, disable=args.json):
        pairs = [
            (
                tracking_run(name, args.seconds, args.update, args.seed, base),
                tracking_run(name, args.seconds, args.update, args.seed),
            )
            for _ in range(args.pairs)
        ]
        out["scenarios"][name] = {
            "baseline": {k: round(statistics.median(b[k] for b, _ in pairs), 1) for k in TRACKING_FIGURES},
            "current": {k: round(statistics.median(c[k] for _, c in pairs), 1) for k in TRACKING_FIGURES},
            "ratio": {
                k: round(statistics.median(b[k] / c[k] for b, c in pairs), 1) for k in TRACKING_FIGURES
            },
        }
    return out


LATENCY_SCENARIO = "profiles/scenarios/peg_insertion.yaml"
LATENCY_PROFILE = "profiles/sitl_mission.yaml"
LATENCY_STAGES = (
    "received",
    "queue",
    "dispatch",
    "detect",
    "detect_wait",
    "lift",
    "track",
    "tick",
    "control",
    "send",
    "total",
    "daemon",
)


def _spinners(n: int) -> list[Any]:
    """N busy processes (background CPU load); the caller kills them."""
    import subprocess

    return [
        subprocess.Popen(
            [sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL
        )
        for _ in range(n)
    ]


async def latency_run(
    detector: str, load: int, seconds: float, seed: int, overrides: tuple[str, ...] = ()
) -> dict[str, Any]:
    """One SITL mission for `seconds`; the daemon's latency summary and a few counters."""
    import asyncio
    import os

    from flightd.console import OperatorClient
    from flightd.harness import SitlPorts, start_daemon, start_sim

    load_before = os.getloadavg()[0]
    spinners = _spinners(load)
    sim = daemon = None
    try:
        ports = SitlPorts.pick()
        sim = await start_sim(ports, scenario=LATENCY_SCENARIO, seed=seed, extra=("--sensor-port", "0"))
        sensor_port = sim.find("sim ready")[0]["sensor_port"]
        daemon = await start_daemon(
            ports,
            profile=LATENCY_PROFILE,
            overrides=(f"sensors.sim_port={sensor_port}", f"perception.detector.type={detector}", *overrides),
        )
        await asyncio.sleep(seconds)
        client = OperatorClient(f"udpout:127.0.0.1:{ports.operator}")
        await client.open()
        try:
            if not await client.find_daemon(10.0):
                raise RuntimeError("the daemon's operator link did not answer")
            top, err = await client.introspect("top", 10.0)
            perception, _ = await client.introspect("perception", 10.0)
            mission, _ = await client.introspect("mission", 10.0)
        finally:
            await client.close()
        if top is None:
            raise RuntimeError(f"top: {err}")
    finally:
        for p in spinners:
            p.kill()
        for p in spinners:
            p.wait()
        if daemon is not None:
            await daemon.stop()
        if sim is not None:
            await sim.stop()
    topics = {r["name"]: r for r in top.get("topics", [])}
    lat = top["latency"]
    states = [e.get("state") for e in daemon.find("mission state")] if daemon is not None else []
    return {
        "detector": detector,
        "load": load,
        "overrides": list(overrides),
        "frames": lat["traces"],
        "stages": lat["stages"],
        # the same per search kind (full frame, window, ...: FrameTrace.search); {} before it existed
        "by_search": lat.get("by_search", {}),
        "detector_window": {
            k: (perception or {}).get("detector", {}).get(k)
            for k in ("window_frames", "window_misses", "rest_frames")
        },
        "window_plans": (perception or {}).get("window"),
        "camera_rate_hz": topics.get("camera", {}).get("rate_hz"),
        "camera_dropped": topics.get("camera", {}).get("dropped"),
        "frame_trace_dropped": topics.get("frame_trace", {}).get("dropped"),
        "detector_p50_ms": round((perception or {}).get("detector", {}).get("latency_p50_ms", math.nan), 2),
        "mission_states": states,
        "mission_state": (mission or {}).get("state"),
        # the machine's 1-min load average before the run (other work on it) and at its end
        "loadavg_before": round(load_before, 2),
        "loadavg_after": round(os.getloadavg()[0], 2),
    }


def _tree_at(ref: str) -> Path:
    """REF's files in a temporary folder (git archive: no worktree, nothing in the repository changes)."""
    import subprocess

    out = Path(tempfile.mkdtemp(prefix="flightd-baseline-"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def _baseline_run(
    tree: Path, detector: str, load: int, args: argparse.Namespace, seed: int
) -> dict[str, Any]:
    import os
    import subprocess

    cmd = [
        sys.executable,
        str(tree / "tools" / "bench.py"),
        "latency",
        "--json",
        "--seconds",
        str(args.seconds),
    ]
    cmd += ["--load", str(load), "--detector", detector, "--seed", str(seed)]
    for o in args.overrides:
        cmd += ["--set", o]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"baseline run failed: {done.stderr.strip().splitlines()[-1:]}")
    run: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])["runs"][0]
    return run


def latency(args: argparse.Namespace) -> dict[str, Any]:
    import asyncio
    import os

    variants: list[tuple[str, tuple[str, ...]]] = [("", tuple(args.overrides))]
    for v in args.variant:
        name, _, sets = v.partition("=")
        variants.append((name, (*args.overrides, *(x for x in sets.split(",") if x))))
    if args.variant:
        variants[0] = ("base", variants[0][1])
    tree = None
    if args.baseline:
        tree = _tree_at(args.baseline)
        variants = [("current", variants[0][1])]
    runs: list[dict[str, Any]] = []
    for r in range(args.runs):
        for detector in args.detector or ["blob"]:
            for load in args.load or [0]:
                todo: list[tuple[str, Any]] = [(name, overrides) for name, overrides in variants]
                if tree is not None:  # alternate which goes first: a drift in the machine hits both alike
                    todo.insert(0 if r % 2 == 0 else 1, ("baseline", None))
                for name, overrides in todo:
                    if overrides is None:
                        assert tree is not None
                        res = _baseline_run(tree, detector, load, args, args.seed + r)
                    else:
                        res = asyncio.run(latency_run(detector, load, args.seconds, args.seed + r, overrides))
                    res["variant"] = name
                    res["run"] = r
                    runs.append(res)
                    if not args.json:
                        tot = res["stages"]["total"]
                        print(
                            f"run {r} {name or '-'} {detector} load {load}: {res['frames']} frames, total "
                            f"p50 {tot['p50_ms']} p99 {tot['p99_ms']} max {tot['max_ms']} ms",
                            file=sys.stderr,
                            flush=True,
                        )
    summary = []
    keys = sorted({(r["variant"], r["detector"], r["load"]) for r in runs}, key=lambda k: (k[1], k[2], k[0]))
    for variant, detector, load in keys:
        mine = [r for r in runs if (r["variant"], r["detector"], r["load"]) == (variant, detector, load)]
        row: dict[str, Any] = {"variant": variant, "detector": detector, "load": load, "runs": len(mine)}
        for stage in LATENCY_STAGES:
            for q in ("p50_ms", "p99_ms", "max_ms"):
                xs = [r["stages"][stage][q] for r in mine if r["stages"].get(stage, {}).get(q) is not None]
                row[f"{stage}_{q}"] = round(statistics.median(xs), 2) if xs else None
        row["frames"] = sum(r["frames"] for r in mine)
        searches = sorted({k for r in mine for k in r.get("by_search", {})})
        row["by_search"] = {}
        for search in searches:
            per: dict[str, Any] = {}
            for stage in ("detect", "daemon", "total"):
                for q in ("p50_ms", "p99_ms"):
                    xs = [
                        r["by_search"][search][stage][q]
                        for r in mine
                        if r["by_search"].get(search, {}).get(stage, {}).get(q) is not None
                    ]
                    per[f"{stage}_{q}"] = round(statistics.median(xs), 2) if xs else None
            per["frames"] = sum(r["by_search"].get(search, {}).get("total", {}).get("n", 0) for r in mine)
            row["by_search"][search] = per
        row["loadavg"] = [r.get("loadavg_before") for r in mine] + [r.get("loadavg_after") for r in mine]
        summary.append(row)
    return {
        "bench": "latency",
        "baseline": args.baseline,
        "cpus": os.cpu_count(),
        "seconds": args.seconds,
        "profile": LATENCY_PROFILE,
        "scenario": LATENCY_SCENARIO,
        "summary": summary,
        "runs": runs,
    }


def latency_table(res: dict[str, Any]) -> str:
    lines = []
    for row in res["summary"]:
        lines.append(
            f"{row['variant'] or '-'} {row['detector']} load {row['load']} "
            f"({row['runs']} runs, {row['frames']} frames): medians over runs, ms"
        )
        lines.append(f"  {'STAGE':<12} {'P50':>8} {'P99':>8} {'MAX':>8}")
        for stage in LATENCY_STAGES:
            cells = [row[f"{stage}_{q}"] for q in ("p50_ms", "p99_ms", "max_ms")]
            lines.append(
                f"  {stage:<12} " + " ".join("       -" if c is None else f"{c:8.2f}" for c in cells)
            )
        for search, per in row.get("by_search", {}).items():
            for stage in ("detect", "daemon", "total"):
                cells = [per[f"{stage}_{q}"] for q in ("p50_ms", "p99_ms")]
                label = f"{stage}[{search}]"
                lines.append(
                    f"  {label:<22} "
                    + " ".join("       -" if c is None else f"{c:8.2f}" for c in cells)
                    + f"   ({per['frames']} frames)"
                )
        lines.append(f"  load average before/after each run: {row.get('loadavg')}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("loop", "link"):
        sys.argv = [f"bench_{argv[0]}.py", *argv[1:]]
        runpy.run_path(str(ROOT / "tools" / f"bench_{argv[0]}.py"), run_name="__main__")
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("perception", "tracking", "latency", "loop", "link"))
    ap.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="tracking: simulated seconds (30); latency: wall seconds (60)",
    )
    ap.add_argument(
        "--load", type=int, action="append", help="latency: busy processes beside it (repeatable)"
    )
    ap.add_argument(
        "--detector", action="append", choices=("blob", "onnx"), help="latency: detector type (repeatable)"
    )
    ap.add_argument("--runs", type=int, default=1, help="latency: runs of each configuration")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="latency: daemon profile override"
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=KEY=VALUE,...",
        help="latency: also run with these overrides, interleaved with the base",
    )
    ap.add_argument("--update", default=None, help="tracking: update method (default: the profile default)")
    ap.add_argument(
        "--scenario", default="all", choices=("all", *TRACKING_SCENARIOS), help="tracking: detection stream"
    )
    ap.add_argument(
        "--baseline",
        default=None,
        help="tracking: also time the tracker of this git ref; latency: also run its code, run by run",
    )
    ap.add_argument("--pairs", type=int, default=3, help="tracking --baseline: alternating runs per scenario")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", default=None, help="ONNX detector to time (default: the shipped model)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from flightd.log import configure_logging

    configure_logging("warning")
    if args.what == "latency":
        args.seconds = 60.0 if args.seconds is None else args.seconds
        res = latency(args)
        print(json.dumps(res) if args.json else latency_table(res))
        return 0
    args.seconds = 30.0 if args.seconds is None else args.seconds
    res = tracking(args) if args.what == "tracking" else perception(args)
    if args.json:
        print(json.dumps(res))
    else:
        w = max(len(k) for k in res)
        for k, v in res.items():
            print(f"{k:<{w}}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
