"""A recording cut by kill -9 opens in the standard `mcap` reader, seeking and non-seeking, and
`flightd record repair` turns any cut file into an indexed one with a summary."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from flightd.bus import Bus
from flightd.cli import main as flightd_main
from flightd.harness import REPO_ROOT
from flightd.msgs import CameraFrame, ControlMode, ControlState, Odometry, ToFFrame
from flightd.record.mcap_log import McapRecorder, read_messages
from flightd.record.task import RecorderTask
from tests.unit.record.decode import decode_all

pytestmark = pytest.mark.timeout(90)

# A recorder at the daemon's rates: 200 Hz odometry, 50 Hz control state, 10 Hz camera and ToF.
# After every message it prints the wall-clock time (ns) at which record() returned: how far it got.
WRITER = """
import sys, time
sys.path.insert(0, {root!r})
import numpy as np
from flightd.record.mcap_log import McapRecorder
from flightd.msgs import CameraFrame, ControlMode, ControlState, Odometry, ToFFrame
r = McapRecorder({path!r})
img = np.full((48, 64, 3), 90, np.uint8)
pts = np.ones((6, 8, 3), np.float32)
print("started", flush=True)
i = 0
t0 = time.monotonic()
while True:
    t = 1400.0 + i / 200.0  # the daemon clock's own base: not what the file is stamped with
    r.record("/odometry", Odometry(t, (t, 0.0, -1.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    if i % 4 == 0:
        r.record("/control_state", ControlState(t, ControlMode.HOLD, "waiting"))
    if i % 20 == 0:
        r.record("/camera", CameraFrame(t, i // 20, img))
        r.record("/tof", ToFFrame(t, i // 20, pts))
    print(time.time_ns(), flush=True)
    i += 1
    time.sleep(max(0.0, t0 + i / 200.0 - time.monotonic()))
"""


def _read(path: Path, reader: str) -> list:
    """Every message through the standard reader: `make_reader` (seeking) or `NonSeekingReader`, in
    log-time order as their defaults are."""
    with open(path, "rb") as f:
        r = make_reader(f) if reader == "seeking" else NonSeekingReader(f)
        return [(c.topic, m.log_time) for _s, c, m in r.iter_messages()]


def test_a_recorder_killed_mid_flight_leaves_a_file_the_standard_reader_opens(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER.format(root=str(REPO_ROOT), path=str(path))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "started"
        time.sleep(4.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        written = [int(x) for x in proc.stdout.read().split() if x.isdigit()]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(written) > 100, "the writer did not get going"
    last_written_ns = written[-1]
    for reader in ("seeking", "non-seeking"):
        got = _read(path, reader)
        assert len(got) > 100, reader
        last_ns = max(t for _topic, t in got)
        # at most the last flush period (1 s) is lost; 1 s more for a loaded machine
        assert last_written_ns - last_ns < 2.0e9, (reader, (last_written_ns - last_ns) / 1e9)
        assert {"/odometry", "/odometry/raw", "/camera", "/tof", "/control_state"} <= {t for t, _ in got}

    # Repaired: an indexed file with a summary holding every recovered message
    out = tmp_path / "fixed.mcap"
    assert flightd_main(["record", "repair", str(path), "--out", str(out)]) == 0
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None and summary.chunk_indexes
        assert summary.statistics.message_count == len(got)
        fixed = [(c.topic, m.log_time) for _s, c, m in r.iter_messages()]
    assert sorted(fixed) == sorted(got)


def _record_one(rec: McapRecorder, i: int) -> None:
    """Odometry (two channels: the Foxglove pose and the raw message), a camera frame every 20th."""
    t = i / 200.0
    rec.record("/odometry", Odometry(t, (t, 0.0, 0.0), (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
    if i % 20 == 0:
        rec.record("/camera", CameraFrame(t, i, np.full((24, 32, 3), 50, np.uint8)))


class FakeClock:
    """Wall clock for the recorder: UTC ns that move only when the test says so."""

    def __init__(self) -> None:
        self.ns = 1_766_000_000 * 10**9

    def __call__(self) -> int:
        return self.ns

    def advance(self, dt_s: float) -> None:
        self.ns += int(dt_s * 1e9)


def test_after_every_flush_the_file_on_disk_is_a_complete_mcap(tmp_path):
    clock = FakeClock()
    path = tmp_path / "f.mcap"
    rec = McapRecorder(path, clock_ns=clock)
    i = 0
    for k in range(4):
        for _ in range(60):  # 0.3 s at 200 Hz, then quiet until a flush is due
            clock.advance(0.005)
            _record_one(rec, i)
            i += 1
        clock.advance(1.0)
        rec.tick()
        snapshot = tmp_path / f"snap{k}.mcap"
        snapshot.write_bytes(path.read_bytes())  # what a kill -9 right now would leave
        # every message written before the flush is in the snapshot, for both standard readers
        assert len(_read(snapshot, "seeking")) == len(_read(snapshot, "non-seeking")) == rec.messages
    rec.close()
    got = _read(path, "seeking")
    assert len(got) == rec.messages
    topics = [t for t, _ns in got]
    assert topics.count("/odometry/raw") == topics.count("/odometry") == 240 and topics.count("/camera") == 12


def test_a_quiet_recorder_still_flushes_within_the_period(tmp_path):
    clock = FakeClock()
    rec = McapRecorder(tmp_path / "q.mcap", clock_ns=clock)
    _record_one(rec, 0)
    first = len(_read(rec.path, "seeking"))  # the first message (and what it made) is flushed at once
    for i in range(1, 3):  # then nothing more arrives
        _record_one(rec, i)
    assert 0 < first < rec.messages
    clock.advance(0.5)
    rec.tick()
    assert len(_read(rec.path, "seeking")) == first  # not yet due
    clock.advance(0.6)
    rec.tick()
    assert len(_read(rec.path, "seeking")) == rec.messages  # due: 1.1 s after the last flush
    rec.close()


def test_chunks_stay_within_the_size_bound(tmp_path):
    path = tmp_path / "big.mcap"
    rec = McapRecorder(path, chunk_size=64 * 1024)
    rng = np.random.default_rng(1)
    for i in range(40):  # noisy images: about 40 KB of JPEG each, in well under a second
        rec.record("/camera", CameraFrame(i * 0.01, i, rng.integers(0, 256, (120, 160, 3), np.uint8)))
    rec.close()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 5
    assert max(c.uncompressed_size for c in chunks) < 64 * 1024 + 80 * 1024  # bound + one message


def test_repair_keeps_every_complete_chunk_and_says_what_it_dropped(tmp_path, capsys):
    clock = FakeClock()
    path = tmp_path / "full.mcap"
    rec = McapRecorder(path, clock_ns=clock)
    for i in range(300):
        clock.advance(0.005)
        _record_one(rec, i)
    clock.advance(1.0)
    rec.tick()
    flushed = rec.messages
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    # What an older build (no trailer) or a write cut mid-syscall leaves: the file ends mid-record.
    cut.write_bytes(data[: len(data) - 400])
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017  (the standard reader gives up)
        list(make_reader(f).iter_messages())
    out = tmp_path / "repaired.mcap"
    assert flightd_main(["record", "repair", str(cut), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        n = len(list(r.iter_messages()))
    assert summary is not None and summary.statistics.message_count == n
    assert n == flushed  # the last chunk was complete: the cut took part of the summary only
    assert f"recovered {n} messages" in report and "dropped" in report
    # the repaired file keeps schemas, topics and payloads
    assert read_messages(out) == read_messages(path)


def test_a_file_cut_mid_chunk_loses_that_chunk_only(tmp_path, capsys):
    import json

    from mcap.exceptions import EndOfFile

    clock = FakeClock()
    rec = McapRecorder(tmp_path / "f.mcap", clock_ns=clock)
    for i in range(400):  # 2 s at 200 Hz: a few flushed chunks
        clock.advance(0.005)
        _record_one(rec, i)
    rec.close()
    with open(rec.path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    last = chunks[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.path.read_bytes()[: last.chunk_start_offset + 100])  # cut inside the last chunk
    before_last = read_messages(cut)  # flightd's own tolerant reader: all complete chunks
    assert 0 < len(before_last) < rec.messages
    assert max(t for _topic, t, _m in before_last) <= last.message_start_time
    # The standard reader: only file order, without sorting, yields what is complete, then raises
    got = []
    with open(cut, "rb") as f, pytest.raises(EndOfFile):
        for _s, c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
            got.append((c.topic, m.log_time))
    raw = [(t, ns) for t, ns in got if t == "/odometry/raw"]  # a JSON channel, as read_messages sees it
    assert raw == [(t, ns) for t, ns, _m in before_last if t == "/odometry/raw"] and raw
    assert flightd_main(["record", "repair", str(cut), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["messages"] == len(got) and report["bytes_dropped"] == 100
    assert not report["complete"]
    assert len(_read(Path(report["out"]), "seeking")) == len(got)


def test_repair_of_a_complete_file_drops_nothing(tmp_path, capsys):
    import json

    clock = FakeClock()
    rec = McapRecorder(tmp_path / "f.mcap", clock_ns=clock)
    for i in range(50):
        clock.advance(0.03)
        _record_one(rec, i)
    rec.tick()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(rec.path.read_bytes())  # as kill -9 leaves it: up to the provisional end
    rec.close()
    for src in (cut, rec.path):  # killed (no summary) and stopped cleanly (summary)
        assert flightd_main(["record", "repair", str(src), "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["complete"] and report["bytes_dropped"] == 0
        assert report["messages"] == len(_read(src, "seeking"))
        assert Path(report["out"]) == src.with_name(f"{src.stem}.repaired.mcap")
    assert read_messages(tmp_path / "f.repaired.mcap") == read_messages(rec.path)
    # the input is never overwritten
    assert flightd_main(["record", "repair", str(cut), "--out", str(cut)]) == 2


def test_repair_of_a_file_that_is_no_mcap_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nothing like an mcap file")
    assert flightd_main(["record", "repair", str(bad)]) == 2
    assert "not an MCAP" in capsys.readouterr().err


async def test_the_recorder_task_flushes_a_quiet_recording_by_wall_clock(tmp_path):
    bus = Bus()
    cs = bus.topic("control_state", ControlState)
    rec = RecorderTask(bus, tmp_path, ("control_state",))
    path = rec.start()
    try:
        for i in range(3):
            cs.publish(ControlState(float(i), ControlMode.HOLD, "waiting"))
            await asyncio.sleep(0.02)
        # then silence: within a few flush periods all three are on disk, before stop()
        deadline = time.monotonic() + 10.0
        while len(_read(path, "seeking")) < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        assert len(_read(path, "seeking")) == 3
    finally:
        await rec.stop()


def test_tof_frames_and_odometry_are_stamped_on_one_utc_base(tmp_path):
    clock = FakeClock()
    rec = McapRecorder(tmp_path / "t.mcap", clock_ns=clock)
    rec.record("/tof", ToFFrame(1410.0, 1, np.ones((6, 8, 3), np.float32)))  # host clock, before sync
    clock.advance(0.01)
    rec.record("/odometry", Odometry(3.0, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
    rec.close()
    msgs = decode_all(rec.path)
    times = [t for _topic, t, _m in msgs]
    assert times == sorted(times) and times[0] == 1_766_000_000 * 10**9
    # the daemon clock's own stamp stays in the JSON payload; with no Unix offset known, the
    # Foxglove stamps carry the log time
    by_topic = {topic: m for topic, _t, m in msgs}
    assert by_topic["/odometry/raw"]["t_s"] == 3.0
    assert by_topic["/tof"]["timestamp"] == "2025-12-17T19:33:20Z"  # 1_766_000_000 s
