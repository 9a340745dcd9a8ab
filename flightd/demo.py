"""`flightd demo`: the main job, end to end in simulation.

Starts `flightd sim` and `flightd run` as separate processes on free loopback ports, lets the
daemon fly its plan (until the peg-insertion mission exists: take off, hold, move 1 m north, 1 m
east, back, land), watches as a ground station, and reports what happened from the simulator's
ground truth: the timeline, how far the true vehicle was from each hold point, and whether the
plan finished with the vehicle landed and disarmed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from flightd.harness import GcsObserver, SitlPorts, read_truth, start_daemon, start_sim

DEMO_TIMEOUT_S = 240.0  # wall-clock cap on one run at speed 1
HOLD_SETTLE_S = 1.0  # ignore the first second of a hold: the vehicle is still arriving
HOLD_ERROR_LIMIT_M = 0.10  # a hold farther than this from its point fails the run


async def one_run(seed: int, speed: float, scenario: str | None, profile: str, quiet: bool) -> dict[str, Any]:
    ports = SitlPorts.pick()
    tmp = tempfile.mkdtemp(prefix="flightd-demo-")
    truth_path = str(Path(tmp) / "truth.jsonl")
    t0 = time.monotonic()
    sim = await start_sim(ports, scenario=scenario, speed=speed, seed=seed, truth_log=truth_path)
    gcs = GcsObserver(ports.gcs)
    await gcs.start()
    daemon = await start_daemon(ports, profile=profile)
    result: dict[str, Any] = {"seed": seed, "speed": speed}
    reason = ""
    try:

        def say(msg: str) -> None:
            if not quiet:
                print(f"[{time.monotonic() - t0:6.1f}s] {msg}", flush=True)

        say(f"sim up (offboard port {ports.offboard}, gcs port {ports.gcs}); daemon starting")
        seen: set[int] = set()
        deadline = time.monotonic() + DEMO_TIMEOUT_S / max(1.0, speed)
        while time.monotonic() < deadline:
            for i, e in enumerate(daemon.events):
                if i in seen:
                    continue
                seen.add(i)
                ev = e.get("event")
                if ev in (
                    "control state",
                    "plan step",
                    "autopilot connected",
                    "autopilot request accepted",
                    "autopilot link lost",
                    "odometry streaming",
                ):
                    detail = {
                        k: v for k, v in e.items() if k not in ("event", "timestamp", "level", "component")
                    }
                    say(f"daemon: {ev} {detail}")
            done = daemon.find("control state")
            if any(d.get("mode") == "done" for d in done) and not gcs.armed and gcs.heartbeats > 0:
                break
            if any(d.get("mode") == "hold" for d in done):
                reason = next(d.get("reason", "") for d in done if d.get("mode") == "hold")
                break
            if daemon.proc.returncode is not None:
                reason = f"daemon exited with {daemon.proc.returncode}"
                break
            await asyncio.sleep(0.1)
        else:
            reason = f"timed out after {DEMO_TIMEOUT_S / max(1.0, speed):.0f}s (mode {gcs.mode})"
        say(f"vehicle: mode {gcs.mode}, armed {gcs.armed}")
    finally:
        rc_daemon = await daemon.stop()
        await gcs.close()
        rc_sim = await sim.stop()
    truth = read_truth(truth_path)
    steps = daemon.find("plan step")
    result.update(evaluate(truth, steps, gcs.estimate))
    result["wall_s"] = round(time.monotonic() - t0, 1)
    result["daemon_exit"] = rc_daemon
    result["sim_exit"] = rc_sim
    result["statustext"] = gcs.statustext[-10:]
    result["truth_log"] = truth_path
    finished = any(s.get("name") == "land" for s in steps) and not reason
    worst = result.get("max_hold_error_m")
    if finished and worst is not None and worst > HOLD_ERROR_LIMIT_M:
        reason = f"hold error {worst:.3f} m above {HOLD_ERROR_LIMIT_M} m"
    if finished and not result.get("landed_disarmed"):
        reason = reason or "plan finished but the vehicle did not land and disarm"
    result["success"] = finished and not reason
    if reason:
        result["reason"] = reason
    return result


def evaluate(
    truth: list[dict[str, Any]],
    steps: list[dict[str, Any]],
    estimate: list[tuple[float, tuple[float, float, float]]] | None = None,
) -> dict[str, Any]:
    """Per hold step, after HOLD_SETTLE_S: the true vehicle's distance from the hold point (what
    matters), and the autopilot estimate's distance (what the controller sees; the difference is the
    estimator's drift)."""
    holds: list[dict[str, Any]] = []
    for i, s in enumerate(steps):
        if not str(s.get("name", "")).startswith("hold"):
            continue
        t_start = float(s["t_s"]) + HOLD_SETTLE_S
        t_end = float(steps[i + 1]["t_s"]) if i + 1 < len(steps) else t_start
        ref = s["ref_p_ned_m"]
        errs = [math.dist(r["p_ned_m"], ref) for r in truth if t_start <= r["t_s"] <= t_end]
        est = [math.dist(p, ref) for t, p in (estimate or []) if t_start <= t <= t_end]
        if errs:
            holds.append(
                {
                    "est_mean_error_m": round(statistics.fmean(est), 4) if est else None,
                    "step": s["name"],
                    "index": s["index"],
                    "ref_p_ned_m": ref,
                    "mean_error_m": round(statistics.fmean(errs), 4),
                    "max_error_m": round(max(errs), 4),
                    "samples": len(errs),
                }
            )
    out: dict[str, Any] = {"holds": holds}
    if holds:
        out["max_hold_error_m"] = max(h["max_error_m"] for h in holds)
        out["mean_hold_error_m"] = round(statistics.fmean(h["mean_error_m"] for h in holds), 4)
    if truth:
        last = truth[-1]
        out["final_p_ned_m"] = [round(c, 3) for c in last["p_ned_m"]]
        out["landed_disarmed"] = (not last.get("armed", True)) and abs(last["p_ned_m"][2]) < 0.05
        out["flight_time_s"] = round(sum(1 for r in truth if r.get("armed")) / 20.0, 1)  # truth log at 20 Hz
    return out


