"""`flightd demo`: the main job, the peg-insertion mission end to end in simulation.

Starts `flightd sim` (rendering RGB + ToF, simulating the tip touching the wall) and `flightd run`
as separate processes on free loopback ports. The daemon takes off, flies the mission (ACQUIRE the
8 mm hole, ALIGN at the standoff, APPROACH, CONTACT, HOLD >= 10 s, RETREAT) and lands; a ground
station watches. Each run is scored from the simulator's ground truth: whether the tip sat in the
hole for 10 s, its error in the wall plane, the time to contact, aborts and the tracker's error.
`--json` prints one JSON object per run; `--plot` draws the trajectory, tip error and states.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flightd.cli import OneLineParser, refuse
from flightd.harness import (
    GcsObserver,
    SitlPorts,
    lockstep_port,
    read_truth,
    relay_mission_states,
    start_daemon,
    start_load,
    start_sim,
    watch_flight,
)

DEMO_TIMEOUT_S = 420.0  # cap on one run: wall seconds at speed 1; in lockstep, sim seconds
LOCKSTEP_WALL_LIMIT_S = 3600.0  # lockstep: a guard only (a busy machine slows sim time down)
ABORT_GIVE_UP_S = 10.0  # an aborted mission hovering this long (nobody re-engages): the run has failed
CONTACT_HOLD_S = 10.0  # the tip seated in the hole this long is a success (thesis 4.3)
DEFAULT_SCENARIO = "profiles/scenarios/peg_insertion.yaml"
DEFAULT_PROFILE = "profiles/sitl_mission.yaml"
MAX_LOAD = 64  # --load: more spinners than this only measure the scheduler


MISSION_EVENTS = (
    "control state",
    "plan step",
    "mission state",
    "autopilot connected",
    "autopilot link lost",
    "mission command refused",
)
NEAR_M = 1.0  # tracker error "within 1 m" of the camera
FAR_BAND_M = (2.5, 3.5)  # and "at 3 m"
# An estimate this close to the true hole is following it, else a distractor: look-alikes lie >= 6.5 cm
# from the hole centre (>= 5 cm from its 3 cm block), the tracker errs by 1-2 cm.
ON_TARGET_M = 0.05


class ChildFailed(Exception):
    """The simulator or the daemon refused to start: the message ends with its own last line."""


def check_inputs(
    profile: str,
    scenario: str | None,
    overrides: Sequence[str],
    faults: str | None = None,
    sim_overrides: Sequence[str] = (),
) -> None:
    """The daemon's and the simulator's loaders on the demo's inputs, before either starts:
    ConfigError with their one line. Relative paths are the children's: from the repository."""
    from flightd.cli import _parse_set
    from flightd.config import load_profile
    from flightd.harness import REPO_ROOT
    from flightd.sim.scenario import load_scenario

    load_profile(REPO_ROOT / profile, _parse_set(list(overrides)))
    load_scenario(
        REPO_ROOT / scenario if scenario else None,
        faults=REPO_ROOT / faults if faults else None,
        overrides=_parse_set(list(sim_overrides)),
    )


SIM_KEYS = ("faults",)  # --set keys under these go to the simulator's scenario, the rest to the daemon


def split_overrides(overrides: Sequence[str]) -> tuple[list[str], list[str]]:
    """(daemon profile overrides, simulator scenario overrides) of the demo's --set items."""
    sim = [o for o in overrides if o.partition("=")[0].split(".")[0] in SIM_KEYS]
    return [o for o in overrides if o not in sim], sim


def _last_line(lines: Sequence[str]) -> str:
    return next((x for x in reversed(lines) if x.strip()), "(no output)")


