"""GPS-denied path following in SITL: `flightd sim` (no GPS, position from the companion's vision
odometry) and `flightd run --profile profiles/sitl_gps_denied.yaml` (vision odometry on), flown as
two processes on loopback. Scores the TRUE trajectory (the simulator's truth log) against the
specified path: the plan's square at take-off altitude, placed at the true take-off point.

    .venv/bin/python tools/fly_gps_denied.py [--speed X] [--seed N] [--plot out/gps_denied.png] [--json]
    .venv/bin/python tools/fly_gps_denied.py --laps 5 --estimator learned --json   # ~5 min

--laps N flies the profile's square N times in a row (a longer GPS-denied flight: the odometry's
drift adds up); --estimator picks vision_odometry.estimator (classical or learned).

Prints max and mean deviation of the true position from the path while the square is flown (from
the first move's start to the land step), the vision-estimate error (autopilot estimate - truth),
the vision odometry counters and the simulator's fusion counters. Exit 0 when the flight finished.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flightd.config import load_profile  # noqa: E402
from flightd.harness import (  # noqa: E402
    GcsObserver,
    SitlPorts,
    read_truth,
    start_daemon,
    start_sim,
    watch_flight,
)

PROFILE = "profiles/sitl_gps_denied.yaml"
SCENARIO = "profiles/scenarios/gps_denied.yaml"
FLIGHT_TIMEOUT_S = 240.0  # wall seconds at speed 1 for the whole plan


def path_deviation_m(p: np.ndarray, wps: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 3) to the polyline (K, 3)."""
    best = np.full(len(p), np.inf)
    for a, b in itertools.pairwise(wps):
        ab = b - a
        L2 = float(ab @ ab)
        u = np.zeros(len(p)) if L2 < 1e-18 else np.clip((p - a) @ ab / L2, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + u[:, None] * ab), axis=1))
    return best


def planned_path(profile_path: str, start_ned_m: np.ndarray) -> tuple[np.ndarray, int, int]:
    """(waypoints of the move legs at take-off altitude, index of the first move, index of land)."""
    steps = load_profile(profile_path).control.plan
    p = start_ned_m.copy()
    wps: list[np.ndarray] = []
    first_move = land = -1
    for i, s in enumerate(steps):
        if s.action == "takeoff":
            p = p + np.array([0.0, 0.0, -s.altitude_m])
        elif s.action == "move":
            if first_move < 0:
                first_move = i
                wps.append(p.copy())
            p = p + np.asarray(s.offset_ned_m)
            wps.append(p.copy())
        elif s.action == "land" and land < 0:
            land = i
    if first_move < 0 or land < 0:
        raise ValueError(f"{profile_path}: the plan needs move steps and a land step")
    return np.array(wps), first_move, land


def laps_profile(profile_path: str, laps: int, folder: str) -> str:
    """A copy of the profile whose plan flies its move legs (with their holds) ``laps`` times."""
    import yaml

    doc = yaml.safe_load(Path(profile_path).read_text())
    steps = doc["control"]["plan"]
    actions = [s["action"] for s in steps]
    if "move" not in actions or "land" not in actions:
        raise ValueError(f"{profile_path}: the plan needs move steps and a land step")
    first, land = actions.index("move"), actions.index("land")
    doc["control"]["plan"] = steps[:first] + steps[first:land] * laps + steps[land:]
    out = Path(folder) / f"{Path(profile_path).stem}_x{laps}.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(out)


def score(truth: list[dict[str, Any]], steps_t: dict[int, float], profile_path: str) -> dict[str, Any]:
    t = np.array([r["t_s"] for r in truth])
    p = np.array([r["p_ned_m"] for r in truth])
    wps, first_move, land = planned_path(profile_path, p[0])
    t0, t1 = steps_t.get(first_move), steps_t.get(land)
    if t0 is None or t1 is None:
        return {"finished": False, "waypoints_m": wps.tolist()}
    sel = (t >= t0) & (t <= t1)
    dev = path_deviation_m(p[sel], wps)
    out: dict[str, Any] = {
        "finished": True,
        "path_max_dev_m": round(float(dev.max()), 4),
        "path_mean_dev_m": round(float(dev.mean()), 4),
        "path_samples": int(sel.sum()),
        "square_s": round(t1 - t0, 2),
        "corner_error_m": [round(float(np.min(np.linalg.norm(p[sel] - w, axis=1))), 4) for w in wps],
        "waypoints_m": wps.round(4).tolist(),
    }
    est = [
        (r["t_s"], r["est_p_ned_m"], r["p_ned_m"])
        for r in truth
        if "est_p_ned_m" in r and t0 <= r["t_s"] <= t1
    ]
    if est:
        err = np.linalg.norm(np.array([e[1] for e in est]) - np.array([e[2] for e in est]), axis=1)
        out["estimate_err_max_m"] = round(float(err.max()), 4)
        out["estimate_err_mean_m"] = round(float(err.mean()), 4)
    out["_t"], out["_p"], out["_sel"] = t, p, sel
    return out


