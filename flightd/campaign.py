"""`flightd campaign`: the main job over randomised scenes, to see which factor makes it fail.

Each run draws its scene from its seed (flightd.sim.scenegen: wall yaw and distance, target placement,
wind and gusts, odometry drift, look-alike density, lighting), writes it as a scenario file and flies
it with `flightd demo`'s single run (`flightd.demo.one_run`: sim + daemon, scored from the
simulator's truth). Runs go to `--jobs` local worker processes, or to a Ray cluster with
`--ray ADDRESS` (the optional `ray` extra; imported only then). Every finished run is one JSON line in
OUT/results.jsonl, so a campaign that stops resumes where it was: seeds already there are skipped.

At the end: the success rate and the tip error, a table of success by factor (each factor's range cut
into bins: the bin whose rate falls is the factor that makes it fail), a plot of the same
(OUT/by_factor.png) and every failure with its scenario file and the command that replays it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TextIO

from flightd.cli import OneLineParser, refuse
from flightd.demo import DEFAULT_PROFILE, DEFAULT_SCENARIO
from flightd.sim import scenegen

RESULTS = "results.jsonl"
START_TRIES = 3  # a run whose simulator or daemon would not start is started this often at most
N_BINS = 3
# What a campaign line keeps of a demo result (the truth log is a temporary file of the worker).
KEEP = (
    "success",
    "reason",
    "outcome",
    "ee_error_mm",
    "contact_hold_s",
    "time_to_contact_s",
    "aborts",
    "abort_reasons",
    "retries",
    "mission_states",
    "target_selected_fraction",
    "tracker_error_cm",
    "wall_s",
    "sim_report",
    "target_choice",
)


@dataclass(frozen=True)
class Job:
    """One run: what a worker needs, self-contained (a Ray worker may not see the driver's disk)."""

    seed: int
    scenario_path: str
    scenario_yaml: str
    factors: dict[str, float]
    profile: str
    speed: float
    lockstep: bool
    overrides: tuple[str, ...] = ()


def fly(job: Job) -> dict[str, Any]:
    """Fly one job (in a worker process): the campaign line of its result. Never raises for a failed
    run: a simulator or daemon that would not start is a failure with its reason."""
    from flightd.demo import ChildFailed, one_run
    from flightd.link.transport import LinkBindError

    path = job.scenario_path
    tmp: str | None = None
    if not Path(path).is_file():  # another machine: write the scenario where this worker can read it
        fd, tmp = tempfile.mkstemp(prefix=f"flightd-scenario-{job.seed}-", suffix=".yaml")
        with os.fdopen(fd, "w") as f:
            f.write(job.scenario_yaml)
        path = tmp
    t0 = time.monotonic()
    retries = 0
    try:
        while True:
            try:
                res = asyncio.run(
                    one_run(
                        job.seed, job.speed, path, job.profile, True, job.overrides, lockstep=job.lockstep
                    )
                )
            except (ChildFailed, LinkBindError) as e:
                # nothing flew (a child refused to start, or a port picked as free was taken by a
                # flight beside this one): start it again, it says nothing about the mission
                res = {"success": False, "reason": f"{type(e).__name__}: {e}", "outcome": "did_not_start"}
                if retries + 1 < START_TRIES:
                    retries += 1
                    continue
            except Exception as e:  # a harness failure is a failed run, reported, not a dead campaign
                res = {"success": False, "reason": f"{type(e).__name__}: {e}", "outcome": "failed"}
            break
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    line = {"seed": job.seed, "scenario": job.scenario_path, "factors": job.factors}
    line.update({k: res[k] for k in KEEP if k in res})
    line.setdefault("wall_s", round(time.monotonic() - t0, 1))
    line["start_retries"] = retries
    line["lockstep"] = job.lockstep
    line["profile"], line["speed"] = job.profile, job.speed  # what its replay must fly
    return line


# --- results file -----------------------------------------------------------------------------------


def read_results(path: Path) -> list[dict[str, Any]]:
    """Every complete line of a results file (a line cut by a stop is ignored)."""
    if not path.is_file():
        return []
    out: list[dict[str, Any]] = []
    for raw in path.read_text().splitlines():
        try:
            rec = json.loads(raw)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("seed"), int):
            out.append(rec)
    return out