async def one_run(
    seed: int,
    speed: float,
    scenario: str | None,
    profile: str,
    quiet: bool,
    overrides: Sequence[str] = (),
    *,
    load: int = 0,
    faults: str | None = None,
    sim_overrides: Sequence[str] = (),
    lockstep: bool = False,
) -> dict[str, Any]:
    """One flight, scored. `load` busy CPU spinners run beside the simulator and the daemon from
    before the simulator starts until both have stopped, whatever ends the run. `faults` (a faults
    file) and `sim_overrides` (scenario --set, e.g. faults.camera_drop_fraction=0.3) go to the
    simulator, which injects the faults; the result says what it injected (faults_injected)."""
    ports = SitlPorts.pick()
    tmp = tempfile.mkdtemp(prefix="flightd-demo-")
    truth_path = str(Path(tmp) / "truth.jsonl")
    t0 = time.monotonic()
    spinners = await start_load(load)
    try:
        sim_args = [*(("--faults", faults) if faults else ()), *(f"--set={o}" for o in sim_overrides)]
        result = await _fly(
            seed, speed, scenario, profile, quiet, overrides, ports, truth_path, t0, sim_args, lockstep
        )
        if faults or sim_overrides:
            result["faults"] = faults
            result["sim_overrides"] = list(sim_overrides)
        cpu = [c for p in spinners if (c := p.cpu_s()) is not None]
        load_wall_s = time.monotonic() - t0
    finally:
        for p in spinners:
            await p.stop(signal.SIGKILL)
        ports.release()  # both children have stopped: nothing of this flight holds them
    result["load"] = load
    if load:
        result["load_avg_1m"] = round(os.getloadavg()[0], 2)
        # the share of one core each spinner got: what the load took from the simulator and daemon
        result["load_cpu_share"] = round(statistics.fmean(cpu) / load_wall_s, 3) if cpu else None
    return result


