"""`flightd campaign`: resumable results, the by-factor table, failures with their replay command, and
the Ray path through Ray's API (a stand-in module: Ray is an optional extra). No mission flies here:
the worker function is replaced; the single run itself is `flightd demo`'s, tested there."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path
from typing import Any

import pytest

from flightd import campaign
from flightd.campaign import Job


def fake_fly(job: Job) -> dict[str, Any]:
    # fails where the target lies far off the take-off heading, as the factor table should show
    ok = abs(job.factors["target_bearing_deg"]) < 10.0
    out = {"seed": job.seed, "scenario": job.scenario_path, "factors": job.factors, "success": ok}
    out.update({"ee_error_mm": 1.5} if ok else {"reason": "mission aborted: acquire_timeout"})
    out["lockstep"] = job.lockstep
    return out


@pytest.fixture
def flown(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    seeds: list[int] = []

    def run_local(jobs: list[Job], workers: int, on_done: Any) -> None:
        assert workers == 1
        for j in jobs:
            seeds.append(j.seed)
            assert Path(j.scenario_path).is_file() and j.scenario_yaml == Path(j.scenario_path).read_text()
            on_done(fake_fly(j))

    monkeypatch.setattr(campaign, "run_local", run_local)
    return seeds


def test_a_campaign_writes_one_line_per_run_and_a_rerun_skips_the_done_seeds(
    tmp_path: Path, flown: list[int], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c"
    args = ["--runs", "6", "--seed", "500", "--jobs", "1", "--out", str(out), "--lockstep"]
    rc = campaign.main(args)
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in lines) == list(range(500, 506)) == flown
    assert rc == (0 if all(r["success"] for r in lines) else 1)
    text = capsys.readouterr().out
    bad = [r for r in lines if not r["success"]]
    assert bad, "seeds 500-505 include far off-axis targets"
    for r in bad:  # every failure with its scenario file and the command that replays it
        assert f"flightd demo --scenario {r['scenario']} --seed {r['seed']} --lockstep" in text
    assert (out / "by_factor.png").stat().st_size > 0
    # a cut last line (the campaign was killed mid-write) is ignored and its seed flown again
    with open(out / "results.jsonl", "a") as f:
        f.write('{"seed": 506, "succ')
    flown.clear()
    campaign.main(["--runs", "8", *args[2:]])
    assert flown == [506, 507]
    assert "success" in capsys.readouterr().out


def test_the_factor_table_bins_each_factor_and_shows_where_it_fails() -> None:
    res = [
        {
            "seed": i,
            "success": abs(b) < 10,
            "ee_error_mm": 2.0 if abs(b) < 10 else None,
            "factors": {"target_bearing_deg": b},
        }
        for i, b in enumerate([1.0, -2.0, 3.0, 15.0, -20.0, 25.0, 31.0])
    ]
    table = campaign.by_factor(res, {"target_bearing_deg": (-30.0, 30.0)})
    rows = table["|target_bearing_deg|"]
    assert [(r["ok"], r["runs"]) for r in rows] == [(3, 3), (0, 1), (0, 3)]  # 31 deg: into the last bin
    assert rows[0]["p95_mm"] == 2.0 and rows[2]["rate"] == 0.0
    text = campaign.summary_text([*res, {"seed": 99, "success": False, "outcome": "did_not_start"}], table)
    assert "success 3/7" in text and "|target_bearing_deg|" in text and "1 more did not start" in text


def test_p95_is_the_nearest_rank() -> None:
    assert campaign.p95([float(x) for x in range(1, 101)]) == 95.0
    assert campaign.p95([3.0]) == 3.0 and campaign.p95([]) is None


def test_the_ray_path_uses_rays_api_on_the_given_address(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: dict[str, Any] = {}

    class Ref:
        def __init__(self, value: Any) -> None:
            self.value = value

    def remote(**opts: Any) -> Any:
        calls["opts"] = opts

        def wrap(fn: Any) -> Any:
            return types.SimpleNamespace(remote=lambda job: Ref(fn(job)))

        return wrap

    def wait(refs: list[Ref], num_returns: int) -> tuple[list[Ref], list[Ref]]:
        return refs[:num_returns], refs[num_returns:]

    fake = types.SimpleNamespace(
        init=lambda address, **kw: calls.setdefault("address", address),
        remote=remote,
        wait=wait,
        get=lambda ref: ref.value,
        shutdown=lambda: calls.setdefault("shutdown", True),
    )
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(campaign, "fly", fake_fly)
    jobs = [
        Job(s, "/nonexistent.yaml", "", {"target_bearing_deg": float(s)}, "p", 1.0, False) for s in (1, 20)
    ]
    got: list[dict[str, Any]] = []
    campaign.run_ray(jobs, "ray://head:10001", got.append)
    assert calls["address"] == "ray://head:10001" and calls["opts"] == {"num_cpus": 1} and calls["shutdown"]
    assert [(r["seed"], r["success"]) for r in got] == [(1, True), (20, False)]


def test_a_worker_on_another_machine_writes_the_scenario_it_was_sent(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import flightd.demo

    seen: dict[str, str] = {}

    async def one_run(seed: int, speed: float, scenario: str, *a: Any, **kw: Any) -> dict[str, Any]:
        seen["path"] = scenario
        return {"success": True, "ee_error_mm": 1.0, "wall_s": 1.0, "truth_log": "x"}

    monkeypatch.setattr(flightd.demo, "one_run", one_run)
    job = Job(3, str(tmp_path / "absent.yaml"), "name: x\n", {"wall_yaw_deg": 1.0}, "p", 1.0, True)
    real_unlink = Path.unlink
    kept: list[str] = []
    monkeypatch.setattr(Path, "unlink", lambda p, missing_ok=False: kept.append(Path(p).read_text()))
    line = campaign.fly(job)
    monkeypatch.setattr(Path, "unlink", real_unlink)
    Path(seen["path"]).unlink()
    assert kept == ["name: x\n"]  # the worker's own copy, removed after the run
    assert line["success"] and line["seed"] == 3 and "truth_log" not in line and line["lockstep"]


def test_a_run_that_could_not_start_is_tried_again_not_scored_as_a_mission_failure(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Two flights side by side can race for a free port (LinkBindError): nothing flew, so the
    campaign starts that run again (up to START_TRIES) instead of counting a failed mission."""
    import flightd.demo

    tries: list[int] = []

    async def one_run(seed: int, *a: Any, **kw: Any) -> dict[str, Any]:
        tries.append(seed)
        if len(tries) < 2:
            raise flightd.demo.ChildFailed("simulator did not start: address already in use")
        return {"success": True, "ee_error_mm": 1.0}

    monkeypatch.setattr(flightd.demo, "one_run", one_run)
    job = Job(5, __file__, "", {}, "p", 1.0, True)
    line = campaign.fly(job)
    assert line["success"] and tries == [5, 5] and line["start_retries"] == 1

    async def never(seed: int, *a: Any, **kw: Any) -> dict[str, Any]:
        raise flightd.demo.ChildFailed("daemon did not start")

    monkeypatch.setattr(flightd.demo, "one_run", never)
    line = campaign.fly(job)
    assert not line["success"] and line["outcome"] == "did_not_start"
    assert line["start_retries"] == campaign.START_TRIES - 1


