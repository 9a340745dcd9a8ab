"""Pixel-to-setpoint latency: the percentile accumulator against numpy, the stages of a trace, and a
camera frame's stamps carried from the sensor backend to the first setpoint (ManualClock)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace

import numpy as np
import pytest

from flightd.app import make_perception
from flightd.bus import Bus
from flightd.clock import ManualClock
from flightd.config import load_profile
from flightd.control.core import ControlCore
from flightd.control.loop import ControlTask
from flightd.control.plan import PlanStep
from flightd.harness import REPO_ROOT
from flightd.latency import (
    STAGE_NAMES,
    LatencyStats,
    StageStats,
    latency_text,
    percentile,
    stage_times,
    trace_from_dict,
)
from flightd.msgs import Detection2D, Detections3D, FrameTrace, Odometry, Setpoint
from flightd.perception.extrinsics import RigExtrinsics
from flightd.record.mcap_log import to_jsonable
from flightd.sensors.sources import FrameSourceBase
from flightd.tracking.core import TargetTracker
from flightd.tracking.task import TrackingTask
from tests.unit.control.test_core import cfg
from tests.unit.control.test_loop import QuietLink

pytestmark = pytest.mark.timeout(60)


# --- the accumulator -----------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 10, 101, 1000])
def test_percentile_matches_numpy_linear(n):
    xs = np.random.default_rng(n).exponential(0.01, n)
    s = sorted(xs.tolist())
    for q in (0.0, 1.0, 25.0, 50.0, 90.0, 99.0, 99.9, 100.0):
        assert percentile(s, q) == pytest.approx(float(np.percentile(xs, q)), rel=1e-12, abs=1e-15)


def test_percentile_of_nothing_is_nan():
    assert math.isnan(percentile([], 50.0))


def test_stage_stats_cover_the_window_and_keep_the_all_time_max():
    rng = np.random.default_rng(7)
    xs = rng.gamma(2.0, 0.004, 500)
    xs[10] = 0.5  # an outlier that falls out of the window of the last 200
    st = StageStats(window=200)
    for x in xs:
        st.add(float(x))
    st.add(math.nan)  # a stage not reached is not a sample
    last = xs[-200:]
    out = st.summary()
    assert out["n"] == 500
    assert out["p50_ms"] == pytest.approx(np.percentile(last, 50) * 1e3, abs=1e-3)
    assert out["p99_ms"] == pytest.approx(np.percentile(last, 99) * 1e3, abs=1e-3)
    assert out["max_ms"] == pytest.approx(last.max() * 1e3, abs=1e-3)
    assert out["mean_ms"] == pytest.approx(last.mean() * 1e3, abs=1e-3)
    assert out["max_all_ms"] == pytest.approx(500.0)


def _trace(t0: float, steps: list[float], cpu_s: float = 0.002) -> FrameTrace:
    """A complete trace from capture t0 with the given stage durations, in STAGES order."""
    names = [
        "received_t_s",
        "dequeued_t_s",
        "detect_start_t_s",
        "detect_end_t_s",
        "lifted_t_s",
        "tracked_t_s",
        "estimated_t_s",
        "control_t_s",
        "sent_t_s",
    ]
    t, kw = t0, {}
    for name, dt in zip(names, steps, strict=True):
        t += dt
        kw[name] = t
    return FrameTrace(1, t0, detect_cpu_s=cpu_s, detector="blob", **kw)


def test_stages_add_up_to_the_total_and_wait_is_wall_less_cpu():
    steps = [0.030, 0.004, 0.0002, 0.006, 0.0005, 0.0003, 0.004, 0.0004, 0.0001]
    st = stage_times(_trace(100.0, steps, cpu_s=0.0045))
    parts = [st[name] for name in STAGE_NAMES if name not in ("total", "daemon", "detect_wait")]
    assert parts == pytest.approx(steps, abs=1e-9)
    assert st["total"] == pytest.approx(sum(steps), abs=1e-9)
    assert st["daemon"] == pytest.approx(sum(steps[1:]), abs=1e-9)
    assert st["detect_wait"] == pytest.approx(0.0015, abs=1e-9)


def test_a_stage_not_reached_is_nan_and_not_counted():
    tr = FrameTrace(3, 5.0, received_t_s=5.03)
    st = stage_times(tr)
    assert st["received"] == pytest.approx(0.03)
    assert math.isnan(st["total"]) and math.isnan(st["detect_wait"])
    stats = LatencyStats().extend([tr])
    out = stats.summary()["stages"]
    assert out["received"]["n"] == 1 and out["total"]["n"] == 0 and out["total"]["p99_ms"] is None


def test_latency_stats_per_stage_against_numpy():
    rng = np.random.default_rng(3)
    steps = rng.exponential(0.003, (300, 9))
    stats = LatencyStats()
    for i, row in enumerate(steps):
        stats.add(_trace(10.0 + i / 30.0, row.tolist()))
    out = stats.summary()
    assert out["traces"] == 300 and out["detector"] == "blob"
    totals = steps.sum(axis=1)
    assert out["stages"]["total"]["p99_ms"] == pytest.approx(np.percentile(totals, 99) * 1e3, abs=1e-3)
    assert out["stages"]["detect"]["p50_ms"] == pytest.approx(np.percentile(steps[:, 3], 50) * 1e3, abs=1e-3)
    assert out["stages"]["queue"]["max_ms"] == pytest.approx(steps[:, 1].max() * 1e3, abs=1e-3)
    text = latency_text(out)
    assert "total" in text and f"{np.percentile(totals, 99) * 1e3:8.2f}" in text


def test_latency_stats_per_search_kind():
    rng = np.random.default_rng(5)
    stats = LatencyStats()
    full, win = [], []
    for i in range(200):
        steps = rng.exponential(0.003, 9).tolist()
        search = "window" if i % 4 else "full"
        (win if search == "window" else full).append(steps)
        stats.add(replace(_trace(10.0 + i / 30.0, steps), search=search))
    stats.add(_trace(20.0, [0.001] * 9))  # no search recorded (an older daemon): in the totals only
    out = stats.summary()
    assert sorted(out["by_search"]) == ["full", "window"]
    w = np.asarray(win)
    assert out["by_search"]["window"]["total"]["n"] == len(win)
    assert out["by_search"]["window"]["total"]["p99_ms"] == pytest.approx(
        np.percentile(w.sum(axis=1), 99) * 1e3, abs=1e-3
    )
    assert out["by_search"]["full"]["detect"]["p50_ms"] == pytest.approx(
        np.percentile(np.asarray(full)[:, 3], 50) * 1e3, abs=1e-3
    )
    assert "total[window]" in latency_text(out)


def test_a_trace_survives_the_recordings_json():
    tr = FrameTrace(9, 2.0, received_t_s=2.01, detector="onnx", search="window")
    assert trace_from_dict(to_jsonable(tr)) == tr


# --- stamps through the pipeline -----------------------------------------------------------------

CAPTURE_S = 50.0
RECEIVED_DT = 0.030  # the sensor's transport
QUEUE_DT = 0.002  # before the perception loop takes it
DETECT_DT = 0.004
LIFT_DT = 0.001
TRACK_DT = 0.0015
TICK_DT = 0.003  # until the next odometry sample
CONTROL_DT = 0.0007
SEND_DT = 0.0002


class SlowCore:
    """A detector core that takes DETECT_DT of the test's clock and finds one hit."""

    name = "fake"

    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock

    def find(self, image) -> tuple[Detection2D, ...]:
        self.clock.advance(DETECT_DT)  # nothing sleeps on this clock: safe from the worker thread
        return (Detection2D(32.0, 24.0, 4.0, 1.0),)