async def _fly(
    seed: int,
    speed: float,
    scenario: str | None,
    profile: str,
    quiet: bool,
    overrides: Sequence[str],
    ports: SitlPorts,
    truth_path: str,
    t0: float,
    sim_args: Sequence[str] = (),
    lockstep: bool = False,
) -> dict[str, Any]:
    # In lockstep the run's time limit is sim time (the machine's pace does not count).
    limit = ("--duration", str(DEMO_TIMEOUT_S)) if lockstep else ()
    try:
        sim = await start_sim(
            ports,
            scenario=scenario,
            speed=speed,
            seed=seed,
            truth_log=truth_path,
            extra=("--sensor-port", "0", "--control-port", "0", *limit, *sim_args),
            lockstep=lockstep,
        )
    except TimeoutError as e:  # it exited or hung before "sim ready"; the message ends with its output
        raise ChildFailed(f"simulator did not start: {_last_line(str(e).splitlines())}") from None
    ready = sim.find("sim ready")[0]
    sensor_port = ready["sensor_port"]
    gcs = GcsObserver(ports.gcs)
    try:
        await gcs.start()
        daemon = await start_daemon(
            ports,
            profile=profile,
            overrides=(f"sensors.sim_port={sensor_port}", *overrides),
            lockstep_port=lockstep_port(sim) if lockstep else 0,
        )
    except BaseException:
        await sim.stop()
        raise
    # faults that start on a mission state need the simulator to hear of it
    relay = asyncio.create_task(relay_mission_states(daemon, ready["control_port"]), name="mission relay")
    result: dict[str, Any] = {
        "seed": seed,
        "speed": speed,
        "scenario": scenario or "built-in",
        "profile": profile,
        "overrides": list(overrides),
        "lockstep": lockstep,
    }
    reason = ""
    try:

        def say(msg: str) -> None:
            if not quiet:
                print(f"[{time.monotonic() - t0:6.1f}s] {msg}", flush=True)

        say(f"sim up (offboard {ports.offboard}, gcs {ports.gcs}, sensors {sensor_port}); daemon starting")
        seen = 0
        abort_wall_s: float | None = None

        def progress() -> str | None:
            nonlocal seen, abort_wall_s
            for e in daemon.events[seen:]:
                if e.get("event") in MISSION_EVENTS:
                    detail = {
                        k: v for k, v in e.items() if k not in ("event", "timestamp", "level", "component")
                    }
                    say(f"daemon: {e.get('event')} {detail}")
            seen = len(daemon.events)
            if lockstep and sim.proc.returncode is not None:
                return f"timed out after {DEMO_TIMEOUT_S:.0f} s of sim time"
            aborts = [d for d in daemon.find("mission state") if d.get("state") in ("abort", "acquire")]
            if aborts and aborts[-1].get("state") == "abort" and not _gave_up_landing(aborts[-1]):
                abort_wall_s = abort_wall_s if abort_wall_s is not None else time.monotonic()
                if time.monotonic() - abort_wall_s > ABORT_GIVE_UP_S / max(1.0, speed):
                    return f"mission aborted: {aborts[-1].get('reason', '')}"
            else:
                abort_wall_s = None
            return None

        wall_limit_s = LOCKSTEP_WALL_LIMIT_S if lockstep else DEMO_TIMEOUT_S / max(1.0, speed)
        reason = await watch_flight(daemon, gcs, wall_limit_s, progress)
        say(f"vehicle: mode {gcs.mode}, armed {gcs.armed}")
    finally:
        relay.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await relay
        rc_daemon = await daemon.stop()
        await gcs.close()
        rc_sim = await sim.stop()
    if reason.startswith("daemon exited"):
        # The daemon's own last line says why (read to the end by stop()).
        reason = f"daemon exited with {rc_daemon}: {_last_line(daemon.lines)}"
        if rc_daemon == 2 and not daemon.find("autopilot connected"):
            raise ChildFailed(reason)  # start-up refused: nothing flew, nothing to score
    truth = read_truth(truth_path)
    result.update(evaluate(truth, daemon.find("mission state")))
    result["mission_timeline"] = [(e.get("t_s"), e.get("state")) for e in daemon.find("mission state")]
    result["wall_s"] = round(time.monotonic() - t0, 1)
    result["daemon_exit"] = rc_daemon
    result["sim_exit"] = rc_sim
    stopped = sim.find("sim stopped")
    if stopped:  # how the simulator kept up (under --load) and what its cameras delivered
        rep = stopped[-1]
        keys = ("speed", "real_time_factor", "sim_s", "wall_s", "slowed_s", "max_lag_s", "render_waits")
        result["sim_report"] = {k: rep[k] for k in (*keys, "lockstep", "sensors") if k in rep}
    injected = stopped[-1].get("faults") if stopped else None
    if injected:
        result["faults_injected"] = injected.get("injected", {})
        result["fault_windows"] = injected.get("windows", {})
    result["truth_log"] = truth_path
    if not reason and not result["success"]:
        reason = result.pop("why_not", "") or "mission did not hold the tip in the hole for 10 s"
    result.pop("why_not", None)
    if reason:
        result["success"] = False
        result["reason"] = reason
    return result


def _gave_up(e: dict[str, Any]) -> bool:
    return e.get("state") == "abort" and str(e.get("reason", "")).startswith("retries_exhausted")


def _gave_up_landing(e: dict[str, Any]) -> bool:
    """The mission gave up and the daemon lands: the flight ends by itself (no abort watchdog)."""
    return _gave_up(e) and str(e.get("reason", "")).endswith("landing")