def plot(results: list[dict[str, Any]], truth_paths: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    for tp, res in zip(truth_paths, results, strict=True):
        rows = read_truth(tp)
        if not rows:
            continue
        t = [r["t_s"] for r in rows]
        ax[0].plot(
            [r["p_ned_m"][1] for r in rows], [r["p_ned_m"][0] for r in rows], label=f"seed {res['seed']}"
        )
        for k, lab in ((0, "north"), (1, "east"), (2, "down")):
            ax[1].plot(t, [r["p_ned_m"][k] for r in rows], label=lab)
        for h in res.get("holds", []):
            ax[0].plot(h["ref_p_ned_m"][1], h["ref_p_ned_m"][0], "kx")
    ax[0].set_xlabel("east [m]")
    ax[0].set_ylabel("north [m]")
    ax[0].set_title("true track (x: hold points)")
    ax[0].axis("equal")
    ax[1].set_xlabel("sim time [s]")
    ax[1].set_ylabel("position [m]")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="flightd demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", help="simulator scenario YAML (default: the simulator's built-in)")
    ap.add_argument("--profile", default="profiles/sitl.yaml")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--speed", type=float, default=1.0, help="simulation speed-up (2 = twice real time)")
    ap.add_argument("--json", action="store_true", help="one JSON object per run on stdout")
    ap.add_argument("--plot", metavar="FILE.png")
    args = ap.parse_args(argv)

    results: list[dict[str, Any]] = []
    for k in range(args.runs):
        res = asyncio.run(one_run(args.seed + k, args.speed, args.scenario, args.profile, quiet=args.json))
        results.append(res)
        if args.json:
            print(json.dumps(res), flush=True)
        else:
            print_summary(res)
    if args.plot:
        plot(results, [r["truth_log"] for r in results], args.plot)
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0 if all(r["success"] for r in results) else 1


def print_summary(res: dict[str, Any]) -> None:
    print()
    print(
        f"run seed={res['seed']}  success={res['success']}  wall={res['wall_s']}s"
        + (f"  reason: {res['reason']}" if res.get("reason") else "")
    )
    print(
        f"  {'hold step':<12} {'hold point NED [m]':<24} {'true mean [m]':>13} {'true max [m]':>12} "
        f"{'estimate mean [m]':>17}"
    )
    for h in res.get("holds", []):
        ref = ", ".join(f"{c:+.2f}" for c in h["ref_p_ned_m"])
        est = h.get("est_mean_error_m")
        est_s = f"{est:>17.3f}" if est is not None else f"{'-':>17}"
        print(f"  {h['step']:<12} {ref:<24} {h['mean_error_m']:>13.3f} {h['max_error_m']:>12.3f} {est_s}")
    print(
        f"  final position {res.get('final_p_ned_m')}  landed & disarmed: {res.get('landed_disarmed')}"
        f"  flight time {res.get('flight_time_s')} s"
    )
    sys.stdout.flush()
