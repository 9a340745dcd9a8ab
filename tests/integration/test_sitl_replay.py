"""Flight recordings of `flightd sim` + `flightd run`: a short SITL flight with perception and
lossless replay inputs replays bit for bit (every frame the live detector processed gets the same
hits again, and the CLI's rerun agrees with the in-process one); a recording is on the autopilot's
Unix time (its SYSTEM_TIME) from its first message; and a daemon killed with kill -9 while recording leaves a file the standard
`mcap` reader opens, which `flightd record repair` indexes."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from collections import defaultdict
from datetime import datetime

import pytest
from mcap.reader import NonSeekingReader, make_reader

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


def _stats_and_file_order(path):
    """The summary's statistics and each channel's log times in file order (standard reader)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        by_channel: dict[str, list[int]] = defaultdict(list)
        for _s, ch, m in reader.iter_messages(log_time_order=False):
            by_channel[ch.topic].append(m.log_time)
        return reader.get_summary().statistics, by_channel


def _read_standard(path, make):
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time) for _s, ch, m in make(f).iter_messages()]


def _summary_and_messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return reader.get_summary(), [(ch.topic, m.log_time) for _s, ch, m in reader.iter_messages()]


def _event_ns(event: dict) -> int:
    return int(datetime.fromisoformat(event["timestamp"]).timestamp() * 1e9)


async def _flying_daemon(tmp_path, speed: float, *overrides: str):
    ports = SitlPorts.pick()
    sim = await start_sim(ports, speed=speed, seed=5)
    daemon = await start_daemon(
        ports, overrides=("record.autostart=true", f"record.directory={tmp_path}", *overrides)
    )
    return sim, daemon


async def test_a_recording_is_on_the_autopilots_unix_time_from_its_first_message(tmp_path):
    # Given a sim at twice real time, whose clock is not the wall clock and is synced only later
    t_before_ns = time.time_ns()
    sim, daemon = await _flying_daemon(tmp_path, 2.0)
    try:
        await daemon.wait_event("recording started", 30)
        await daemon.wait_event("control state", 40, mode="active")  # engaged: flying the plan
        await asyncio.sleep(4.0)
    finally:
        await daemon.stop()
        await sim.stop()
    started, stopped = daemon.find("recording started")[0], daemon.find("recording stopped")[0]
    (path,) = tmp_path.glob("flight-*.mcap")
    stats, by_channel = _stats_and_file_order(path)
    assert {"/odometry/raw", "/control_state", "/setpoint", "/link_status", "/clock"} <= set(by_channel)
    # Then the file starts at a real date, the sim's boot (its SYSTEM_TIME) or later
    assert t_before_ns - 5e9 <= stats.message_start_time <= stats.message_end_time
    # every channel's log times are monotone and inside the file's span, from the first message
    for topic, ts in by_channel.items():
        assert ts == sorted(ts), topic
        assert stats.message_start_time <= ts[0] and ts[-1] <= stats.message_end_time, topic
    duration_s = (stats.message_end_time - stats.message_start_time) / 1e9
    wall_s = (_event_ns(stopped) - _event_ns(started)) / 1e9
    # every log time is the autopilot's boot time of its receipt plus one offset, from SYSTEM_TIME
    msgs = read_messages(path)
    (offset,) = {m["unix_offset_s"] for topic, _ns, m in msgs if topic == "/clock"}
    assert {m["source"] for topic, _ns, m in msgs if topic == "/clock"} == {"system_time"}
    odo = [(ns, m["t_s"]) for topic, ns, m in msgs if topic == "/odometry/raw"]
    assert all(abs(ns / 1e9 - offset - t_s) < 1.0 for ns, t_s in odo)
    # so the span runs on the autopilot's clock (a sim at 2x, or slowed by a busy machine), not the wall's
    t_s = [t for _ns, t in odo]
    assert t_s == sorted(t_s) and abs((t_s[-1] - t_s[0]) - duration_s) < 2.0, (t_s[-1] - t_s[0], duration_s)
    rate = sim.find("sim stopped")[0].get("real_time_factor")
    print(
        f"recording: {duration_s:.1f} s of autopilot time in {wall_s:.1f} s of wall time (sim factor {rate})"
    )


async def test_a_daemon_killed_while_recording_leaves_a_file_the_standard_reader_opens(tmp_path):
    sim, daemon = await _flying_daemon(tmp_path, 1.0, "log.level=debug")
    try:
        await daemon.wait_event("recording started", 30)
        await daemon.wait_event("control state", 40, mode="active")
        await asyncio.sleep(4.0)
        t_kill_ns = time.time_ns()
        daemon.proc.kill()  # SIGKILL, mid-flight, mid-chunk
    finally:
        await daemon.stop()
        await sim.stop()
    (path,) = tmp_path.glob("flight-*.mcap")
    readers = {"seeking": make_reader, "non-seeking": NonSeekingReader}
    read = {name: _read_standard(path, make) for name, make in readers.items()}
    got = read["seeking"]
    assert got and sorted(read["non-seeking"]) == sorted(got)
    last_ns = max(t for _topic, t in got)
    # at most the last second is lost, plus slack for a loaded machine
    assert t_kill_ns - last_ns < 3.0e9, (t_kill_ns - last_ns) / 1e9
    # and everything the writer reported on disk before the kill is there
    flushed = daemon.find("recording flushed")[-1]
    assert len(got) >= flushed["messages"] and last_ns >= flushed["last_log_time_ns"]
    # Repaired: indexed, with a summary counting every recovered message
    out = tmp_path / "repaired.mcap"
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "flightd",
        "record",
        "repair",
        str(path),
        "--out",
        str(out),
        cwd=REPO_ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    stdout, stderr = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 0, stderr.decode()
    assert f"recovered {len(got)} messages" in stdout.decode()
    summary, fixed = _summary_and_messages(out)
    assert summary is not None and summary.chunk_indexes
    assert summary.statistics.message_count == len(got)
    assert sorted(fixed) == sorted(got)