def evaluate(truth: list[dict[str, Any]], mission: list[dict[str, Any]]) -> dict[str, Any]:
    """Score one run from the simulator's truth log and the daemon's mission transitions.

    success: the tip sat in the hole, touching, for >= CONTACT_HOLD_S without a break (truth);
    ee_error_mm: median true tip-to-hole-centre distance in the wall plane over that hold;
    time_to_contact_s: from the mission's ACQUIRE to its first CONTACT; aborts: transitions to ABORT;
    retries: automatic retries (RECOVER -> ACQUIRE); gave_up: the last retry failed too;
    target_choice(s): the reason of the (each) ALIGN transition: which target, chosen how; outcome:
    success, gave_up_landed, gave_up_holding, aborted or failed;
    tracker_error_cm: mean |estimate - truth| of the target in the body frame over the mission, from
    the LANDING_TARGET messages the daemon sent (the simulator pairs each with the true target).
    """
    out: dict[str, Any] = {}
    t_acquire = next((float(e["t_s"]) for e in mission if e.get("state") == "acquire"), None)
    t_contact = next((float(e["t_s"]) for e in mission if e.get("state") == "contact"), None)
    out["time_to_contact_s"] = (
        round(t_contact - t_acquire, 2) if t_acquire is not None and t_contact is not None else None
    )
    out["aborts"] = sum(1 for e in mission if e.get("state") == "abort")
    out["abort_reasons"] = [e.get("reason", "") for e in mission if e.get("state") == "abort"]
    out["mission_states"] = [e.get("state") for e in mission]
    out["retries"] = sum(
        1 for e in mission if e.get("from_state") == "recover" and e.get("state") == "acquire"
    )
    gave_up = [e for e in mission if _gave_up(e)]
    out["gave_up"] = bool(gave_up)
    # which target each attempt aligned on, and why (the tracker's reason, in the ALIGN transition)
    out["target_choices"] = [str(e.get("reason", "")) for e in mission if e.get("state") == "align"]
    out["target_choice"] = out["target_choices"][0] if out["target_choices"] else None
    # longest unbroken stretch of the tip seated in the hole
    best: list[dict[str, Any]] = []
    run: list[dict[str, Any]] = []
    for r in truth:
        if r.get("in_hole") and r.get("touching"):
            run.append(r)
            if len(run) > len(best):
                best = list(run)
        else:
            run = []
    hold_s = (best[-1]["t_s"] - best[0]["t_s"]) if len(best) > 1 else 0.0
    out["contact_hold_s"] = round(hold_s, 2)
    errs = [r["tip_lateral_error_m"] for r in best if r.get("tip_lateral_error_m") is not None]
    out["ee_error_mm"] = round(1000 * statistics.median(errs), 2) if errs else None
    if not best:
        lat = [r["tip_lateral_error_m"] for r in truth if r.get("touching") and r.get("tip_lateral_error_m")]
        if lat:
            out["ee_error_mm"] = round(1000 * statistics.median(lat), 2)
    # Over the mission only: before ACQUIRE the tracker may follow any hole-like spot it saw first.
    t_from = t_acquire if t_acquire is not None else math.inf
    pairs = [
        (r["target_est_body_m"], r["target_true_body_m"])
        for r in truth
        if r["t_s"] >= t_from
        and r.get("target_est_body_m") is not None
        and r.get("target_true_body_m") is not None
    ]
    # Estimation error while the tracker follows the hole; how often it follows something else (a
    # distractor) is reported apart, as the selection rate, so one does not hide the other.
    on_hole = [(e, t) for e, t in pairs if math.dist(e, t) <= ON_TARGET_M]
    out["target_selected_fraction"] = round(len(on_hole) / len(pairs), 3) if pairs else None
    errs_m = [math.dist(e, t) for e, t in on_hole]
    out["tracker_error_cm"] = round(100 * statistics.fmean(errs_m), 2) if errs_m else None
    # body-frame distance of the hole minus the 0.45 m from body origin to camera ~ camera range
    near = [math.dist(e, t) for e, t in on_hole if math.hypot(*t) <= NEAR_M + 0.45]
    far = [math.dist(e, t) for e, t in on_hole if FAR_BAND_M[0] <= math.hypot(*t) <= FAR_BAND_M[1]]
    out["tracker_error_near_cm"] = round(100 * statistics.fmean(near), 2) if near else None
    out["tracker_error_far_cm"] = round(100 * statistics.fmean(far), 2) if far else None
    out["tracker_samples"] = len(pairs)
    out["success"] = hold_s >= CONTACT_HOLD_S - 0.05
    if not out["success"]:
        if t_contact is None:
            out["why_not"] = "no contact"
        elif not best:
            out["why_not"] = "touched, but the tip never sat in the hole"
        else:
            out["why_not"] = f"tip in the hole for {hold_s:.1f} s only"
    if truth:
        last = truth[-1]
        out["landed_disarmed"] = (not last.get("armed", True)) and abs(last["p_ned_m"][2]) < 0.05
    landed = bool(out.get("landed_disarmed"))
    if out["success"]:
        out["outcome"] = "success"
    elif gave_up:
        out["outcome"] = "gave_up_landed" if landed else "gave_up_holding"
        then = "landed" if landed else "did not land"
        out["why_not"] = f"{gave_up[-1].get('reason', 'gave up')} ({then})"
    else:
        out["outcome"] = "aborted" if out["aborts"] else "failed"
    return out