class TimedLink(QuietLink):
    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock
        self.setpoints: list[Setpoint] = []

    def send_setpoint(self, sp) -> None:
        self.clock.advance(SEND_DT)
        self.setpoints.append(sp)


async def _until(pred, what: str) -> None:
    async with asyncio.timeout(20):
        while not pred():
            await asyncio.sleep(0.001)


async def test_a_frames_stamps_reach_the_first_setpoint_after_the_tracker_had_it():
    clock = ManualClock(CAPTURE_S)
    bus = Bus()
    profile = load_profile(REPO_ROOT / "profiles" / "sitl.yaml", {"perception": {"enabled": True}})
    perception = make_perception(profile, bus, clock=clock)  # type: ignore[arg-type]
    perception.detector.swap_core(SlowCore(clock))
    real_lift = perception.lookup.lift

    def lift(dets):
        clock.advance(LIFT_DT)
        return real_lift(dets)

    perception.lookup.lift = lift  # type: ignore[method-assign]

    class SlowTracker(TargetTracker):
        def on_detections(self, dets, T_body_cam) -> int:
            clock.advance(TRACK_DT)
            return super().on_detections(dets, T_body_cam)

    tracking = TrackingTask(bus, SlowTracker(), RigExtrinsics(profile.perception.rig), None, clock=clock)
    core = ControlCore(cfg(), [PlanStep("hold", duration_s=10.0)])
    link = TimedLink(clock)
    control = ControlTask(
        core, link, bus, clock, setpoint_rate_hz=200, odometry_timeout_s=0.2, servo_angle_rad=None
    )
    real_step = core.step

    def step(*a, **kw):
        clock.advance(CONTROL_DT)
        return real_step(*a, **kw)

    core.step = step  # type: ignore[method-assign]
    odo = bus.topic("odometry", Odometry)
    completed = bus.topic("frame_latency", FrameTrace).subscribe()
    camera = FrameSourceBase(bus, "test", clock.now_s, 30.0)

    def sample() -> Odometry:
        return Odometry(clock.now_s(), (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0,) * 3)

    runners = [asyncio.create_task(perception.run()), asyncio.create_task(tracking.run())]
    try:
        odo.publish(sample())
        await asyncio.sleep(0.01)
        control.step_once(sample())  # streaming: a setpoint that had no frame in it
        assert link.setpoints and control.latency.traces == 0
        # Given a frame captured now that reaches the bus RECEIVED_DT later
        capture_s = clock.now_s()
        clock.advance(RECEIVED_DT)
        camera.deliver_rgb(7, capture_s, np.zeros((48, 64, 3), np.uint8))
        clock.advance(QUEUE_DT)  # before the perception loop runs
        await _until(lambda: tracking._trace is not None, "tracked")
        # When the next odometry sample comes TICK_DT later and the control loop steps on it twice
        clock.advance(TICK_DT)
        odo.publish(sample())
        await _until(lambda: bus.topic("frame_trace", FrameTrace).seq > 0, "estimated")
        control.step_once(sample())
        clock.advance(0.005)
        control.step_once(sample())
    finally:
        for r in runners:
            r.cancel()
        await asyncio.gather(*runners, return_exceptions=True)
    # Then the trace completed once, on the first setpoint after the estimate, with every stamp
    done = completed.poll()
    assert done is not None and completed.topic.seq == 1 and control.latency.traces == 1
    assert (
        done.frame_id == 7 and done.capture_t_s == capture_s and done.detector == "blob"
    )  # the wrapper keeps its name across core swaps
    st = stage_times(done)
    expected = {
        "received": RECEIVED_DT,
        "queue": QUEUE_DT,
        "dispatch": 0.0,
        "detect": DETECT_DT,
        "lift": LIFT_DT,
        "track": TRACK_DT,
        "tick": TICK_DT,
        "control": CONTROL_DT,
        "send": SEND_DT,
    }
    for name, dt in expected.items():
        assert st[name] == pytest.approx(dt, abs=1e-9), name
    assert st["total"] == pytest.approx(sum(expected.values()), abs=1e-9)
    assert st["daemon"] == pytest.approx(sum(expected.values()) - RECEIVED_DT, abs=1e-9)
    assert control.latency.summary()["stages"]["total"]["p50_ms"] == pytest.approx(
        1e3 * sum(expected.values()), abs=1e-3
    )
    # and the detections on the way carried the frame's stamps so far
    d3 = bus.topic("detections_3d", Detections3D).latest()
    assert d3 is not None and d3.trace is not None and d3.trace.lifted_t_s == done.lifted_t_s
    assert math.isnan(d3.trace.tracked_t_s)  # each stage adds its own stamp to a new trace


