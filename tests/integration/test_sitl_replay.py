"""Record a short SITL flight with perception (`flightd sim` + `flightd run`, lossless replay inputs),
then `flightd replay` it: every frame the live detector processed gets the same hits again, and the
CLI's rerun agrees with the in-process one bit for bit."""

from __future__ import annotations

import asyncio
import json
import sys

import pytest

from flightd.config import load_profile
from flightd.harness import REPO_ROOT, GcsObserver, SitlPorts, start_daemon, start_sim
from flightd.record.mcap_log import read_messages
from flightd.replay import Replay

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]

RECORD_S = 5.0  # of sim flight with sensors: tens of camera frames, enough to compare


async def test_replay_of_a_sitl_recording_matches_the_live_detections(tmp_path):
    ports = SitlPorts.pick()
    sim = await start_sim(ports, seed=2, extra=("--sensor-port", "0"))
    sensor_port = sim.find("sim ready")[0]["sensor_port"]
    gcs = GcsObserver(ports.gcs)
    await gcs.start()
    daemon = await start_daemon(
        ports,
        profile="profiles/sitl_perception.yaml",
        overrides=(
            f"sensors.sim_port={sensor_port}",
            "record.autostart=true",
            "record.replay_inputs=true",
            f"record.directory={tmp_path}",
        ),
    )
    try:
        await daemon.wait_event("recording started", 30)
        await daemon.wait_event("sim sensors connected", 30)
        await asyncio.sleep(RECORD_S)
    finally:
        await daemon.stop()
        await gcs.close()
        await sim.stop()
    (path,) = tmp_path.glob("flight-*.mcap")
    live = {m["frame_id"]: m["items"] for topic, _, m in read_messages(path) if topic == "/detections"}
    assert len(live) >= 3, daemon.lines[-20:]  # the live detector runs at a few Hz on a busy CI machine

    profile = load_profile(REPO_ROOT / "profiles/sitl_perception.yaml")
    replayed: dict[int, list] = {}

    def keep(topic, msg):
        if topic == "detections":
            replayed[msg.frame_id] = [
                {k: getattr(d, k) for k in ("u_px", "v_px", "size_px", "confidence", "class_id")}
                for d in msg.items
            ]

    summary = Replay(profile, path).run(keep)
    assert summary.inputs["rgb"] >= 3 and summary.inputs["odometry"] > 100
    # The frames both saw: the live recorder may skip a frame it was too slow for, and the live
    # detector skips frames while busy; on every frame both processed, the hits are identical.
    common = sorted(set(live) & set(replayed))
    assert len(common) >= 0.5 * len(live), (len(common), len(live))
    assert sum(len(live[f]) for f in common) > 0  # the scene has holes and distractors in view
    for f in common:
        assert replayed[f] == live[f], f

    # The CLI on the same recording: the same digest as the in-process run above
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "flightd",
        "replay",
        str(path),
        "--json",
        cwd=REPO_ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    stdout, stderr = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 0, stderr.decode()
    assert json.loads(stdout.decode().strip().splitlines()[-1])["sha256"] == summary.sha256