def plot(results: list[dict[str, Any]], truth_paths: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    for tp, res in zip(truth_paths, results, strict=True):
        rows = read_truth(tp)
        if not rows:
            continue
        lab = f"seed {res['seed']}" + ("" if res["success"] else " (failed)")
        ax[0].plot([r["p_ned_m"][0] for r in rows], [-r["p_ned_m"][2] for r in rows], label=lab)
        t = [r["t_s"] for r in rows if r.get("tip_lateral_error_m") is not None]
        e = [1000 * r["tip_lateral_error_m"] for r in rows if r.get("tip_lateral_error_m") is not None]
        ax[1].semilogy(t, e, label=lab)
        seated = [r["t_s"] for r in rows if r.get("in_hole") and r.get("touching")]
        if seated:
            ax[1].axvspan(seated[0], seated[-1], alpha=0.1, color="green")
    ax[0].axvline(3.0, color="k", lw=2)
    ax[0].set_xlabel("north [m] (wall at 3 m)")
    ax[0].set_ylabel("height [m]")
    ax[0].set_title("true trajectory (side view)")
    ax[1].axhline(2.5, color="r", ls="--", lw=1, label="hole radius - tip radius")
    ax[1].set_xlabel("sim time [s]")
    ax[1].set_ylabel("tip to hole centre, wall plane [mm]")
    ax[1].set_title("tip error (green: seated in the hole)")
    ax[1].legend(fontsize=7)
    order = ["acquire", "align", "approach", "contact", "hold", "retreat", "done", "recover", "abort"]
    for res in results:
        tr = res.get("mission_timeline", [])
        if tr:
            ax[2].step(
                [x[0] for x in tr], [order.index(x[1]) if x[1] in order else -1 for x in tr], where="post"
            )
    ax[2].set_yticks(range(len(order)), order)
    ax[2].set_xlabel("sim time [s]")
    ax[2].set_title("mission state")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(
        prog="flightd demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--scenario", default=DEFAULT_SCENARIO, help=f"simulator scenario YAML ({DEFAULT_SCENARIO})"
    )
    ap.add_argument("--profile", default=DEFAULT_PROFILE, help=f"daemon profile ({DEFAULT_PROFILE})")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--runs", type=int, default=1, help="runs with seeds seed, seed+1, ...")
    ap.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulation speed-up (2 = twice real time; 0 with --lockstep: as fast as the machine allows)",
    )
    ap.add_argument(
        "--lockstep",
        action="store_true",
        help="sim and daemon take turns, step by step: one seed gives one flight however busy the machine",
    )
    ap.add_argument("--json", action="store_true", help="one JSON object per run on stdout")
    ap.add_argument("--plot", metavar="FILE.png")
    ap.add_argument(
        "--load",
        type=int,
        default=0,
        metavar="N",
        help=f"run N busy CPU spinners beside the simulator and the daemon (0..{MAX_LOAD})",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="profile override for the daemon, e.g. perception.detector.type=yolo; keys under faults. "
        "go to the simulator's scenario, e.g. faults.camera_drop_fraction=0.3 (repeatable)",
    )
    ap.add_argument(
        "--faults",
        metavar="FILE",
        help="faults for the simulator to inject (a `faults:` section, e.g. "
        "profiles/scenarios/faults_floor.yaml); replaces the scenario's",
    )
    args = ap.parse_args(argv)
    if args.runs < 1 or not args.speed >= 0 or (args.speed == 0 and not args.lockstep):
        ap.error("--runs must be >= 1 and --speed > 0 (0, as fast as the machine allows, with --lockstep)")
    if not 0 <= args.load <= MAX_LOAD:
        ap.error(f"--load {args.load}: outside [0, {MAX_LOAD}]")
    if not 0 <= args.seed <= 2**32 - args.runs:
        ap.error(f"--seed {args.seed}: seeds seed .. seed+runs-1 must lie in [0, 2^32)")
    from flightd.schema import ConfigError

    daemon_sets, sim_sets = split_overrides(args.overrides)
    try:
        check_inputs(args.profile, args.scenario, daemon_sets, args.faults, sim_sets)
    except ConfigError as e:
        return refuse("flightd demo", e)

    results: list[dict[str, Any]] = []
    for k in range(args.runs):
        try:
            res = asyncio.run(
                one_run(
                    args.seed + k,
                    args.speed,
                    args.scenario,
                    args.profile,
                    args.json,
                    daemon_sets,
                    load=args.load,
                    faults=args.faults,
                    sim_overrides=sim_sets,
                    lockstep=args.lockstep,
                )
            )
        except ChildFailed as e:
            return refuse("flightd demo", e)
        except KeyboardInterrupt:  # the run's clean-up has stopped every child by now
            print(
                f"flightd demo: interrupted in run {k + 1} of {args.runs} (seed {args.seed + k})",
                file=sys.stderr,
            )
            return 130
        results.append(res)
        if args.json:
            print(json.dumps({k: v for k, v in res.items() if k != "mission_timeline"}), flush=True)
        else:
            print_summary(res)
    if len(results) > 1 and not args.json:
        print_table(results)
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
        f"  tip error {res.get('ee_error_mm')} mm, seated {res.get('contact_hold_s')} s, "
        f"contact after {res.get('time_to_contact_s')} s, aborts {res.get('aborts')}, "
        f"retries {res.get('retries')}, outcome {res.get('outcome')}"
    )
    print(
        f"  tracker error {res.get('tracker_error_cm')} cm (within 1 m: {res.get('tracker_error_near_cm')}, "
        f"at ~3 m: {res.get('tracker_error_far_cm')}), landed & disarmed: {res.get('landed_disarmed')}"
    )
    print(f"  mission: {' -> '.join(str(s) for s in res.get('mission_states', []))}")
    if res.get("load"):
        print(
            f"  load: {res['load']} CPU spinners, each got {res.get('load_cpu_share')} of a core, "
            f"load average {res.get('load_avg_1m')}"
        )
    if "faults_injected" in res:
        print(f"  faults injected: {res['faults_injected']}, windows: {res.get('fault_windows')}")
    sys.stdout.flush()


def print_table(results: list[dict[str, Any]]) -> None:
    ok = [r for r in results if r["success"]]
    errs = sorted(r["ee_error_mm"] for r in results if r.get("ee_error_mm") is not None)
    print()
    print(
        f"{'seed':>5} {'success':>8} {'ee_error_mm':>12} {'contact_s':>10} {'held_s':>7} {'aborts':>7} {'trk_cm':>7}"
    )
    for r in results:
        print(
            f"{r['seed']:>5} {r['success']!s:>8} {r.get('ee_error_mm')!s:>12} "
            f"{r.get('time_to_contact_s')!s:>10} {r.get('contact_hold_s')!s:>7} {r.get('aborts')!s:>7} "
            f"{r.get('tracker_error_cm')!s:>7}"
        )
    p95 = errs[min(len(errs) - 1, math.ceil(0.95 * len(errs)) - 1)] if errs else None
    print(
        f"success {len(ok)}/{len(results)}; ee_error_mm median {statistics.median(errs) if errs else None}, p95 {p95}"
    )
