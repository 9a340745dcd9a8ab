"""flightctl: argument handling, messages and exit codes, one-shot against an operator server."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from flightd import console
from flightd.bus import Bus
from flightd.config import Profile
from flightd.link.signing import SigningConfig
from flightd.msgs import OperatorCommandKind
from flightd.operator.params import ParamTable
from flightd.operator.server import OperatorServer, OperatorServerConfig

TIMEOUT = "3"  # seconds flightctl waits for flightd; loopback answers in milliseconds


@contextlib.asynccontextmanager
async def daemon(port: int, key: bytes | None = None) -> AsyncIterator[tuple[Bus, ParamTable]]:
    bus = Bus()
    table = ParamTable(Profile())
    signing = SigningConfig(key=key) if key is not None else None
    cfg = OperatorServerConfig(f"udpin:127.0.0.1:{port}", 1, signing=signing)
    server = OperatorServer(cfg, table, bus, lambda: 0.0)
    await server.start()
    task = asyncio.create_task(server.run())
    try:
        yield bus, table
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def json_lines(text: str) -> list[Any]:
    """flightctl's JSON output lines (the in-process server's log lines share the captured stdout)."""
    return [json.loads(line) for line in text.splitlines() if line.startswith(("{", "["))]


async def flightctl(port: int, *words: str, wait_s: str = TIMEOUT) -> int:
    """Run flightctl's main() as a script would (its own event loop, in a thread)."""
    argv = ["--connect", f"udpout:127.0.0.1:{port}", "--timeout", wait_s, *words]
    return await asyncio.to_thread(console.main, argv)


# --- no network needed ------------------------------------------------------------------------------


def test_unknown_command_is_a_usage_error_naming_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert console.main(["frobnicate"]) == console.EXIT_USAGE
    err = capsys.readouterr().err
    assert "unknown command 'frobnicate'" in err and "param" in err and "Traceback" not in err


def test_bad_url_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert console.main(["--connect", "udp:nowhere", "status"]) == console.EXIT_USAGE
    assert "unknown scheme" in capsys.readouterr().err


@pytest.mark.parametrize("timeout", ["0", "-1", "nan"])
def test_bad_timeout_is_a_usage_error(timeout: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert console.main(["--timeout", timeout, "status"]) == console.EXIT_USAGE
    assert "--timeout" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("words", "message"),
    [
        (["select", "two"], "target index 'two' is not a number"),
        (["select", "1.5"], "whole number"),
        (["distance", "-0.5"], "distance must be positive"),
        (["distance"], "usage: distance METRES"),
        (["manual", "maybe"], "usage: manual on"),
        (["manual", "on", "fast"], "distance rate 'fast' is not a number"),
        (["record", "pause"], "usage: record start"),
        (["param"], "usage: param list"),
        (["param", "set", "CTL_KP_POS"], "usage: param set NAME VALUE"),
        (["engage", "now"], "usage: engage"),
    ],
)
def test_bad_arguments_get_a_clear_message_and_exit_2(
    words: list[str], message: str, capsys: pytest.CaptureFixture[str], free_udp_port: Callable[[], int]
) -> None:
    rc = console.main(["--connect", f"udpout:127.0.0.1:{free_udp_port()}", "--timeout", "0.2", *words])
    err = capsys.readouterr().err
    assert rc == console.EXIT_USAGE
    assert message in err and "Traceback" not in err


def test_the_default_connect_url_is_the_daemon_s_operator_link_of_the_default_profile() -> None:
    # The default profile's operator link is udpin on 127.0.0.1:14560; flightctl sends there.
    from flightd.config import OperatorSection

    assert OperatorSection().url == "udpin:127.0.0.1:14560"
    assert console.parser().parse_args([]).connect == "udpout:127.0.0.1:14560"
    assert console.console_url("udpin:0.0.0.0:14560") == "udpout:127.0.0.1:14560"
    assert console.console_url("tcpin:0.0.0.0:5760") == "tcp:127.0.0.1:5760"
    assert console.console_url("udpout:10.0.0.2:14550") == "udpin:0.0.0.0:14550"
    assert console.console_url("serial:/dev/ttyUSB0:57600") == "serial:/dev/ttyUSB0:57600"


