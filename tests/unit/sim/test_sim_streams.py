"""Per-link stream scheduler: exact average rates in sim time, clamping, disable and default."""

from __future__ import annotations

import pytest

from flightd.sim.streams import DISABLED, StreamScheduler

STEP_US = 5000  # 200 Hz physics


def count(s: StreamScheduler, msg_id: int, seconds: float, start_step: int = 1) -> int:
    n = 0
    for k in range(start_step, start_step + round(seconds * 1e6 / STEP_US)):
        n += s.due(k * STEP_US).count(msg_id)
    return n


def test_default_rates_average_exactly_even_off_the_step_grid() -> None:
    s = StreamScheduler({1: 30.0, 2: 50.0, 3: 1.0, 4: 0.0}, STEP_US)
    assert count(s, 1, 100.0) == pytest.approx(3000, abs=1)  # 33333 us is not a multiple of 5000 us
    s = StreamScheduler({1: 30.0, 2: 50.0, 3: 1.0, 4: 0.0}, STEP_US)
    assert count(s, 2, 10.0) == pytest.approx(500, abs=1)
    assert s.interval_us(4) == DISABLED


def test_set_interval_default_disable_and_clamp() -> None:
    s = StreamScheduler({7: 30.0}, STEP_US)
    assert s.set_interval(7, 1000, now_us=0)  # 1 kHz asked: clamped to one per physics step
    assert s.interval_us(7) == STEP_US
    assert count(s, 7, 1.0) == 200
    assert s.set_interval(7, -1, now_us=0)
    assert count(s, 7, 1.0) == 0
    assert s.set_interval(7, 0, now_us=0)
    assert s.interval_us(7) == 33333
    assert not s.set_interval(99, 1000, now_us=0)


def test_no_burst_after_a_gap() -> None:
    s = StreamScheduler({7: 100.0}, STEP_US)
    assert s.due(0) == [7]
    assert s.due(1_000_000) == [7]  # a long gap (e.g. a paused caller) gives one message, not 100
    assert s.due(1_005_000) == []
    assert s.due(1_010_000) == [7]
