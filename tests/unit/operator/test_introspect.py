"""Introspection over the operator link: the daemon's providers answer in TUNNEL chunks, the console
reassembles them (also when chunks are lost), and `top` / `policies` / `targets` / `introspect`
print them, or say cleanly that a provider is not available."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

from flightd import console
from flightd.bus import Bus
from flightd.config import Profile
from flightd.msgs import ControlMode, ControlState
from flightd.operator.params import ParamTable
from flightd.operator.server import OperatorServer, OperatorServerConfig
from flightd.operator.tunnel import PAYLOAD_REPLY
from tests.unit.operator.test_server import running

pytestmark = pytest.mark.timeout(60)


@contextlib.asynccontextmanager
async def daemon(port: int, providers: dict[str, Any] | None = None) -> AsyncIterator[OperatorServer]:
    bus = Bus()
    cfg = OperatorServerConfig(f"udpin:127.0.0.1:{port}", 1)
    server = OperatorServer(cfg, ParamTable(Profile()), bus, lambda: 0.0, providers=providers)
    server.providers["top"] = lambda: {"topics": bus.top(), "operator_link": server.status()}
    bus.topic("control_state", ControlState).publish(ControlState(1.0, ControlMode.IDLE, "start"))
    async with running(server):
        yield server


@contextlib.asynccontextmanager
async def client(port: int) -> AsyncIterator[console.OperatorClient]:
    c = console.OperatorClient(f"udpout:127.0.0.1:{port}")
    await c.open()
    try:
        assert await c.find_daemon(3.0)
        yield c
    finally:
        await c.close()


def big_provider() -> dict[str, Any]:
    # Incompressible enough to need many chunks: distinct numbers, deterministic.
    return {"values": [i * 7919 % 100003 / 7.0 for i in range(600)]}


async def test_a_multi_chunk_reply_is_reassembled(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    async with daemon(port, {"big": big_provider}) as server, client(port) as c:
        data, err = await c.introspect("big", 3.0)
        assert err == "" and data == big_provider()
        assert server.counts["introspect_requests"] == 1


async def test_lost_chunks_are_asked_for_again(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    async with daemon(port, {"big": big_provider}) as server, client(port) as c:
        # Given a link that loses every third reply chunk the first time it is sent
        sent: set[bytes] = set()
        dropped: list[int] = []
        real_send = server._send

        def lossy(msg: Any, **kw: Any) -> None:
            if msg.get_type() == "TUNNEL" and msg.payload_type == PAYLOAD_REPLY:
                key = bytes(msg.payload[: msg.payload_length])
                index = int.from_bytes(key[3:5], "little")
                if index % 3 == 1 and key not in sent:
                    sent.add(key)
                    dropped.append(index)
                    return
            real_send(msg, **kw)

        server._send = lossy  # type: ignore[method-assign]
        # When the console asks
        data, err = await c.introspect("big", 5.0)
        # Then it still gets the whole reply, through resends of exactly the missing chunks
        assert err == "" and data == big_provider()
        assert len(dropped) >= 3
        assert server.counts["introspect_requests"] == 1  # chunks were resent, not the whole request


async def test_a_lost_request_is_repeated(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    async with daemon(port, {"small": lambda: {"x": 1}}) as server, client(port) as c:
        real = server._introspect
        calls = []

        def first_lost(m: Any, *to: Any) -> None:
            calls.append(m)
            if len(calls) > 1:
                real(m, *to)

        server._introspect = first_lost  # type: ignore[method-assign]
        data, err = await c.introspect("small", 3.0)
        assert data == {"x": 1} and err == "" and len(calls) == 2


async def test_unknown_and_failing_providers_get_clear_errors(free_udp_port: Callable[[], int]) -> None:
    def broken() -> dict[str, Any]:
        raise RuntimeError("tracker not wired")

    port = free_udp_port()
    async with daemon(port, {"broken": broken}) as server, client(port) as c:
        data, err = await c.introspect("policies", 3.0)
        assert data is None and "no provider 'policies'" in err and "top" in err
        data, err = await c.introspect("broken", 3.0)
        assert data is None and "broken failed: RuntimeError: tracker not wired" in err
        assert server.counts["introspect_errors"] == 2
        # and the link keeps serving
        data, err = await c.introspect("top", 3.0)
        assert data is not None and err == ""


async def test_nan_in_a_provider_travels_as_null(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    async with daemon(port, {"n": lambda: {"x": float("nan"), "t": (1, 2)}}) as _, client(port) as c:
        data, _err = await c.introspect("n", 3.0)
        assert data == {"x": None, "t": [1, 2]}


async def test_no_reply_times_out_with_a_message(free_udp_port: Callable[[], int]) -> None:
    port = free_udp_port()
    async with daemon(port) as server, client(port) as c:
        server._introspect = lambda m: None  # type: ignore[method-assign]
        data, err = await c.introspect("top", 0.8)
        assert data is None and "no complete reply" in err and "nothing" in err


async def flightctl(port: int, *words: str) -> int:
    argv = ["--connect", f"udpout:127.0.0.1:{port}", "--timeout", "3", *words]
    return await asyncio.to_thread(console.main, argv)


async def test_flightctl_top_prints_topics_and_link(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        assert await flightctl(port, "top") == console.EXIT_OK
        out = capsys.readouterr().out
        assert "TOPIC" in out and "#LOST" in out and "control_state" in out
        assert "operator_link:" in out
        assert await flightctl(port, "top", "--json") == console.EXIT_OK
        lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith('{"topics')]
        (top,) = lines
        row = next(r for r in top["topics"] if r["name"] == "control_state")
        assert row["published"] == 1 and row["age_s"] >= 0 and "rate_hz" in row


async def test_policies_and_targets_say_not_available_until_registered(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port) as server:
        assert await flightctl(port, "policies") == console.EXIT_FAILED
        err = capsys.readouterr().err
        assert "policies: not available" in err and "Traceback" not in err
        server.providers["targets"] = lambda: {"tracks": [{"id": 1, "confirmed": True}]}  # one line
        assert await flightctl(port, "targets", "--json") == console.EXIT_OK
        out = capsys.readouterr().out
        assert {"tracks": [{"id": 1, "confirmed": True}]} in [
            json.loads(x) for x in out.splitlines() if x.startswith('{"tracks')
        ]
        assert await flightctl(port, "introspect", "targets") == console.EXIT_OK
        assert '"confirmed": true' in capsys.readouterr().out


def test_introspect_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert console.main(["--connect", "udpout:127.0.0.1:9", "introspect"]) == console.EXIT_USAGE
    assert "usage: introspect NAME" in capsys.readouterr().err
    assert console.main(["--connect", "udpout:127.0.0.1:9", "top", "extra"]) == console.EXIT_USAGE


async def test_interactive_console_top_and_a_missing_provider(
    free_udp_port: Callable[[], int], tmp_path: Any
) -> None:
    from prompt_toolkit.application import create_app_session
    from prompt_toolkit.input import create_pipe_input
    from prompt_toolkit.output import DummyOutput

    port = free_udp_port()
    out: list[str] = []
    err: list[str] = []
    async with daemon(port), client(port) as c:
        ctx = console.Context(c, 3.0, out.append, err.append)
        with create_pipe_input() as pipe, create_app_session(input=pipe, output=DummyOutput()):
            for line in ("top", "policies", "introspect", "quit"):
                pipe.send_text(line + "\r")
            rc = await console.interactive(ctx, tmp_path / "history")
    assert rc == console.EXIT_OK
    assert any("TOPIC" in o and "control_state" in o for o in out)
    assert any("policies: not available" in e for e in err)
    assert any("usage: introspect NAME" in e for e in err)


def test_the_daemon_wiring_registers_top_recorder_and_perception() -> None:
    from flightd.app import build
    from tests.unit.perception.test_live_tuning import app_profile

    app = build(app_profile())
    assert app.operator is not None
    providers = app.operator.providers
    assert {"top", "recorder", "perception"} <= set(providers)
    top = providers["top"]()
    names = {row["name"] for row in top["topics"]}
    assert {"odometry", "camera", "detections"} <= names  # topics the build created
    assert "rx_messages" in top["link"] and "rx_bad_crc" in top["link"] and "reconnects" in top["link"]
    assert top["operator_link"]["params"] == len(app.operator.params)
    assert providers["recorder"]()["recording"] is False


async def test_top_with_seconds_redraws(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_udp_port()
    async with daemon(port):
        assert await flightctl(port, "top", "2.5") == console.EXIT_OK
        assert capsys.readouterr().out.count("#LOST") == 3
    assert await asyncio.to_thread(console.main, ["--connect", "udpout:127.0.0.1:9", "top", "x"]) == 2


async def test_flightctl_top_prints_the_latency_per_stage(
    free_udp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    from flightd.latency import LatencyStats
    from flightd.msgs import FrameTrace

    stats = LatencyStats()
    for i in range(100):  # totals 10 .. 109 ms, all in the received stage
        t = 1.0 + i / 30
        stats.add(FrameTrace(i, t, t + 0.010 + i * 1e-3, sent_t_s=t + 0.010 + i * 1e-3, detector="blob"))
    port = free_udp_port()
    async with daemon(port) as server:
        server.providers["top"] = lambda: {"topics": [], "latency": stats.summary()}
        assert await flightctl(port, "top") == console.EXIT_OK
        out = capsys.readouterr().out
        assert "capture -> setpoint (blob, 100 frames)" in out
        total = next(line.split() for line in out.splitlines() if line.strip().startswith("total"))
        assert total[1:4] == ["59.50", "108.01", "109.00"] and total[4] == "100"  # p50, p99, max, n
        queue = next(line.split() for line in out.splitlines() if line.strip().startswith("queue"))
        assert queue[1:] == ["-", "-", "-", "0"]
        assert await flightctl(port, "top", "--json") == console.EXIT_OK
        (top,) = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
        assert top["latency"]["stages"]["total"]["p99_ms"] == pytest.approx(108.01)
