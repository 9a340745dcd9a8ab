"""Bad input through the real command-line entry points, in-process: `flightd check|run|sim|demo|
replay` (flightd.cli.main) and `flightctl` (flightd.console.main).

Every case must end with exit code 2 and exactly one non-empty line on stderr that names what was
wrong (the file, the key path, the argument), at most 300 characters, and no traceback. Cases
that could hang or use a lot of memory on a faulty loader (big files, deep nesting, FIFOs, alias
bombs, ports in use) run in child processes: tests/integration/test_bad_input.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import structlog

from flightd import cli, console

ROOT = Path(__file__).resolve().parents[2]
SITL = str(ROOT / "profiles" / "sitl.yaml")
PERCEPTION = str(ROOT / "profiles" / "sitl_perception.yaml")
MAX_LINE = 300

pytestmark = pytest.mark.timeout(60)  # every case is refused before anything starts


@dataclass(frozen=True)
class Case:
    id: str
    entry: Callable[[list[str]], int]
    # Builds the inputs under the test's tmp dir; returns argv and the strings the line must name.
    make: Callable[[Path], tuple[list[str], list[str]]]


def _write(tmp: Path, name: str, content: str | bytes) -> str:
    p = tmp / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8")
    return str(p)


def check(
    content: str | bytes, *names: str, file: str = "p.yaml"
) -> Callable[[Path], tuple[list[str], list[str]]]:
    def make(tmp: Path) -> tuple[list[str], list[str]]:
        path = _write(tmp, file, content)
        return ["check", path], [file, *names]

    return make


def sim_scenario(content: str | bytes, *names: str) -> Callable[[Path], tuple[list[str], list[str]]]:
    def make(tmp: Path) -> tuple[list[str], list[str]]:
        path = _write(tmp, "s.yaml", content)
        return ["sim", "--scenario", path, "--duration", "0.1"], ["s.yaml", *names]

    return make


def argv(*args: str, names: tuple[str, ...]) -> Callable[[Path], tuple[list[str], list[str]]]:
    return lambda _tmp: (list(args), list(names))


def _key_dir(tmp: Path) -> tuple[list[str], list[str]]:
    d = tmp / "keydir"
    d.mkdir(mode=0o700)
    d.chmod(0o700)
    return ["run", "--profile", SITL, "--set", f"autopilot.signing.key_file={d}"], [
        "autopilot.signing.key_file",
        "keydir",
    ]


def _key_under_file(tmp: Path) -> tuple[list[str], list[str]]:
    f = tmp / "plain"
    f.write_text("x")
    return ["run", "--profile", SITL, "--set", f"operator.signing.key_file={f}/key"], [
        "operator.signing.key_file",
        "plain/key",
    ]


def _key_missing(tmp: Path) -> tuple[list[str], list[str]]:
    return ["run", "--profile", SITL, "--set", f"autopilot.signing.key_file={tmp}/nokey"], ["nokey"]


def _key_unreadable(tmp: Path) -> tuple[list[str], list[str]]:
    k = tmp / "k.key"
    k.write_bytes(b"k" * 32)
    k.chmod(0o000)
    return ["run", "--profile", SITL, "--set", f"autopilot.signing.key_file={k}"], ["k.key"]


def _ctl_key_dir(tmp: Path) -> tuple[list[str], list[str]]:
    d = tmp / "keydir"
    d.mkdir(mode=0o700)
    d.chmod(0o700)
    return ["--key", str(d), "status"], ["--key", "keydir"]


def _profile_dir(tmp: Path) -> tuple[list[str], list[str]]:
    (tmp / "pdir").mkdir()
    return ["check", str(tmp / "pdir")], ["pdir"]


def _profile_under_file(tmp: Path) -> tuple[list[str], list[str]]:
    f = _write(tmp, "plain", "x")
    return ["check", f"{f}/p.yaml"], ["plain/p.yaml"]


def _run_missing_profile(tmp: Path) -> tuple[list[str], list[str]]:
    return ["run", "--profile", str(tmp / "missing.yaml")], ["missing.yaml"]


def _replay_dir(tmp: Path) -> tuple[list[str], list[str]]:
    (tmp / "logdir").mkdir()
    return ["replay", str(tmp / "logdir"), "--profile", PERCEPTION], ["logdir"]


def _replay_binary(tmp: Path) -> tuple[list[str], list[str]]:
    p = _write(tmp, "log.mcap", os.urandom(4096))
    return ["replay", p, "--profile", PERCEPTION], ["log.mcap"]


def _replay_missing(tmp: Path) -> tuple[list[str], list[str]]:
    return ["replay", str(tmp / "none.mcap"), "--profile", PERCEPTION], ["none.mcap"]


def _replay_bad_profile(tmp: Path) -> tuple[list[str], list[str]]:
    p = _write(tmp, "p.yaml", "perception:\n  enabled: true\n  landing_target_rate_hz: .nan\n")
    log = _write(tmp, "log.mcap", b"")
    return ["replay", log, "--profile", p], ["p.yaml", "perception.landing_target_rate_hz"]


def _sim_truth_dir(tmp: Path) -> tuple[list[str], list[str]]:
    (tmp / "tdir").mkdir()
    return ["sim", "--truth-log", str(tmp / "tdir"), "--duration", "0.1"], ["tdir"]


HUGE = "9" * 400
LONG = "x" * 100_000
RANDOM_BYTES = bytes(range(256)) * 16 + os.urandom(4096)

CLI_CASES = [
    # ---- flightd check: the profile loader ----
    Case("check-missing", cli.main, argv("check", "/nonexistent/p.yaml", names=("/nonexistent/p.yaml",))),
    Case("check-directory", cli.main, _profile_dir),
    Case("check-parent-is-a-file", cli.main, _profile_under_file),
    Case("check-binary", cli.main, check(RANDOM_BYTES)),
    Case("check-utf16", cli.main, check("name: x\nautopilot:\n  system_id: 3\n".encode("utf-16"), "UTF-16")),
    Case("check-nul-bytes", cli.main, check("name: a\x00b\n")),
    Case(
        "check-huge-int-in-int", cli.main, check(f"autopilot:\n  system_id: {HUGE}\n", "autopilot.system_id")
    ),
    Case(
        "check-huge-int-in-float",
        cli.main,
        check(f"control:\n  limits:\n    max_accel_mps2: {HUGE}\n", "control.limits.max_accel_mps2"),
    ),
    Case("check-int-past-str-limit", cli.main, check(f"autopilot:\n  system_id: {'7' * 5000}\n", "line 2")),
    Case("check-huge-int-in-tuple", cli.main, check(f"camera:\n  k: [0, 0, {HUGE}, 0]\n", "camera.k[2]")),
    Case(
        "check-nan",
        cli.main,
        check("autopilot:\n  heartbeat_timeout_s: .nan\n", "autopilot.heartbeat_timeout_s"),
    ),
    Case("check-inf", cli.main, check("control:\n  setpoint_rate_hz: .inf\n", "control.setpoint_rate_hz")),
    Case(
        "check-nan-in-list",
        cli.main,
        check(
            "control:\n  plan:\n    - {action: move, offset_ned_m: [0, -.nan, 0]}\n",
            "control.plan[0].offset_ned_m[1]",
        ),
    ),
    Case("check-nan-int-field", cli.main, check("servo:\n  pwm_min_us: .nan\n", "servo.pwm_min_us")),
    Case("check-unknown-key", cli.main, check("control:\n  gainz: {}\n", "control.gainz")),
    Case(
        "check-out-of-range",
        cli.main,
        check("autopilot:\n  odometry_rate_hz: 5000\n", "autopilot.odometry_rate_hz"),
    ),
    Case("check-wrong-type", cli.main, check("control:\n  auto_engage: maybe\n", "control.auto_engage")),
    Case("check-top-level-list", cli.main, check("- a\n- b\n", "top level")),
    Case("check-top-level-scalar", cli.main, check("just text\n", "top level")),
    Case("check-bad-yaml", cli.main, check("control: [\n", "line")),
    Case("check-tab-indent", cli.main, check("control:\n\tauto_engage: true\n", "line 2")),
    Case(
        "check-long-string", cli.main, check(f"control:\n  setpoint_kind: {LONG}\n", "control.setpoint_kind")
    ),
    Case(
        "check-value-with-newlines",
        cli.main,
        check('control:\n  setpoint_kind: "a\\nb\\nc\\nd"\n', "control.setpoint_kind"),
    ),
    Case("check-long-implicit-key", cli.main, check(f"{LONG}: 1\n", "line 1")),
    Case("check-long-unknown-key", cli.main, check(f"? {LONG}\n: 1\n", "unknown key")),
    Case("check-key-with-newlines", cli.main, check('"a\\nb\\nc": 1\n', "unknown key")),
    Case(
        "check-long-list-in-tuple",
        cli.main,
        check(f"camera:\n  k: [{', '.join(['1'] * 20000)}]\n", "camera.k"),
    ),
    Case("check-long-mapping-value", cli.main, check(f"control: [{', '.join(['1'] * 20000)}]\n", "control")),
    Case("check-unhashable-key", cli.main, check("? [a, b]\n: 1\n", "line")),
    Case("check-python-tag", cli.main, check("name: !!python/object:os.system {}\n", "line 1")),
    Case("check-bad-url", cli.main, check("autopilot:\n  url: udpin:127.0.0.1:99999\n", "autopilot.url")),
    Case("check-bad-url-scheme", cli.main, check("operator:\n  url: carrier-pigeon:coop\n", "operator.url")),
    Case("check-null-section", cli.main, check("control:\n  limits: 7\n", "control.limits")),
    Case("check-deep-nesting-moderate", cli.main, check("name: " + "[" * 200 + "]" * 200 + "\n", "nest")),
    # ---- flightd run: profile, --set, signing keys ----
    Case("run-missing-profile", cli.main, _run_missing_profile),
    Case(
        "run-set-conflict",
        cli.main,
        argv(
            "run",
            "--profile",
            SITL,
            "--set",
            "control=1",
            "--set",
            "control.auto_engage=true",
            names=("--set", "control"),
        ),
    ),
    Case(
        "run-set-conflict-reverse",
        cli.main,
        argv(
            "run",
            "--profile",
            SITL,
            "--set",
            "control.auto_engage=true",
            "--set",
            "control=1",
            names=("control",),
        ),
    ),
    Case(
        "run-set-bad-yaml",
        cli.main,
        argv("run", "--profile", SITL, "--set", "control=[1,", names=("--set", "control")),
    ),
    Case(
        "run-set-no-equals",
        cli.main,
        argv("run", "--profile", SITL, "--set", "control", names=("--set", "control")),
    ),
    Case("run-set-empty-key", cli.main, argv("run", "--profile", SITL, "--set", "=1", names=("--set",))),
    Case(
        "run-set-empty-part",
        cli.main,
        argv("run", "--profile", SITL, "--set", "control..x=1", names=("--set", "control..x")),
    ),
    Case(
        "run-set-nan",
        cli.main,
        argv(
            "run",
            "--profile",
            SITL,
            "--set",
            "control.limits.max_accel_mps2=.nan",
            names=("control.limits.max_accel_mps2",),
        ),
    ),
    Case(
        "run-set-huge-int",
        cli.main,
        argv(
            "run", "--profile", SITL, "--set", f"autopilot.system_id={HUGE}", names=("autopilot.system_id",)
        ),
    ),
    Case(
        "run-set-unknown-key",
        cli.main,
        argv("run", "--profile", SITL, "--set", "control.nope=1", names=("control.nope",)),
    ),
    Case(
        "run-set-long-value",
        cli.main,
        argv(
            "run",
            "--profile",
            SITL,
            "--set",
            f"control.setpoint_kind={LONG}",
            names=("control.setpoint_kind",),
        ),
    ),
    Case(
        "run-set-bad-url",
        cli.main,
        argv(
            "run", "--profile", SITL, "--set", "operator.url=udpin:127.0.0.1:70000", names=("operator.url",)
        ),
    ),
    Case("run-key-is-a-directory", cli.main, _key_dir),
    Case("run-key-parent-is-a-file", cli.main, _key_under_file),
    Case("run-key-missing", cli.main, _key_missing),
    # ---- flightd: commands and options ----
    Case("flightd-unknown-command", cli.main, argv("fly", names=("fly",))),
    Case("flightd-no-command", cli.main, argv(names=("cmd",))),
    Case("flightd-run-without-profile", cli.main, argv("run", names=("--profile",))),
    Case("flightd-check-without-files", cli.main, argv("check", names=("profiles",))),
    Case("flightd-unknown-option", cli.main, argv("check", "--frobnicate", SITL, names=("--frobnicate",))),
    Case("flightd-long-unknown-command", cli.main, argv(LONG, names=("invalid choice",))),
    # ---- flightd sim: arguments and the scenario loader ----
    Case(
        "sim-sensor-port-too-big",
        cli.main,
        argv("sim", "--sensor-port", "99999", names=("--sensor-port", "99999")),
    ),
    Case("sim-vo-port-negative", cli.main, argv("sim", "--vo-port", "-1", names=("--vo-port",))),
    Case(
        "sim-offboard-port-too-big",
        cli.main,
        argv("sim", "--offboard-port", "65536", names=("--offboard-port",)),
    ),
    Case(
        "sim-gcs-bind-port-not-a-number",
        cli.main,
        argv("sim", "--gcs-bind-port", "abc", names=("--gcs-bind-port",)),
    ),
    Case("sim-huge-port", cli.main, argv("sim", "--sensor-port", HUGE, names=("--sensor-port",))),
    Case(
        "sim-seed-too-big",
        cli.main,
        argv("sim", "--seed", str(2**40), "--duration", "0.1", names=("--seed",)),
    ),
    Case("sim-speed-nan", cli.main, argv("sim", "--speed", "nan", names=("--speed",))),
    Case("sim-duration-not-a-number", cli.main, argv("sim", "--duration", "soon", names=("--duration",))),
    Case("sim-unknown-option", cli.main, argv("sim", "--warp", "9", names=("--warp",))),
    Case(
        "sim-scenario-missing",
        cli.main,
        argv("sim", "--scenario", "/nonexistent/s.yaml", names=("/nonexistent/s.yaml",)),
    ),
    Case("sim-scenario-binary", cli.main, sim_scenario(RANDOM_BYTES)),
    Case("sim-scenario-utf16", cli.main, sim_scenario("name: x\n".encode("utf-16"), "UTF-16")),
    Case("sim-scenario-unknown-key", cli.main, sim_scenario("vehicle:\n  mass_kgs: 4\n", "vehicle.mass_kgs")),
    Case(
        "sim-scenario-out-of-range", cli.main, sim_scenario("vehicle:\n  mass_kg: 1000\n", "vehicle.mass_kg")
    ),
    Case(
        "sim-scenario-nan",
        cli.main,
        sim_scenario("wind:\n  mean_ned_mps: [.nan, 0, 0]\n", "wind.mean_ned_mps[0]"),
    ),
    Case("sim-scenario-huge-int", cli.main, sim_scenario(f"seed: {HUGE}\n", "seed")),
    Case(
        "sim-scenario-long-string",
        cli.main,
        sim_scenario(f"odometry:\n  source: {LONG}\n", "odometry.source"),
    ),
    Case("sim-truth-log-directory", cli.main, _sim_truth_dir),
    # ---- flightd demo: inputs checked up front with the same loaders ----
    Case(
        "demo-missing-profile",
        cli.main,
        argv("demo", "--profile", "/nonexistent/p.yaml", names=("/nonexistent/p.yaml",)),
    ),
    Case(
        "demo-missing-scenario",
        cli.main,
        argv("demo", "--scenario", "/nonexistent/s.yaml", names=("/nonexistent/s.yaml",)),
    ),
    Case("demo-bad-set", cli.main, argv("demo", "--set", "control.nope=1", names=("control.nope",))),
    Case(
        "demo-set-conflict",
        cli.main,
        argv("demo", "--set", "control=1", "--set", "control.auto_engage=true", names=("control",)),
    ),
    Case("demo-bad-runs", cli.main, argv("demo", "--runs", "0", names=("--runs",))),
    Case("demo-seed-too-big", cli.main, argv("demo", "--seed", str(2**40), names=("--seed",))),
    Case("demo-unknown-option", cli.main, argv("demo", "--fast", names=("--fast",))),
    # ---- flightd replay ----
    Case("replay-directory", cli.main, _replay_dir),
    Case("replay-binary-log", cli.main, _replay_binary),
    Case("replay-missing-log", cli.main, _replay_missing),
    Case("replay-bad-profile", cli.main, _replay_bad_profile),
    Case("replay-unknown-option", cli.main, argv("replay", "x.mcap", "--fast", names=("--fast",))),
    # ---- flightctl ----
    Case("flightctl-unknown-command", console.main, argv("fly", names=("fly",))),
    Case("flightctl-unknown-option", console.main, argv("--frobnicate", "status", names=("--frobnicate",))),
    Case(
        "flightctl-timeout-not-a-number",
        console.main,
        argv("--timeout", "soon", "status", names=("--timeout",)),
    ),
    Case(
        "flightctl-sysid-not-a-number",
        console.main,
        argv("--sysid", HUGE + "x", "status", names=("--sysid",)),
    ),
    Case(
        "flightctl-bad-url",
        console.main,
        argv("--connect", "udpin:127.0.0.1:99999", "status", names=("99999",)),
    ),
    Case("flightctl-key-is-a-directory", console.main, _ctl_key_dir),
    Case(
        "flightctl-key-missing",
        console.main,
        argv("--key", "/nonexistent/k.key", "status", names=("/nonexistent/k.key",)),
    ),
]


@pytest.fixture(autouse=True)
def _keep_logging_config():
    # run/sim configure structlog onto the captured stderr; later tests must not write to it.
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


def run_entry(
    entry: Callable[[list[str]], int], args: list[str], capsys: pytest.CaptureFixture[str]
) -> tuple[int, str]:
    try:
        rc = entry(args)
    except SystemExit as e:  # argparse exits; main() returns
        rc = e.code if isinstance(e.code, int) else 1
    return rc, capsys.readouterr().err


def assert_one_clear_line(rc: int, err: str, names: list[str]) -> None:
    assert "Traceback" not in err, err[-2000:]
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), f"expected one stderr line, got {len(lines)}: {err[:1500]!r}"
    line = lines[0]
    assert len(line) <= MAX_LINE, f"{len(line)} chars: {line[:400]!r}"
    for name in names:
        assert name in line, f"{name!r} not named in {line!r}"
    assert rc == 2, f"exit code {rc}: {line}"


@pytest.mark.parametrize("case", CLI_CASES, ids=[c.id for c in CLI_CASES])
def test_bad_input_gets_one_clear_line_and_exit_2(case: Case, tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)  # the demo's and replay's default files are relative to the repository
    args, names = case.make(tmp_path)
    rc, err = run_entry(case.entry, args, capsys)
    assert_one_clear_line(rc, err, names)


NOBODY_UID = 65534  # root reads a mode-000 file: the daemon then runs as `nobody`, as a service would


def test_an_unreadable_signing_key_gets_one_line(tmp_path: Path, capsys) -> None:
    if os.geteuid() != 0:
        args, names = _key_unreadable(tmp_path)
        rc, err = run_entry(cli.main, args, capsys)
    else:
        shared = Path(tempfile.mkdtemp(prefix="flightd-key-"))  # pytest's tmp_path is root-only
        try:
            shared.chmod(0o755)
            args, names = _key_unreadable(shared)
            home = shared / "home"  # writable, or onnxruntime warns that it cannot keep its state
            home.mkdir(mode=0o777)
            home.chmod(0o777)
            done = subprocess.run(
                [
                    *("setpriv", f"--reuid={NOBODY_UID}", f"--regid={NOBODY_UID}", "--clear-groups"),
                    *(sys.executable, "-m", "flightd", *args),
                ],
                cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT), "HOME": str(home)},
                capture_output=True,
                text=True,
                timeout=120,
                check=False,
            )
            rc, err = done.returncode, done.stderr
        finally:
            shutil.rmtree(shared, ignore_errors=True)
    assert_one_clear_line(rc, err, names)


def test_check_reports_every_bad_file_once_and_the_good_ones_ok(tmp_path: Path, capsys) -> None:
    bad1 = _write(tmp_path, "a.yaml", "control:\n  gainz: 1\n")
    bad2 = _write(tmp_path, "b.yaml", b"\xff\xfe\x00junk")
    rc, err = run_entry(cli.main, ["check", bad1, SITL, bad2], capsys)
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 2, err
    assert "a.yaml" in lines[0] and "b.yaml" in lines[1]
    assert all(len(x) <= MAX_LINE for x in lines)