def test_json_flag_is_recognised_after_the_command() -> None:
    args = console.parser().parse_args(
        ["--connect", "udpout:127.0.0.1:1", "param", "set", "X", "-1", "--json"]
    )
    assert args.words == ["param", "set", "X", "-1", "--json"]  # a negative VALUE is not an option


def test_param_values_are_parsed_by_type() -> None:
    real = console.ParamRow("A", 1.0, "REAL32", 0, 3)
    integer = console.ParamRow("B", 1, "INT32", 1, 3)
    switch = console.ParamRow("C", True, "UINT8", 2, 3)
    assert console.parse_param_value(real, "-0.25") == -0.25
    assert console.parse_param_value(integer, "7") == 7.0
    assert console.parse_param_value(switch, "off") == 0.0
    with pytest.raises(console.UsageError, match="must be an integer"):
        console.parse_param_value(integer, "7.5")
    with pytest.raises(console.UsageError, match="is not a number"):
        console.parse_param_value(real, "abc")


def test_completion_offers_parameter_names_after_param_verbs() -> None:
    table = console.completions(["CTL_KP_POS", "LIM_MAX_ACC"])
    assert set(table["param"]["set"]) == {"CTL_KP_POS", "LIM_MAX_ACC"}
    assert set(console.COMMANDS) <= set(table)


