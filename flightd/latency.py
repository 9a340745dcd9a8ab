"""Pixel-to-setpoint latency: the stages of a FrameTrace and a cheap percentile accumulator (pure).

A frame's stamps (flightd.msgs.FrameTrace, daemon clock = autopilot seconds) cut its way from
capture to the first setpoint sent after the tracker had it into consecutive stages:

    received   capture -> the camera backend handed it to the bus (sensor, transport)
    queue      -> the perception loop took it (waiting for the detector to be free, loop wake-up)
    dispatch   -> the detector thread started on it (executor hand-off: a GIL wait shows here)
    detect     -> detector done (compute; `detect_wait` is the part of it spent off the CPU)
    lift       -> 3D points published (depth look-up)
    track      -> the tracker's update done
    tick       -> the first target estimate after it published (waiting for the odometry sample)
    control    -> the setpoint computed from it (the control loop's step: mission, policies)
    send       -> that setpoint handed to the link
    total      capture -> setpoint sent
    daemon     received -> setpoint sent: flightd's own part (in SITL the simulator's render time
               is in `received`, as a real camera's exposure and readout would be)

A trace whose stamps go backwards (the daemon clock stepped under it: its first TIMESYNC, an
autopilot reboot) measures nothing: `LatencyStats` counts it as `discarded` and keeps none of it.
`LatencyStats` keeps a window of the last `window` samples of each stage (exact percentiles over
it, computed only when asked) and all-time counts and maxima; `add()` is a few appends per frame.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

from flightd.msgs import FrameTrace

# (stage, from stamp, to stamp): consecutive up to `send`, so those add up to `total`.
STAGES: tuple[tuple[str, str, str], ...] = (
    ("received", "capture_t_s", "received_t_s"),
    ("queue", "received_t_s", "dequeued_t_s"),
    ("dispatch", "dequeued_t_s", "detect_start_t_s"),
    ("detect", "detect_start_t_s", "detect_end_t_s"),
    ("lift", "detect_end_t_s", "lifted_t_s"),
    ("track", "lifted_t_s", "tracked_t_s"),
    ("tick", "tracked_t_s", "estimated_t_s"),
    ("control", "estimated_t_s", "control_t_s"),
    ("send", "control_t_s", "sent_t_s"),
    ("total", "capture_t_s", "sent_t_s"),
    ("daemon", "received_t_s", "sent_t_s"),
)
STAGE_NAMES: tuple[str, ...] = (*(s[0] for s in STAGES), "detect_wait")
# Per search kind (FrameTrace.search: full frame, window, ...), the stages that tell them apart.
SEARCH_STAGES = ("detect", "daemon", "total")
DEFAULT_WINDOW = 4096  # ~2 min of frames at 30 Hz
STEP_BACK_TOLERANCE_S = 1e-6  # stamps read on two threads may disagree by float rounding, no more


def stage_times(tr: FrameTrace) -> dict[str, float]:
    """Seconds spent in each stage (NaN where a stamp is missing) and `detect_wait`, the detector's
    wall time less its thread's CPU time (time spent waiting for the GIL or for a CPU)."""
    out = {name: getattr(tr, b) - getattr(tr, a) for name, a, b in STAGES}
    wait = out["detect"] - tr.detect_cpu_s
    out["detect_wait"] = wait if math.isnan(wait) else max(wait, 0.0)  # CPU time can round above wall
    return out


def percentile(sorted_xs: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) of an ascending sequence, linear between the closest ranks
    (numpy's default method); NaN when empty."""
    n = len(sorted_xs)
    if n == 0:
        return math.nan
    pos = (n - 1) * min(max(q, 0.0), 100.0) / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, n - 1)
    frac = pos - lo
    return sorted_xs[lo] + (sorted_xs[hi] - sorted_xs[lo]) * frac


