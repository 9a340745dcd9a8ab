"""Clocks: ManualClock wakes sleepers only when the test moves time; LinkClock follows the
TIMESYNC estimate of the autopilot's clock, rate included."""

from __future__ import annotations

import asyncio
import time

import pytest

from flightd.clock import Clock, LinkClock, ManualClock, MonotonicClock
from flightd.link.timesync import TimeSyncEstimator


async def _settle() -> None:
    """Let woken tasks run (a few loop iterations; no wall time involved)."""
    for _ in range(5):
        await asyncio.sleep(0)


def test_clocks_satisfy_the_protocol() -> None:
    clocks: list[Clock] = [MonotonicClock(), ManualClock(), LinkClock()]
    assert all(isinstance(c.now_s(), float) for c in clocks)


class TestManualClock:
    def test_time_moves_only_on_advance(self) -> None:
        clock = ManualClock(start_s=100.0)
        assert clock.now_s() == 100.0
        clock.advance(0.25)
        clock.advance(0.5)
        assert clock.now_s() == 100.75

    async def test_sleepers_wake_when_their_deadline_passes(self) -> None:
        # Given three sleepers with different deadlines
        clock = ManualClock()
        woke: list[tuple[str, float]] = []

        async def sleeper(name: str, dt_s: float) -> None:
            await clock.sleep(dt_s)
            woke.append((name, clock.now_s()))

        tasks = [asyncio.create_task(sleeper(n, dt)) for n, dt in (("b", 2.0), ("a", 1.0), ("c", 3.0))]
        await _settle()
        # When time moves short of the first deadline, nobody wakes
        clock.advance(0.999)
        await _settle()
        assert woke == []
        # When it reaches the first deadline exactly, only that sleeper wakes
        clock.advance(0.001)
        await _settle()
        assert [n for n, _ in woke] == ["a"]
        # When it jumps past the other two, both wake, at the time they observe
        clock.advance(5.0)
        await _settle()
        assert sorted(woke) == [("a", 1.0), ("b", 6.0), ("c", 6.0)]
        await asyncio.gather(*tasks)

    async def test_sleep_of_zero_or_less_does_not_wait_for_advance(self) -> None:
        # Given a loop that is behind schedule and asks to sleep a negative time
        clock = ManualClock(start_s=5.0)
        # Then it returns without the test moving time (a deadline already reached is not waited for).
        async with asyncio.timeout(1.0):
            await clock.sleep(0.0)
            await clock.sleep(-0.3)
        assert clock.now_s() == 5.0

    async def test_cancelled_sleeper_does_not_break_advance(self) -> None:
        clock = ManualClock()
        gone = asyncio.create_task(clock.sleep(1.0))
        kept = asyncio.create_task(clock.sleep(1.0))
        await _settle()
        gone.cancel()
        await _settle()
        clock.advance(1.0)
        await _settle()
        assert gone.cancelled()
        assert kept.done() and kept.exception() is None

    async def test_sleeper_added_after_advance_waits_for_the_next(self) -> None:
        clock = ManualClock()
        clock.advance(10.0)
        t = asyncio.create_task(clock.sleep(1.0))
        await _settle()
        clock.advance(0.5)
        await _settle()
        assert not t.done()
        clock.advance(0.5)
        await _settle()
        assert t.done()


def _fit_exactly(clock: LinkClock, rate: float, offset_s: float) -> None:
    """Feed the estimator samples of remote = rate * local + offset from the last second of real time."""
    now = time.monotonic()
    for k in range(21):
        t = now - 1.0 + 0.05 * k
        clock.sync.add_timestamp(t, rate * t + offset_s)


class TestLinkClock:
    def test_before_sync_it_is_the_local_monotonic_clock(self) -> None:
        clock = LinkClock()
        before = time.monotonic()
        t = clock.now_s()
        after = time.monotonic()
        assert before <= t <= after
        assert clock.rate == 1.0

    @pytest.mark.parametrize(("rate", "offset_s"), [(1.0, 1234.5), (20.0, 100.0)])
    def test_follows_the_fitted_remote_clock(self, rate: float, offset_s: float) -> None:
        # Given an estimate of an autopilot clock running at `rate`
        clock = LinkClock(TimeSyncEstimator())
        _fit_exactly(clock, rate, offset_s)
        # Then now_s reads that clock, and local_now_s still reads the host's.
        before = time.monotonic()
        t = clock.now_s()
        after = time.monotonic()
        assert rate * before + offset_s - 1e-6 <= t <= rate * after + offset_s + 1e-6
        assert clock.rate == pytest.approx(rate)
        assert before <= clock.local_now_s()

    def test_refinement_never_steps_time_back_within_a_boot(self) -> None:
        # Given a synced clock that has been read
        clock = LinkClock()
        _fit_exactly(clock, 1.0, 500.0)
        t1 = clock.now_s()
        # When a refinement moves the estimate 0.5 s earlier, reads hold at the last value
        clock.sync.offset_s -= 0.5
        assert clock.now_s() >= t1
        # But a step back beyond a second (a reboot) is followed.
        clock.sync.offset_s -= 5.0
        assert clock.now_s() < t1 - 4.0

    async def test_sleep_sleeps_autopilot_time(self) -> None:
        # Given an autopilot clock at 20x real time (so 0.5 s of its time is 25 ms here)
        clock = LinkClock()
        _fit_exactly(clock, 20.0, 0.0)
        t0 = clock.now_s()
        # When sleeping 0.5 s of autopilot time, at least that much autopilot time has passed after.
        async with asyncio.timeout(5.0):
            await clock.sleep(0.5)
        assert clock.now_s() - t0 >= 0.5

    async def test_sleep_of_zero_or_less_returns(self) -> None:
        clock = LinkClock()
        async with asyncio.timeout(1.0):
            await clock.sleep(0.0)
            await clock.sleep(-2.0)


async def test_monotonic_clock_sleeps_and_reads_monotonic_time() -> None:
    clock = MonotonicClock()
    t0 = clock.now_s()
    async with asyncio.timeout(1.0):
        await clock.sleep(-1.0)  # negative is clamped to zero, not an error
        await clock.sleep(0.01)
    assert clock.now_s() >= t0 + 0.01