def test_local_workers_never_hold_a_run_queued_behind_the_one_they_fly(monkeypatch: Any) -> None:
    # A process pool hands each worker one call ahead; on an interrupt that queued run would still
    # start once the worker's current run ends. So at most `workers` runs may be submitted at once.
    from concurrent.futures import Future

    outstanding: list[Future[dict[str, Any]]] = []
    most = 0

    class RecordingPool:
        def __init__(self, max_workers: int, mp_context: Any) -> None:
            self.max_workers = max_workers

        def submit(self, fn: Any, job: Any) -> Future[dict[str, Any]]:
            nonlocal most
            f: Future[dict[str, Any]] = Future()
            outstanding.append(f)
            most = max(most, sum(not o.done() for o in outstanding))
            return f

        def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
            pass

    def finishing_wait(todo: set[Future[dict[str, Any]]], return_when: Any) -> tuple[set, set]:
        first = next(iter(todo))  # the pool finishes one run at a time
        first.set_result({"seed": 0})
        return {first}, todo - {first}

    monkeypatch.setattr(campaign, "ProcessPoolExecutor", RecordingPool)
    monkeypatch.setattr(campaign, "wait", finishing_wait)
    done: list[dict[str, Any]] = []
    jobs = [object() for _ in range(7)]
    campaign.run_local(jobs, 2, done.append)  # type: ignore[arg-type]
    assert len(done) == 7
    assert most <= 2


def test_the_replay_command_flies_the_profile_and_speed_the_campaign_flew() -> None:
    """A campaign on another profile (the identity one) replayed on the demo's default profile
    flies a different mission: the replay line names the run's profile and speed."""
    rec = {
        "seed": 9112,
        "scenario": "s/scenario_9112.yaml",
        "success": False,
        "reason": "touched, but the tip never sat in the hole",
        "lockstep": True,
        "profile": "profiles/sitl_mission_identity.yaml",
        "speed": 0.0,
    }
    text = campaign.failures_text([rec], lockstep=True)
    assert (
        "flightd demo --scenario s/scenario_9112.yaml --seed 9112 --lockstep --speed 0 "
        "--profile profiles/sitl_mission_identity.yaml" in text
    )
    # the default profile at speed 1 needs neither
    rec.update(profile=campaign.DEFAULT_PROFILE, speed=1.0, lockstep=False)
    assert campaign.failures_text([rec], lockstep=False).endswith("--seed 9112")


def test_a_flown_line_says_its_profile_and_speed(monkeypatch: pytest.MonkeyPatch) -> None:
    async def one_run(*a: Any, **k: Any) -> dict[str, Any]:
        return {"success": True, "ee_error_mm": 1.0}

    monkeypatch.setattr("flightd.demo.one_run", one_run)
    job = Job(9300, __file__, "", {}, "profiles/sitl_mission_identity.yaml", 0.0, True)
    line = campaign.fly(job)
    assert line["profile"] == "profiles/sitl_mission_identity.yaml" and line["speed"] == 0.0