async def test_unreachable_daemon_exits_1(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    rc = await flightctl(free_udp_port(), "engage", wait_s="0.3")
    assert rc == console.EXIT_FAILED
    assert "flightd not heard" in capsys.readouterr().err


# --- against the operator server --------------------------------------------------------------------


async def test_param_list_json_lists_every_parameter(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port) as (_, table):
        assert await flightctl(port, "param", "list", "--json") == console.EXIT_OK
        (rows,) = json_lines(capsys.readouterr().out)
        assert [r["name"] for r in rows] == table.names()
        assert {r["count"] for r in rows} == {len(table)}
        assert await flightctl(port, "param", "list", "lim_*", "--json") == console.EXIT_OK
        (rows,) = json_lines(capsys.readouterr().out)
        assert {r["name"] for r in rows} == {n for n in table.names() if n.startswith("LIM_")}


async def test_param_set_and_read_back(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port) as (_, table):
        assert await flightctl(port, "param", "set", "CTL_KD_VEL", "3.1") == console.EXIT_OK
        assert "CTL_KD_VEL = 3.1" in capsys.readouterr().out
        assert table.get("CTL_KD_VEL") == 3.1
        assert await flightctl(port, "param", "get", "ctl_kd_vel", "--json") == console.EXIT_OK
        (row,) = json_lines(capsys.readouterr().out)
        assert (row["name"], row["value"], row["type"]) == ("CTL_KD_VEL", 3.1, "REAL32")


async def test_refused_param_set_exits_1_with_flightds_reason(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port) as (_, table):
        assert await flightctl(port, "param", "set", "LIM_MAX_ACC", "-1") == console.EXIT_FAILED
        err = capsys.readouterr().err
        assert "LIM_MAX_ACC=-1 outside [0.1, 20]" in err and "Traceback" not in err
        assert table.get("LIM_MAX_ACC") == 3.0


async def test_a_refusal_longer_than_one_statustext_is_shown_whole(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        # Given a refusal whose reason is longer than STATUSTEXT's 50 characters (sent in chunks)
        ok, reason = ParamTable(Profile()).set("DET_MIN_AREA", 600.0)
        assert not ok and len(reason) > 50
        # flightctl prints it whole
        assert await flightctl(port, "param", "set", "DET_MIN_AREA", "600") == console.EXIT_FAILED
        assert reason in capsys.readouterr().err


async def test_unknown_parameter_and_bad_value_messages(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        assert await flightctl(port, "param", "get", "NO_SUCH", wait_s="1.5") == console.EXIT_FAILED
        assert "no parameter 'NO_SUCH'" in capsys.readouterr().err
        assert await flightctl(port, "param", "set", "CTL_KP_POS", "fast") == console.EXIT_USAGE
        assert "value for CTL_KP_POS (REAL32) 'fast' is not a number" in capsys.readouterr().err


async def test_engage_and_abort_are_acknowledged_and_queued(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port) as (bus, _):
        assert await flightctl(port, "engage") == console.EXIT_OK
        assert await flightctl(port, "abort", "--json") == console.EXIT_OK
        out = capsys.readouterr().out
        assert "engage: ACCEPTED" in out.splitlines()
        (ack,) = json_lines(out)
        assert ack["result"] == "ACCEPTED"
        q = bus.queue("operator_commands")
        kinds = [q.get_nowait(), q.get_nowait()]
        assert [k.kind for k in kinds if k is not None] == [
            OperatorCommandKind.ENGAGE,
            OperatorCommandKind.HOLD,
        ]


async def test_a_command_flightd_does_not_support_exits_1(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        rc = await flightctl(port, "record", "start")
        out = capsys.readouterr().err
        if "record" in {k.value for k in OperatorCommandKind}:
            assert rc == console.EXIT_OK
        else:
            assert rc == console.EXIT_FAILED and "UNSUPPORTED" in out


async def test_status_json_reports_flightd(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        assert await flightctl(port, "status", "--json") == console.EXIT_OK
        (st,) = json_lines(capsys.readouterr().out)
        assert st["flightd"]["mode"] == "idle" and st["flightd"]["system"] == 1
        assert "ctl_mode" in st["flightd"]["telemetry"]


async def test_signed_daemon_refuses_an_unsigned_console_and_accepts_a_signed_one(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    key = bytes(range(0x80, 0xA0))
    key_file = tmp_path / "key"
    key_file.write_bytes(key)
    os.chmod(key_file, 0o600)
    port = free_udp_port()
    async with daemon(port, key) as (_, table):
        assert await flightctl(port, "param", "set", "CTL_KP_POS", "2.2") == console.EXIT_FAILED
        assert "CTL_KP_POS refused: unsigned" in capsys.readouterr().err
        assert table.get("CTL_KP_POS") == 2.0
        rc = await flightctl(port, "--key", str(key_file), "param", "set", "CTL_KP_POS", "2.2")
        assert rc == console.EXIT_OK
        assert table.get("CTL_KP_POS") == 2.2


def test_a_key_file_others_can_read_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    key_file = tmp_path / "key"
    key_file.write_bytes(bytes(32))
    os.chmod(key_file, 0o644)
    assert console.main(["--key", str(key_file), "status"]) == console.EXIT_USAGE
    assert "chmod 600" in capsys.readouterr().err


async def test_interactive_console_runs_commands_and_reports_bad_ones(
    free_udp_port: Callable[[], int], tmp_path: Path
) -> None:
    from prompt_toolkit.application import create_app_session
    from prompt_toolkit.input import create_pipe_input
    from prompt_toolkit.output import DummyOutput

    port = free_udp_port()
    out: list[str] = []
    err: list[str] = []
    async with daemon(port) as (bus, table):
        client = console.OperatorClient(f"udpout:127.0.0.1:{port}")
        await client.open()
        try:
            ctx = console.Context(client, 3.0, out.append, err.append)
            with create_pipe_input() as pipe, create_app_session(input=pipe, output=DummyOutput()):
                for line in ("param set CTL_KP_POS 1.5", "frobnicate", "select x", "engage", "quit"):
                    pipe.send_text(line + "\r")
                rc = await console.interactive(ctx, tmp_path / "history")
        finally:
            await client.close()
        assert rc == console.EXIT_OK
        assert table.get("CTL_KP_POS") == 1.5
        assert "CTL_KP_POS = 1.5" in out and "engage: ACCEPTED" in out
        assert any("unknown command 'frobnicate'" in e for e in err)
        assert any("target index 'x' is not a number" in e for e in err)
        assert "param set CTL_KP_POS 1.5" in (tmp_path / "history").read_text()
        cmd = bus.queue("operator_commands").get_nowait()
        assert cmd is not None and cmd.kind is OperatorCommandKind.ENGAGE


def test_top_lists_the_operator_link_s_ground_stations() -> None:
    text = console.top_text(
        {
            "operator_link": {
                "url": "udpin:0.0.0.0:14560",
                "clients": [
                    {"station": "10.0.0.5:14550", "signed": True, "rx": 40, "age_s": 0.4},
                    {"station": "127.0.0.1:41000", "signed": False, "rx": 3, "age_s": 2.0},
                ],
            }
        }
    )
    assert "station 10.0.0.5:14550" in text and "signed   rx 40" in text
    assert "station 127.0.0.1:41000" in text and "unsigned rx 3" in text
