#!/usr/bin/env python3
"""How long `flightctl param list --json` takes on the daemon's operator link, alone and with
MAVProxy and a QGroundControl-like pymavlink client attached at once (flightd sim + flightd run).

Each figure is one whole flightctl process (Python start-up included), `--runs` times per case;
prints the sorted seconds as JSON, and what the QGC-like client heard meanwhile. No assertions:
this reports. Uses the SITL test's MAVProxy driver and QGC-like client (tests/integration).

    PYTHONPATH=. .venv/bin/python tools/bench_ground_stations.py --runs 5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.harness import SitlPorts, start_daemon, start_sim
from tests.integration.test_sitl_ground_stations import PoseAsQgc
from tests.integration.test_sitl_mavproxy import MavProxy
from tests.integration.test_sitl_operator import HOLD_PLAN, flightctl


async def bench(runs: int) -> dict[str, object]:
    ports = SitlPorts.pick()
    sim = await start_sim(ports, speed=1.0, seed=7)
    daemon = await start_daemon(ports, overrides=(HOLD_PLAN, "control.auto_engage=false"))
    url = f"udpout:127.0.0.1:{ports.operator}"
    qgc = PoseAsQgc()
    mavproxy: MavProxy | None = None
    out: dict[str, object] = {}
    try:
        await daemon.wait_event("operator link open", 30)
        await daemon.wait_event("odometry streaming", 60)
        for case in ("alone", "with_mavproxy_and_qgc_client"):
            if case != "alone":
                await qgc.open(ports.operator)
                mavproxy = await MavProxy.start(url, Path(tempfile.mkdtemp(prefix="bench-mavproxy-")))
                await mavproxy.wait_for(r"Received \d+ parameters")
            seconds = []
            for _ in range(runs):
                t0 = time.monotonic()
                rc, _, err = await flightctl(url, "param", "list", "--json")
                seconds.append(round(time.monotonic() - t0, 3))
                if rc != 0:
                    raise SystemExit(f"flightctl failed: {err.strip()}")
            out[case] = sorted(seconds)
        out["qgc_client_heard"] = {
            "HEARTBEAT": qgc.count("HEARTBEAT"),
            "NAMED_VALUE_FLOAT": qgc.count("NAMED_VALUE_FLOAT"),
        }
        out["load_average_1min"] = round(os.getloadavg()[0], 1)
    finally:
        qgc.close()
        if mavproxy is not None:
            await mavproxy.stop()
        await daemon.stop()
        await sim.stop()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="flightctl runs per case")
    args = ap.parse_args()
    print(json.dumps(asyncio.run(bench(args.runs))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
