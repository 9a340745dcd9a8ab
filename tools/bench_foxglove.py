#!/usr/bin/env python3
"""Benchmark of the Foxglove recording and live view on a real `flightd sim` flight.

Flies the peg-insertion mission (`flightd sim --scenario profiles/scenarios/peg_insertion.yaml`,
`flightd run --profile profiles/sitl_mission.yaml`, the sim's sensors at their defaults) with
`record.autostart` for `--seconds` of wall time and reports the recording's size per minute of
flight (file bytes over the span of its log times) and per channel. With `--live` the daemon also
serves the live view and a WebSocket client subscribes to every channel and pulls the images the
whole time. It reports the control loop's wall-clock step gaps as the daemon measured them
(median and max over its last 4096 steps, from its "stopped" line) and the loop rate the loop
publishes. `--compare` flies twice, without and with the client, for side-by-side figures. The
machine's load average is reported beside them. No assertions: this reports.

    .venv/bin/python tools/bench_foxglove.py --seconds 60 --json
    .venv/bin/python tools/bench_foxglove.py --seconds 30 --live --json   # with a client pulling images
    .venv/bin/python tools/bench_foxglove.py --seconds 30 --compare --json
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import statistics
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from flightd.harness import GcsObserver, SitlPorts, start_daemon, start_sim
from flightd.record.live_client import FoxgloveClient

SCENARIO = "profiles/scenarios/peg_insertion.yaml"
PROFILE = "profiles/sitl_mission.yaml"


def analyse(path: Path) -> dict[str, Any]:
    size = path.stat().st_size
    per_topic: dict[str, int] = defaultdict(int)
    setpoint_ns: list[int] = []
    loop_hz: list[float] = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        for _s, ch, m in reader.iter_messages():
            per_topic[ch.topic] += len(m.data)
            if ch.topic == "/setpoint":
                setpoint_ns.append(m.log_time)
            elif ch.topic == "/control_state":
                hz = json.loads(m.data).get("loop_rate_hz")
                if hz:
                    loop_hz.append(float(hz))
    span_s = (stats.message_end_time - stats.message_start_time) / 1e9
    gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(setpoint_ns)]
    return {
        "file_mb": round(size / 1e6, 2),
        "span_s": round(span_s, 1),
        "mb_per_min": round(size / 1e6 / (span_s / 60.0), 1) if span_s > 0 else None,
        "messages": stats.message_count,
        "payload_mb_by_topic": {
            t: round(n / 1e6, 2) for t, n in sorted(per_topic.items(), key=lambda x: -x[1])
        },
        "setpoint_gap_median_ms": round(statistics.median(gaps) * 1e3, 2) if gaps else None,
        "setpoint_gap_max_ms": round(max(gaps) * 1e3, 1) if gaps else None,
        "loop_rate_hz_median": round(statistics.median(loop_hz), 1) if loop_hz else None,
    }


async def fly(seconds: float, live: bool, out: Path, overrides: list[str]) -> dict[str, Any]:
    ports = SitlPorts.pick()
    sim = await start_sim(ports, scenario=SCENARIO, seed=1, extra=("--sensor-port", "0"))
    sensor_port = sim.find("sim ready")[0]["sensor_port"]
    gcs = GcsObserver(ports.gcs)
    await gcs.start()
    sets = [f"sensors.sim_port={sensor_port}", "record.autostart=true", f"record.directory={out}", *overrides]
    sets += ["live.enabled=true", "live.port=0"] if live else ["live.enabled=false"]
    daemon = await start_daemon(ports, profile=PROFILE, overrides=sets)
    client: FoxgloveClient | None = None
    try:
        await daemon.wait_event("recording started", 60)
        if live:
            url = (await daemon.wait_event("live view serving", 60))["url"]
            client = FoxgloveClient(int(url.rsplit(":", 1)[1]))  # every channel, images included
            client.start()
        await asyncio.sleep(seconds)
    finally:
        if client is not None:
            await client.close()
        await daemon.stop()
        await gcs.close()
        await sim.stop()
    control = daemon.find("stopped")[-1]["control"]
    sim_report = sim.find("sim stopped")[0]
    res: dict[str, Any] = {
        "live_client": live,
        "step_gaps": control["step_gaps"],
        "step_gap_median_ms": control["step_gap_median_ms"],
        "step_gap_max_ms": control["step_gap_max_ms"],
        "sim_real_time_factor": sim_report.get("real_time_factor"),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    if client is not None:
        res["live_received"] = dict(client.counts)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--live", action="store_true", help="serve live and pull every channel with a client")
    ap.add_argument("--compare", action="store_true", help="fly twice: without, then with the live client")
    ap.add_argument("--set", action="append", default=[], metavar="K=V", help="daemon profile override")
    ap.add_argument("--keep", help="directory to keep the recording in")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    runs = []
    for live in (False, True) if args.compare else (args.live,):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(args.keep or tmp) / ("live" if live else "no_client")
            out.mkdir(parents=True, exist_ok=True)
            res = asyncio.run(fly(args.seconds, live, out, args.set))
            (path,) = out.glob("flight-*.mcap")
            runs.append({**analyse(path), **res})
    res = runs[0] if len(runs) == 1 else {"without_client": runs[0], "with_client": runs[1]}
    print(json.dumps(res) if args.json else json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
