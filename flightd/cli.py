"""`flightd` command line: run (the daemon), sim (simulated autopilot), demo (the main job),
replay (rerun perception and tracking on a recording), check (validate a profile), params (list every profile parameter with unit and range)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import signal
import sys
import typing
from typing import Any

from flightd import __version__
from flightd.schema import ConfigError, check_readable_file, one_line, parse_yaml, quote


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (what was wrong, where --help is) and exit 2; the
    usage block argparse prints by default spans several lines and buries the reason."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, one_line(f"{self.prog}: {message} (see {self.prog} --help)") + "\n")


def refuse(prog: str, error: object) -> int:
    """Print the one line that explains a refused input and return exit code 2."""
    print(one_line(f"{prog}: {error}"), file=sys.stderr)
    return 2


def _parse_set(items: list[str]) -> dict[str, Any]:
    """--set control.auto_engage=true -> nested dict; values parsed as YAML (scalars, [lists],
    {mappings}). A key set as a value and also as the parent of another --set key is refused."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {quote(item)}: expected KEY.PATH=VALUE")
        parts = key.split(".")
        if not all(p and p == p.strip() for p in parts):
            raise ConfigError(f"--set {quote(key)}: empty or padded key in KEY.PATH=VALUE")
        value = parse_yaml(raw, f"--set {quote(key)}")
        node = out
        for i, p in enumerate(parts[:-1]):
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                parent = ".".join(parts[: i + 1])
                raise ConfigError(f"--set {quote(key)}: {parent} is already set to {quote(child)}")
            node = child
        old = node.get(parts[-1])
        if isinstance(old, dict) and not isinstance(value, dict):
            raise ConfigError(f"--set {quote(key)}: an earlier --set gave keys under {key}")
        node[parts[-1]] = _merge_set(old, value) if isinstance(old, dict) else value
    return out