def test_a_trace_across_a_clock_step_is_discarded_and_counted():
    # The first TIMESYNC moved the daemon clock from host time (~11750 s) to autopilot time (~10 s)
    # while the frame was being detected.
    tr = FrameTrace(
        4,
        10.00,
        received_t_s=10.05,
        dequeued_t_s=10.06,
        detect_start_t_s=11750.0,
        detect_end_t_s=10.09,
        sent_t_s=10.12,
    )
    stats = LatencyStats()
    assert not stats.add(tr)
    assert stats.add(_trace(20.0, [0.001] * 9))
    out = stats.summary()
    assert out["discarded"] == 1 and out["traces"] == 1
    assert out["stages"]["detect"]["max_all_ms"] == pytest.approx(1.0)


async def test_frames_are_not_traced_before_the_link_clock_follows_the_autopilot():
    class Unsynced(ManualClock):
        class sync:  # LinkClock.sync before the first TIMESYNC: its now_s() is still host time
            synced = False

    clock = Unsynced(11750.0)
    bus = Bus()
    profile = load_profile(REPO_ROOT / "profiles" / "sitl.yaml", {"perception": {"enabled": True}})
    perception = make_perception(profile, bus, clock=clock)  # type: ignore[arg-type]
    sub = bus.topic("detections_3d", Detections3D).subscribe()
    runner = asyncio.create_task(perception.run())
    try:
        FrameSourceBase(bus, "test", clock.now_s, 30.0).deliver_rgb(1, 3.0, np.zeros((48, 64, 3), np.uint8))
        async with asyncio.timeout(20):
            d3 = await sub.next()
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
    assert d3.frame_id == 1 and d3.trace is None
