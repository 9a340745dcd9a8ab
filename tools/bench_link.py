#!/usr/bin/env python3
"""Benchmark of the MAVLink link layer: pure codec cost and loopback UDP throughput.

Two parts, each for a HEARTBEAT-size (21 bytes unsigned) and an ODOMETRY-size (~230 bytes) message,
unsigned and signed:

- codec: encode and decode microseconds per message, medians over `--repeats` batches;
- loopback: a udpout `UdpTransport` sends to a udpin `UdpTransport` on 127.0.0.1, both in one
  asyncio loop (so one core does all the work, as in the daemon). The sender keeps at most
  WINDOW_MSGS frames in flight so the socket buffer never overflows; the figures are messages per
  second encoded, sent, received (datagrams) and decoded, over `--seconds` per case.

Prints a table; `--json` adds one line of JSON with every figure. No assertions: this reports.

    .venv/bin/python tools/bench_link.py --seconds 2 --json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import platform
import socket
import statistics
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

try:
    import flightd  # noqa: F401
except ImportError:  # run from a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.link.signing import SigningConfig
from flightd.link.transport import UdpTransport
from flightd.link.url import parse_url

try:
    from tqdm import tqdm
except ImportError:  # tqdm is a dev extra; plain progress lines otherwise
    tqdm = None

KEY = bytes(range(32))  # benchmark key; signing cost does not depend on its value
BATCH_MSGS = 2000  # messages per timed codec batch
WINDOW_MSGS = 256  # frames in flight on the loopback link before the sender waits for the receiver
DRAIN_TIMEOUT_S = 0.5  # a sender waiting longer than this for the receiver counts the rest as lost


def heartbeat() -> MAVLinkMessage:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def odometry() -> MAVLinkMessage:
    cov = [0.01 * (i + 1) for i in range(21)]  # non-zero so MAVLink 2 cannot trim the payload
    return mavlink.MAVLink_odometry_message(
        123_456_789,
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        1.0,
        -2.0,
        -3.5,
        [0.98, 0.01, 0.02, 0.19],
        0.1,
        0.2,
        0.3,
        0.01,
        0.02,
        0.03,
        cov,
        cov,
        1,
        2,
        100,
    )


MESSAGES: dict[str, Callable[[], MAVLinkMessage]] = {"HEARTBEAT": heartbeat, "ODOMETRY": odometry}


def _codec(signed: bool, system_id: int) -> MavCodec:
    return MavCodec(system_id, 1, SigningConfig(KEY) if signed else None)


@dataclass
class CodecResult:
    message: str
    signed: bool
    frame_bytes: int
    encode_us: float
    decode_us: float


@dataclass
class LinkResult:
    message: str
    signed: bool
    seconds: float
    encoded_per_s: float
    sent_per_s: float
    received_per_s: float
    decoded_per_s: float
    lost: int
    rx_errors: int
    mbit_per_s: float


def bench_codec(name: str, signed: bool, repeats: int) -> CodecResult:
    make = MESSAGES[name]
    tx, rx = _codec(signed, 1), _codec(signed, 2)
    msg = make()
    enc_us: list[float] = []
    dec_us: list[float] = []
    frame = b""
    for _ in range(repeats):
        t0 = time.perf_counter()
        frames = [tx.encode(msg) for _ in range(BATCH_MSGS)]
        t1 = time.perf_counter()
        n = 0
        for f in frames:
            n += len(rx.decode(f, datagram=True))
        t2 = time.perf_counter()
        if n != BATCH_MSGS:
            print(f"warning: {name} signed={signed}: decoded {n} of {BATCH_MSGS}", file=sys.stderr)
        enc_us.append((t1 - t0) / BATCH_MSGS * 1e6)
        dec_us.append((t2 - t1) / BATCH_MSGS * 1e6)
        frame = frames[0]
    return CodecResult(name, signed, len(frame), statistics.median(enc_us), statistics.median(dec_us))


async def bench_link(name: str, signed: bool, seconds: float) -> LinkResult:
    make = MESSAGES[name]
    tx_codec, rx_codec = _codec(signed, 1), _codec(signed, 2)
    counts = {"received": 0, "decoded": 0}
    progressed = asyncio.Event()

    def on_bytes(data: bytes, _peer: Any) -> None:
        counts["received"] += 1
        counts["decoded"] += len(rx_codec.decode(data, datagram=True))
        progressed.set()

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free port on loopback
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = UdpTransport(parse_url(f"udpin:127.0.0.1:{port}"), on_bytes)
    client = UdpTransport(parse_url(f"udpout:127.0.0.1:{port}"), lambda _d, _p: None)
    await server.start()
    await client.start()
    msg = make()
    sent = encoded = tx_bytes = abandoned = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    try:
        while time.perf_counter() < deadline:
            while sent - counts["received"] - abandoned < WINDOW_MSGS:
                frame = tx_codec.encode(msg)
                encoded += 1
                client.send(frame)
                sent += 1
                tx_bytes += len(frame)
            progressed.clear()
            try:
                async with asyncio.timeout(DRAIN_TIMEOUT_S):
                    await progressed.wait()
            except TimeoutError:
                abandoned = sent - counts["received"]  # the receiver is stuck: what is in flight was lost
        # Let the last window arrive.
        try:
            async with asyncio.timeout(DRAIN_TIMEOUT_S):
                while counts["received"] < sent:
                    progressed.clear()
                    await progressed.wait()
        except TimeoutError:
            pass  # whatever is missing now is counted as lost
        dt = time.perf_counter() - t0
    finally:
        await client.close()
        await server.close()
    return LinkResult(
        message=name,
        signed=signed,
        seconds=dt,
        encoded_per_s=encoded / dt,
        sent_per_s=sent / dt,
        received_per_s=counts["received"] / dt,
        decoded_per_s=counts["decoded"] / dt,
        lost=sent - rx_codec.stats.rx_messages,
        rx_errors=rx_codec.stats.rx_errors,
        mbit_per_s=tx_bytes * 8 / dt / 1e6,
    )


def _progress(items: list[tuple[str, bool]], label: str) -> Iterable[tuple[str, bool]]:
    if tqdm is not None:
        return tqdm(items, desc=label, file=sys.stderr, leave=False)
    return _plain_progress(items, label)


def _plain_progress(items: list[tuple[str, bool]], label: str) -> Iterable[tuple[str, bool]]:
    for i, item in enumerate(items, 1):
        print(f"{label} {i}/{len(items)}: {item[0]} {'signed' if item[1] else 'unsigned'}", file=sys.stderr)
        yield item


def _table(codec: list[CodecResult], link: list[LinkResult]) -> str:
    lines = [
        "codec (median of repeats, one core)",
        f"{'message':<10} {'signing':<8} {'bytes':>5} {'encode µs':>10} {'decode µs':>10}",
    ]
    for c in codec:
        lines.append(
            f"{c.message:<10} {'signed' if c.signed else 'none':<8} {c.frame_bytes:>5} "
            f"{c.encode_us:>10.2f} {c.decode_us:>10.2f}"
        )
    lines += [
        "",
        "loopback UDP, udpout -> udpin on 127.0.0.1, one asyncio loop (messages per second)",
        f"{'message':<10} {'signing':<8} {'encoded':>9} {'sent':>9} {'received':>9} {'decoded':>9} "
        f"{'lost':>6} {'Mbit/s':>7}",
    ]
    for r in link:
        lines.append(
            f"{r.message:<10} {'signed' if r.signed else 'none':<8} {r.encoded_per_s:>9,.0f} {r.sent_per_s:>9,.0f} "
            f"{r.received_per_s:>9,.0f} {r.decoded_per_s:>9,.0f} {r.lost:>6} {r.mbit_per_s:>7.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="loopback run time per case (default 2)")
    ap.add_argument(
        "--repeats", type=int, default=7, help=f"codec batches of {BATCH_MSGS} per case (default 7)"
    )
    ap.add_argument("--json", action="store_true", help="also print a one-line JSON summary")
    args = ap.parse_args(argv)
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        ap.error(f"--seconds must be a positive number, is {args.seconds}")
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, is {args.repeats}")

    cases = [(name, signed) for name in MESSAGES for signed in (False, True)]
    codec = [bench_codec(n, s, args.repeats) for n, s in _progress(cases, "codec")]
    link = [asyncio.run(bench_link(n, s, args.seconds)) for n, s in _progress(cases, "loopback")]

    print(_table(codec, link))
    if args.json:
        summary = {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "seconds_per_case": args.seconds,
            "codec": [asdict(c) for c in codec],
            "loopback": [asdict(r) for r in link],
        }
        print(json.dumps(summary, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