def _merge_set(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    out = dict(old)
    for k, v in new.items():
        out[k] = _merge_set(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


class _HeldStderr(io.TextIOBase):
    """Log output of a starting daemon waits here until its links are bound: a refused start-up
    prints its one line instead of the log of what it had opened on the way (`discard`); a good
    one passes the held lines on, in order, and everything after goes straight through."""

    def __init__(self, target: typing.TextIO) -> None:
        super().__init__()
        self.target = target
        self.held: list[str] = []
        self.state = "holding"  # -> "passing" (release) or "dropping" (discard)

    def write(self, s: str) -> int:
        if self.state == "passing":
            return self.target.write(s)
        if self.state == "holding":
            self.held.append(s)
        return len(s)

    def flush(self) -> None:
        if self.state == "passing":
            self.target.flush()

    def isatty(self) -> bool:
        return self.target.isatty()

    def release(self) -> None:
        if self.state == "holding":
            self.state = "passing"
            self.target.write("".join(self.held))
            self.target.flush()
        self.held = []

    def discard(self) -> None:
        self.state, self.held = "dropping", []


SIGNING_KEYS = ("autopilot.signing.key_file", "operator.signing.key_file")


def _check_key_files(profile: Any, source: str) -> None:
    """Each configured signing key must be a regular, readable file: a directory, FIFO or device
    is refused here, from its stat, before anything reads it (a FIFO would block the read)."""
    for key in SIGNING_KEYS:
        section, _, name = key.rpartition(".")
        obj = profile
        for part in section.split("."):
            obj = getattr(obj, part)
        path = getattr(obj, name)
        if path:
            try:
                check_readable_file(path)
            except ConfigError as e:
                raise ConfigError(f"{source}: {key}: {e}") from None


def cmd_run(args: argparse.Namespace) -> int:
    from flightd.config import load_profile

    try:
        profile = load_profile(args.profile, _parse_set(args.set or []))
        _check_key_files(profile, args.profile)
    except ConfigError as e:
        return refuse("flightd: profile error", e)
    from flightd.app import build
    from flightd.log import configure_logging, get_logger

    held = _HeldStderr(sys.stderr)
    with contextlib.redirect_stderr(held):  # the logger writes to the stderr it finds now
        configure_logging(args.log_level or profile.log.level, json=profile.log.json)
    log = get_logger("flightd")
    log.info("starting", version=__version__, profile=args.profile, name=profile.name)
    try:
        app = build(profile)
    except (ConfigError, ValueError, OSError) as e:
        held.discard()
        return refuse("flightd: start-up refused", _os_text(e))

    async def main() -> int:
        from flightd.msgs import OperatorCommandKind

        try:
            await app.open()
        except ConfigError as e:
            held.discard()  # the log of a refused start-up: the one line says it all
            return refuse("flightd", e)
        held.release()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        # SIGUSR1 engages (resume after a hold), SIGUSR2 holds: operator control without a console.
        for sig, kind in (
            (signal.SIGUSR1, OperatorCommandKind.ENGAGE),
            (signal.SIGUSR2, OperatorCommandKind.HOLD),
        ):
            loop.add_signal_handler(sig, _queue_command, app, kind)
        try:
            await app.run(shutdown_trigger=stop.wait)
        except TimeoutError:
            return 3
        return 0

    try:
        return asyncio.run(main())
    except BaseExceptionGroup as eg:
        if eg.subgroup(TimeoutError) is not None:
            return 3
        raise
    finally:
        held.release()  # a crash before the links were up: its log is not lost


def _os_text(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        return f"{e.filename}: {e.strerror}" if e.filename else e.strerror
    return str(e)


def _queue_command(app: Any, kind: Any) -> None:
    from flightd.msgs import OperatorCommand

    app.bus.queue("operator_commands").put(OperatorCommand(app.clock.now_s(), kind, source="signal"))


def cmd_check(args: argparse.Namespace) -> int:
    from flightd.config import load_profile

    rc = 0
    for path in args.profiles:
        try:
            load_profile(path)
            print(f"{path}: ok")
        except ConfigError as e:
            print(one_line(str(e)), file=sys.stderr)  # the message starts with the file
            rc = 2
    return rc


def cmd_params(args: argparse.Namespace) -> int:
    from flightd.config import Profile
    from flightd.operator.params import ParamTable
    from flightd.schema import describe

    # Beside each live-tunable key, the name a ground station lists it under (PARAM_VALUE param_id).
    names = {p.key: p.name for p in ParamTable(Profile())}
    rows = [{"key": r["key"], "param": names.get(r["key"]), **r} for r in describe(Profile)]
    if args.json:
        print(json.dumps(rows, default=str))
        return 0
    print(f"{'key':<40} {'param':<16} {'type':<8} {'default':<24} {'unit':<7} {'range':<16} doc")
    for r in rows:
        rng = "" if r["min"] is None and r["max"] is None else f"[{r['min']}, {r['max']}]"
        param = r["param"] or "-"
        print(
            f"{r['key']:<40} {param:<16} {r['type']:<8} {r['default']!s:<24} {r['unit']:<7} {rng:<16} {r['doc']}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "sim":
        from flightd.sim.main import main as sim_main

        return sim_main(argv[1:])
    if argv and argv[0] == "replay":
        from flightd.replay import main as replay_main

        return replay_main(argv[1:])
    if argv and argv[0] == "record":
        from flightd.record.repair import main as record_main

        return record_main(argv[1:])
    if argv and argv[0] == "demo":
        from flightd.demo import main as demo_main

        return demo_main(argv[1:])
    if argv and argv[0] == "campaign":
        from flightd.campaign import main as campaign_main

        return campaign_main(argv[1:])
    ap = OneLineParser(prog="flightd", description=__doc__)
    ap.add_argument("--version", action="version", version=f"flightd {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the daemon")
    r.add_argument("--profile", required=True, help="profile YAML (see profiles/)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a profile key (repeatable)")
    r.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    r.set_defaults(fn=cmd_run)
    sub.add_parser("sim", help="simulated autopilot (flightd sim --help)")
    sub.add_parser("demo", help="the simulated end-to-end mission (flightd demo --help)")
    sub.add_parser("campaign", help="the mission over randomised scenes (flightd campaign --help)")
    sub.add_parser("replay", help="rerun perception and tracking on a recording (flightd replay --help)")
    sub.add_parser("record", help="recording tools: repair a cut file (flightd record --help)")
    c = sub.add_parser("check", help="validate profiles")
    c.add_argument("profiles", nargs="+")
    c.set_defaults(fn=cmd_check)
    p = sub.add_parser(
        "params", help="every profile parameter with its MAVLink name (if tunable), unit, range and reason"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_params)
    args = ap.parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    raise SystemExit(main())