def pending_seeds(seeds: Iterable[int], done: Iterable[dict[str, Any]]) -> list[int]:
    have = {r["seed"] for r in done}
    return [s for s in seeds if s not in have]


# --- running --------------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar on a terminal (plain lines otherwise)."""

    def __init__(self, total: int, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.total, self.stream, self.width = total, stream, width
        self.done = self.ok = 0
        self.t0 = time.monotonic()
        self.tty = stream.isatty()

    def update(self, rec: dict[str, Any]) -> None:
        self.done += 1
        self.ok += bool(rec.get("success"))
        frac = self.done / max(1, self.total)
        bar = "#" * round(self.width * frac) + "." * (self.width - round(self.width * frac))
        el = time.monotonic() - self.t0
        eta = el / self.done * (self.total - self.done)
        what = "ok" if rec.get("success") else f"FAILED: {rec.get('reason', '')}"[:60]
        msg = (
            f"[{bar}] {self.done}/{self.total}  success {self.ok}/{self.done}  "
            f"{el / 60:.1f} min, ~{eta / 60:.1f} min left  (seed {rec['seed']} {what})"
        )
        if self.tty:
            self.stream.write("\r\033[K" + msg)
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()


def run_local(jobs: Sequence[Job], workers: int, on_done: Callable[[dict[str, Any]], None]) -> None:
    """Fly the jobs in `workers` processes (spawned: no asyncio state crosses a fork)."""
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    queue = list(jobs)
    try:
        # One run per worker at a time: a pool hands a worker one call ahead, and on an interrupt
        # that queued run would start anyway once the worker's current run ended.
        todo: set[Future[dict[str, Any]]] = set()
        while queue or todo:
            while queue and len(todo) < workers:
                todo.add(pool.submit(fly, queue.pop(0)))
            finished, todo = wait(todo, return_when=FIRST_COMPLETED)
            for f in finished:
                on_done(f.result())
    except BaseException:
        # interrupted: nothing is queued behind the running runs, which end with the interrupt
        # their process group got, their children with them
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def run_ray(jobs: Sequence[Job], address: str, on_done: Callable[[dict[str, Any]], None]) -> None:
    """Fly the jobs as Ray tasks on the cluster at `address`; Ray places them (one CPU each)."""
    try:
        import ray
    except ImportError:
        raise SystemExit("flightd campaign: --ray needs Ray: pip install 'flightd[ray]'") from None
    ray.init(address=address, ignore_reinit_error=True)
    try:
        remote_fly = ray.remote(num_cpus=1)(fly)
        todo = [remote_fly.remote(j) for j in jobs]
        while todo:
            ready, todo = ray.wait(todo, num_returns=1)
            for ref in ready:
                on_done(ray.get(ref))
    finally:
        ray.shutdown()


# --- summary --------------------------------------------------------------------------------------


def p95(values: Sequence[float]) -> float | None:
    """Nearest-rank 95th percentile (as `flightd demo`'s table)."""
    xs = sorted(values)
    return xs[min(len(xs) - 1, math.ceil(0.95 * len(xs)) - 1)] if xs else None


def bin_edges(lo: float, hi: float, n: int = N_BINS) -> list[float]:
    return [lo + (hi - lo) * k / n for k in range(n + 1)]


def bin_index(x: float, edges: Sequence[float]) -> int:
    """The bin of x; values outside the range go to the first or last bin."""
    n = len(edges) - 1
    for k in range(1, n):
        if x < edges[k]:
            return k - 1
    return n - 1


def by_factor(
    results: Sequence[dict[str, Any]], ranges: dict[str, tuple[float, float]], n: int = N_BINS
) -> dict[str, list[dict[str, Any]]]:
    """Per factor, per bin: runs, successes, success rate, p95 tip error of the successes."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, (lo, hi) in ranges.items():
        if name == "target_bearing_deg" or name == "target_lateral_m":
            # which side does not matter, how far off the axis does
            lo, hi = 0.0, max(abs(lo), abs(hi))
        edges = bin_edges(lo, hi, n)
        rows = [{"lo": edges[k], "hi": edges[k + 1], "runs": 0, "ok": 0, "errs": []} for k in range(n)]
        for r in results:
            x = r.get("factors", {}).get(name)
            if x is None:
                continue
            if name in ("target_bearing_deg", "target_lateral_m"):
                x = abs(x)
            row = rows[bin_index(float(x), edges)]
            row["runs"] += 1
            if r.get("success"):
                row["ok"] += 1
                if r.get("ee_error_mm") is not None:
                    row["errs"].append(float(r["ee_error_mm"]))
        for row in rows:
            row["rate"] = row["ok"] / row["runs"] if row["runs"] else None
            row["p95_mm"] = p95(row.pop("errs"))
        out[("|" + name + "|") if name in ("target_bearing_deg", "target_lateral_m") else name] = rows
    return out


def flown(results: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs that flew: one whose simulator or daemon never started says nothing of the mission."""
    return [r for r in results if r.get("outcome") != "did_not_start"]


def summary_text(results: Sequence[dict[str, Any]], table: dict[str, list[dict[str, Any]]]) -> str:
    idle = len(results) - len(flown(results))
    results = flown(results)
    ok = [r for r in results if r.get("success")]
    errs = [float(r["ee_error_mm"]) for r in ok if r.get("ee_error_mm") is not None]
    lines = [
        f"success {len(ok)}/{len(results)}"
        + (f" ({100 * len(ok) / len(results):.0f} %)" if results else "")
        + (f"; tip error median {statistics.median(errs):.2f} mm, p95 {p95(errs):.2f} mm" if errs else "")
        + (f"; {idle} more did not start ({START_TRIES} tries each), not counted" if idle else ""),
        "",
        f"{'factor':<22} " + " ".join(f"{'bin ' + str(k + 1):>22}" for k in range(N_BINS)),
    ]
    for name, rows in table.items():
        cells = []
        for row in rows:
            rate = f"{row['ok']}/{row['runs']}" if row["runs"] else "-"
            cells.append(f"[{row['lo']:.3g},{row['hi']:.3g}) {rate:>6}".rjust(22))
        lines.append(f"{name:<22} " + " ".join(cells))
    return "\n".join(lines)


def failures_text(results: Sequence[dict[str, Any]], lockstep: bool) -> str:
    bad = sorted((r for r in results if not r.get("success")), key=lambda r: r["seed"])
    if not bad:
        return "no failures"
    lines = [f"{len(bad)} failure(s):"]
    for r in bad:
        ls = " --lockstep" if r.get("lockstep", lockstep) else ""
        speed = r.get("speed", 1.0)
        if speed != 1.0:
            ls += f" --speed {speed:g}"
        if r.get("profile", DEFAULT_PROFILE) != DEFAULT_PROFILE:
            ls += f" --profile {r['profile']}"
        lines.append(f"  seed {r['seed']}: {r.get('reason', r.get('outcome', ''))}")
        lines.append(f"    replay: flightd demo --scenario {r['scenario']} --seed {r['seed']}{ls}")
    return "\n".join(lines)


def plot(table: dict[str, list[dict[str, Any]]], path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    cols = 4
    rows_n = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4 * cols, 3 * rows_n), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        rows = table[name]
        x = [0.5 * (r["lo"] + r["hi"]) for r in rows]
        w = [0.9 * (r["hi"] - r["lo"]) for r in rows]
        y = [100 * r["rate"] if r["rate"] is not None else 0.0 for r in rows]
        ax.bar(x, y, width=w, color=["tab:green" if (v >= 90) else "tab:red" for v in y])
        for xi, r in zip(x, rows, strict=True):
            ax.text(xi, 2, f"{r['ok']}/{r['runs']}", ha="center", fontsize=8)
        ax.set_ylim(0, 105)
        ax.axhline(90, color="k", ls="--", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("success [%]", fontsize=8)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- command line ---------------------------------------------------------------------------------


def make_jobs(
    seeds: Sequence[int],
    out: Path,
    base: str,
    profile: str,
    speed: float,
    lockstep: bool,
    sets: Sequence[str],
) -> list[Job]:
    from flightd.harness import REPO_ROOT

    base_path = Path(base) if Path(base).is_absolute() else REPO_ROOT / base
    jobs = []
    for s in seeds:
        path, drawn = scenegen.write_scenario(s, out / "scenarios", base_path)
        jobs.append(
            Job(
                s, str(path.resolve()), path.read_text(), drawn.factors, profile, speed, lockstep, tuple(sets)
            )
        )
    return jobs


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(
        prog="flightd campaign", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--runs", type=int, default=10, help="runs, seeds seed .. seed+runs-1 (10)")
    ap.add_argument("--seed", type=int, default=1000, help="first seed (1000)")
    ap.add_argument("--out", default="campaign", help="results, scenarios and plot go here (./campaign)")
    ap.add_argument(
        "--jobs",
        type=int,
        default=max(1, (os.cpu_count() or 1) - 1),
        help="local worker processes (cores - 1)",
    )
    ap.add_argument(
        "--ray", metavar="ADDRESS", help="run on this Ray cluster instead (e.g. auto, ray://host:10001)"
    )
    ap.add_argument(
        "--base", default=DEFAULT_SCENARIO, help=f"scenario the draws modify ({DEFAULT_SCENARIO})"
    )
    ap.add_argument("--profile", default=DEFAULT_PROFILE, help=f"daemon profile ({DEFAULT_PROFILE})")
    ap.add_argument("--speed", type=float, default=1.0, help="simulation speed (0 with --lockstep: flat out)")
    ap.add_argument(
        "--lockstep", action="store_true", help="sim and daemon step in turn: one seed, one flight"
    )
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--draw-only", action="store_true", help="write the scenario files, fly nothing")
    ap.add_argument("--plot", metavar="FILE.png", help="by-factor plot (OUT/by_factor.png)")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.jobs < 1:
        ap.error("--runs and --jobs must be >= 1")
    if not 0 <= args.seed <= 2**32 - args.runs:
        ap.error(f"--seed {args.seed}: seeds seed .. seed+runs-1 must lie in [0, 2^32)")
    if not args.speed >= 0 or (args.speed == 0 and not args.lockstep):
        ap.error("--speed must be > 0 (0 only with --lockstep)")
    from flightd.demo import check_inputs
    from flightd.schema import ConfigError

    out = Path(args.out)
    seeds = list(range(args.seed, args.seed + args.runs))
    try:
        check_inputs(args.profile, args.base, args.overrides)
        done = [r for r in read_results(out / RESULTS) if r["seed"] in set(seeds)]
        todo = pending_seeds(seeds, done)
        jobs = make_jobs(todo, out, args.base, args.profile, args.speed, args.lockstep, args.overrides)
    except ConfigError as e:
        return refuse("flightd campaign", e)
    if args.draw_only:
        for j in jobs:
            print(j.scenario_path)
        return 0
    if done:
        print(f"resuming: {len(done)} of {len(seeds)} runs already in {out / RESULTS}", file=sys.stderr)
    results = list(done)
    bar = Progress(len(seeds))
    bar.done, bar.ok = len(done), sum(bool(r.get("success")) for r in done)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / RESULTS, "a") as f:

        def on_done(rec: dict[str, Any]) -> None:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            results.append(rec)
            bar.update(rec)

        try:
            if jobs and args.ray:
                run_ray(jobs, args.ray, on_done)
            elif jobs:
                run_local(jobs, args.jobs, on_done)
        except KeyboardInterrupt:
            print(f"\nflightd campaign: interrupted; rerun to resume ({len(results)} done)", file=sys.stderr)
            return 130
    results.sort(key=lambda r: r["seed"])
    table = by_factor(flown(results), scenegen.factor_ranges())
    print(summary_text(results, table))
    print()
    print(failures_text(results, args.lockstep))
    plot_path = args.plot or str(out / "by_factor.png")
    plot(table, plot_path)
    print(f"\nresults: {out / RESULTS}; plot: {plot_path}")
    return 0 if all(r.get("success") for r in results) else 1
