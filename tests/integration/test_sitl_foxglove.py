"""Foxglove recordings and the live view of a real `flightd run` against `flightd sim`:

- in lockstep, a WebSocket client of the Foxglove WebSocket protocol connects to the daemon's live
  view (foxglove-sdk 0.30's server negotiates the protocol's `foxglove.sdk.v1` subprotocol name
  and refuses the older `foxglove.websocket.v1`; the messages are the same), subscribes, and receives images, annotations and transforms; the recording of the same
  flight decodes on every channel with its own schema, and is stamped in Unix time on the
  autopilot's clock (its SYSTEM_TIME), the boot time kept in the payloads;
- in real time, with a client pulling the images, clouds, transforms and scene, the control loop keeps
  stepping: also while the client stops reading for 5 s: no gap as long as that stall (the median is printed; figures: tools/bench_foxglove.py).
"""

from __future__ import annotations

import asyncio
from datetime import datetime

import pytest

from flightd.harness import GcsObserver, SitlPorts, lockstep_port, start_daemon, start_sim
from flightd.record.live_client import FoxgloveClient
from tests.unit.record.decode import decode_all

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(300)]

PROFILE = "profiles/sitl_perception.yaml"
STALL_S = 5.0  # the live client stops reading this long


async def _start(tmp_path, *, lockstep: bool):
    ports = SitlPorts.pick()
    sim = await start_sim(
        ports, speed=0.0 if lockstep else 1.0, seed=2, extra=("--sensor-port", "0"), lockstep=lockstep
    )
    sensor_port = sim.find("sim ready")[0]["sensor_port"]
    gcs = GcsObserver(ports.gcs)
    await gcs.start()
    daemon = await start_daemon(
        ports,
        profile=PROFILE,
        overrides=(
            f"sensors.sim_port={sensor_port}",
            "record.autostart=true",
            f"record.directory={tmp_path}",
            "live.enabled=true",
            "live.port=0",
        ),
        lockstep_port=lockstep_port(sim) if lockstep else 0,
    )
    return sim, gcs, daemon


def _unix_s(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


async def test_live_view_serves_images_and_transforms_and_the_recording_decodes_everywhere(tmp_path):
    sim, gcs, daemon = await _start(tmp_path, lockstep=True)
    client = None
    try:
        served = await daemon.wait_event("live view serving", 60)
        host_port = served["url"].rsplit(":", 1)
        assert host_port[0] == "ws://127.0.0.1"  # loopback unless configured
        client = FoxgloveClient(
            int(host_port[1]), ("/camera", "/camera/annotations", "/tf", "/tof", "/replay/camera")
        )
        client.start()
        await client.wait_for({"/camera": 3, "/tf": 20, "/camera/annotations": 1, "/tof": 2}, 180)
    finally:
        if client is not None:
            await client.close()
        await daemon.stop()
        await gcs.close()
        await sim.stop()
    assert client.subprotocol == "foxglove.sdk.v1"
    cam = client.advertised["/camera"]
    assert cam["encoding"] == "protobuf" and cam["schemaName"] == "foxglove.CompressedImage"
    assert client.last["/camera"].find(b"jpeg") >= 0  # the CompressedImage's format field
    assert "/replay/camera" not in client.advertised  # lossless inputs stay in the file

    # The recording of the same flight: every channel decodes with its own schema
    (path,) = tmp_path.glob("flight-*.mcap")
    msgs = decode_all(path)
    topics = {t for t, _ns, _m in msgs}
    assert {
        "/tf",
        "/odometry",
        "/odometry/raw",
        "/camera",
        "/camera/calibration",
        "/camera/annotations",
        "/tof",
        "/scene",
        "/log",
        "/clock",
        "/setpoint",
        "/detections",
        "/target_estimate",
    } <= topics
    # Unix time on the autopilot's clock, from its SYSTEM_TIME; boot time in the payload
    clocks = [m for t, _ns, m in msgs if t == "/clock"]
    assert clocks and {c["source"] for c in clocks} == {"system_time"}
    offset = clocks[-1]["unix_offset_s"]
    started = sim.find("sim ready")[0]
    assert abs(offset - _unix_s(started["timestamp"])) < 30.0  # the sim's boot, in real dates
    odo = [(ns, m["t_s"]) for t, ns, m in msgs if t == "/odometry/raw"]
    for ns, t_s in odo:
        assert abs(ns / 1e9 - (t_s + offset)) < 0.5  # received within the 200 Hz stream's latency
    poses = [m for t, _ns, m in msgs if t == "/odometry"]
    assert abs(_unix_s(poses[-1]["timestamp"]) - (odo[-1][1] + offset)) < 1e-3
    log_times = [ns for _t, ns, _m in msgs]
    assert log_times == sorted(log_times)


async def test_the_control_loop_keeps_its_period_with_a_client_pulling_images(tmp_path):
    sim, gcs, daemon = await _start(tmp_path, lockstep=False)
    client = None
    try:
        served = await daemon.wait_event("live view serving", 60)
        await daemon.wait_event("odometry streaming", 60)
        # what an image panel and a 3D panel pull (every channel: tools/bench_foxglove.py --live)
        visual = ("/camera", "/camera/annotations", "/camera/calibration", "/tf", "/tof", "/scene")
        client = FoxgloveClient(int(served["url"].rsplit(":", 1)[1]), visual)
        client.start()
        await client.wait_for({"/camera": 10, "/tf": 50}, 120)
        await asyncio.sleep(3.0)
        # A client that stops reading for 5 s: a send waiting for it would stall the loop as long
        client.stall(STALL_S)
        await asyncio.sleep(STALL_S + 2.0)
        before = client.counts["/tf"]
        await client.wait_for({"/tf": before + 20}, 60)  # served again afterwards
    finally:
        if client is not None:
            await client.close()
        await daemon.stop()
        await gcs.close()
        await sim.stop()
    control = daemon.find("stopped")[-1]["control"]
    print(
        f"control step gap with a live client: median {control['step_gap_median_ms']} ms, "
        f"p99 {control['step_gap_p99_ms']} ms, max {control['step_gap_max_ms']} ms over {control['step_gaps']} steps; "
        f"client got {client.counts['/camera']} images"
    )
    assert control["step_gaps"] > 500
    # A loop blocked by the live view (an encode, or a send waiting for the stalled client) shows
    # as gaps as long as the stall, STALL_S; the bounds sit well under it and well above what a
    # loaded 2-core machine does to the loop by itself (p99 286 ms seen at load average 13).
    # The loop's period as a figure: tools/bench_foxglove.py --live.
    assert control["step_gap_p99_ms"] < 1000.0, control
    assert control["step_gap_max_ms"] < STALL_S * 1e3 * 0.6, control
