"""The control loop's step-gap summary against a hand-computed case."""

from __future__ import annotations

from flightd.control.loop import LATE_STEP_S, step_gap_summary


def test_step_gap_summary_by_hand() -> None:
    # 100 gaps: 98 of 10 ms, one of 200 ms, one late one of 600 ms
    gaps = [0.01] * 98 + [0.2, 0.6]
    s = step_gap_summary(gaps)
    assert s["step_gaps"] == 100
    assert s["step_gap_median_ms"] == 10.0
    assert s["step_gap_p99_ms"] == 200.0  # the 99th of 100 sorted gaps
    assert s["step_gap_max_ms"] == 600.0
    assert s["steps_late"] == 1 and 0.2 < LATE_STEP_S < 0.6


def test_no_gaps_summarise_to_nothing() -> None:
    s = step_gap_summary([])
    assert s["step_gaps"] == 0 and s["steps_late"] == 0 and s["step_gap_p99_ms"] is None