class StageStats:
    """One stage: the last `window` samples, and the all-time count and maximum."""

    __slots__ = ("count", "max_s", "window")

    def __init__(self, window: int = DEFAULT_WINDOW) -> None:
        self.window: deque[float] = deque(maxlen=window)
        self.count = 0
        self.max_s = -math.inf

    def add(self, x_s: float) -> None:
        if x_s != x_s:  # NaN: the stage was not reached
            return
        self.window.append(x_s)
        self.count += 1
        if x_s > self.max_s:
            self.max_s = x_s

    def summary(self) -> dict[str, Any]:
        xs = sorted(self.window)
        return {
            "n": self.count,
            "p50_ms": _ms(percentile(xs, 50.0)),
            "p99_ms": _ms(percentile(xs, 99.0)),
            "max_ms": _ms(xs[-1]) if xs else None,  # over the window, like the percentiles
            "max_all_ms": _ms(self.max_s) if self.count else None,
            "mean_ms": _ms(sum(xs) / len(xs)) if xs else None,
        }


class LatencyStats:
    """Per-stage p50 / p99 / max over the last `window` complete traces."""

    def __init__(self, window: int = DEFAULT_WINDOW) -> None:
        self.stages = {name: StageStats(window) for name in STAGE_NAMES}
        self.traces = 0
        self.discarded = 0  # stamps went backwards: the clock stepped during the frame
        self.detector = ""
        self._window = window
        # FrameTrace.search -> SEARCH_STAGES: a windowed frame's figures beside a full frame's
        self.by_search: dict[str, dict[str, StageStats]] = {}

    def add(self, tr: FrameTrace) -> bool:
        """Add one trace's stages; False (counted in `discarded`) when its stamps go backwards."""
        times = stage_times(tr)
        if any(x < -STEP_BACK_TOLERANCE_S for x in times.values()):  # NaN compares False: kept
            self.discarded += 1
            return False
        self.traces += 1
        if tr.detector:
            self.detector = tr.detector
        for name, x in times.items():
            self.stages[name].add(x)
        if tr.search:
            per = self.by_search.get(tr.search)
            if per is None:
                per = self.by_search[tr.search] = {n: StageStats(self._window) for n in SEARCH_STAGES}
            for name in SEARCH_STAGES:
                per[name].add(times[name])
        return True

    def extend(self, traces: Iterable[FrameTrace]) -> LatencyStats:
        for tr in traces:
            self.add(tr)
        return self

    def summary(self) -> dict[str, Any]:
        """{"traces", "discarded", "detector", "stages": {stage: {n, p50_ms, p99_ms, max_ms, max_all_ms,
        mean_ms}}, "by_search": {search: {stage: ...}} for SEARCH_STAGES}."""
        return {
            "traces": self.traces,
            "discarded": self.discarded,
            "detector": self.detector,
            "stages": {name: st.summary() for name, st in self.stages.items()},
            "by_search": {
                k: {name: st.summary() for name, st in per.items()}
                for k, per in sorted(self.by_search.items())
            },
        }


def trace_from_dict(d: dict[str, Any]) -> FrameTrace:
    """A FrameTrace from its JSON form (a recording's `/frame_latency` channel; None is NaN)."""
    kw: dict[str, Any] = {}
    for name in FrameTrace.__dataclass_fields__:
        if name in d:
            v = d[name]
            kw[name] = math.nan if v is None and name not in ("frame_id", "detector") else v
    return FrameTrace(**kw)


def _ms(x_s: float) -> float | None:
    return round(x_s * 1e3, 3) if math.isfinite(x_s) else None


def latency_text(summary: dict[str, Any]) -> str:
    """A summary() as a table, one stage a row, in milliseconds ("-": no sample yet)."""
    head = (
        f"latency, capture -> setpoint ({summary.get('detector') or '?'}, {summary.get('traces', 0)} frames):"
    )
    lines = [head, f"  {'STAGE':<12} {'P50 ms':>8} {'P99 ms':>8} {'MAX ms':>8} {'#':>7}"]
    for name, st in (summary.get("stages") or {}).items():
        lines.append(
            f"  {name:<12} {_cell(st.get('p50_ms'))} {_cell(st.get('p99_ms'))} {_cell(st.get('max_ms'))} "
            f"{st.get('n', 0):>7}"
        )
    for search, per in (summary.get("by_search") or {}).items():
        for name, st in per.items():
            label = f"{name}[{search}]"
            lines.append(
                f"  {label:<12} {_cell(st.get('p50_ms'))} {_cell(st.get('p99_ms'))} {_cell(st.get('max_ms'))} "
                f"{st.get('n', 0):>7}"
            )
    return "\n".join(lines)


def _cell(v: Any) -> str:
    return f"{'-':>8}" if v is None else f"{v:8.2f}"