def plot(result: dict[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wps = np.asarray(result["waypoints_m"])
    p, sel = result["_p"], result["_sel"]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(wps[:, 1], wps[:, 0], "k--", lw=1.5, label="specified path")
    ax.plot(p[:, 1], p[:, 0], color="0.7", lw=1, label="true trajectory (whole flight)")
    ax.plot(p[sel, 1], p[sel, 0], "C0", lw=1.5, label="true trajectory (square)")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_title(
        f"GPS-denied (vision odometry) path following\nmax dev {100 * result['path_max_dev_m']:.1f} cm, "
        f"mean {100 * result['path_mean_dev_m']:.1f} cm"
    )
    ax.legend(loc="best", fontsize=8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _keep_logs(where: Path, lines: dict[str, list[str]], truth: list[dict[str, Any]]) -> None:
    where.mkdir(parents=True, exist_ok=True)
    for name, text in lines.items():
        (where / f"{name}.log").write_text("\n".join(text) + "\n")
    (where / "truth.jsonl").write_text("".join(json.dumps(r) + "\n" for r in truth))


async def fly(
    speed: float,
    seed: int,
    profile: str,
    scenario: str,
    quiet: bool,
    logs: str | None = None,
    *,
    laps: int = 1,
    estimator: str | None = None,
) -> dict[str, Any]:
    ports = SitlPorts.pick()
    with tempfile.TemporaryDirectory(prefix="gps-denied-") as tmp:
        if laps > 1:
            profile = laps_profile(profile, laps, tmp)
        overrides = [] if estimator is None else [f"vision_odometry.estimator={estimator}"]
        truth_path = str(Path(tmp) / "truth.jsonl")
        sim = await start_sim(
            ports, scenario=scenario, speed=speed, seed=seed, truth_log=truth_path, extra=("--vo-port", "0")
        )
        vo_port = sim.find("sim ready")[0]["vo_port"]
        gcs = GcsObserver(ports.gcs)
        await gcs.start()
        daemon = await start_daemon(
            ports, profile=profile, overrides=(f"vision_odometry.sim_port={vo_port}", *overrides)
        )
        t0 = time.monotonic()
        seen = 0

        def progress() -> None:
            nonlocal seen
            for e in daemon.find("plan step")[seen:]:
                if not quiet:
                    print(
                        f"[{time.monotonic() - t0:6.1f}s] plan step {e.get('index')}: {e.get('name')}",
                        flush=True,
                    )
            seen = len(daemon.find("plan step"))

        try:
            timeout = FLIGHT_TIMEOUT_S * (1.0 + 0.8 * (laps - 1)) / max(1.0, speed)
            reason = await watch_flight(daemon, gcs, timeout, progress, poll_s=0.2)
        finally:
            await daemon.stop()
            await gcs.close()
            await sim.stop()
        truth = read_truth(truth_path)
        if logs:
            _keep_logs(Path(logs), {p.name: p.lines for p in (sim, daemon)}, truth)
        steps_t = {int(e["index"]): float(e["t_s"]) for e in daemon.find("plan step")}
        result: dict[str, Any] = score(truth, steps_t, profile) if truth else {"finished": False}
        result["estimator"] = estimator or load_profile(profile).vision_odometry.estimator
    result["laps"] = laps
    vo = daemon.find("vision odometry")
    stopped = sim.find("sim stopped")
    result["vision_odometry"] = vo[-1] if vo else None
    result["sim_vision"] = stopped[0]["status"].get("vision") if stopped else None
    result["sim_rx_odometry"] = stopped[0]["status"]["rx"].get("ODOMETRY") if stopped else None
    result["sim_report"] = (
        {k: stopped[0].get(k) for k in ("real_time_factor", "slowed_s")} if stopped else None
    )
    result["wall_s"] = round(time.monotonic() - t0, 1)
    result["why_not_finished"] = reason or None
    result["finished"] = bool(result.get("finished")) and not reason
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speed", type=float, default=1.0, help="sim speed (1 = real time)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--profile", default=PROFILE)
    ap.add_argument("--scenario", default=SCENARIO)
    ap.add_argument(
        "--plot", default="out/gps_denied.png", help="PNG of path vs flown (top view); '' for none"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--laps", type=int, default=1, help="fly the square this many times")
    ap.add_argument("--estimator", choices=("classical", "learned"), help="vision_odometry.estimator")
    ap.add_argument(
        "--logs", default=None, metavar="DIR", help="keep the sim and daemon logs and the truth log here"
    )
    args = ap.parse_args(argv)
    result = asyncio.run(
        fly(
            args.speed,
            args.seed,
            args.profile,
            args.scenario,
            quiet=args.json,
            logs=args.logs,
            laps=args.laps,
            estimator=args.estimator,
        )
    )
    if args.plot and result.get("finished"):
        plot(result, args.plot)
        result["plot"] = args.plot
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(public))
    else:
        for k, v in public.items():
            print(f"{k:22s} {v}")
    ok = result.get("finished") and all(math.isfinite(result.get(k, math.nan)) for k in ("path_max_dev_m",))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
