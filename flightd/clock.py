"""Time sources.

Every timestamp inside flightd is seconds on one clock. In flight that clock is the autopilot's
boot clock as estimated locally (`LinkClock`, fed by TIMESYNC and message timestamps): odometry,
setpoints and timeouts then share one base, and a SITL running at 20x real time drives the daemon at
20x too. Tests use `ManualClock`, where time moves only when the test says so.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol

from flightd.link.timesync import TimeSyncEstimator


class Clock(Protocol):
    def now_s(self) -> float: ...

    async def sleep(self, dt_s: float) -> None: ...


class MonotonicClock:
    """The host's monotonic clock."""

    def now_s(self) -> float:
        return time.monotonic()

    async def sleep(self, dt_s: float) -> None:
        await asyncio.sleep(max(0.0, dt_s))


class ManualClock:
    """Clock driven by the test: `advance()` moves time and wakes sleepers whose deadline passed."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = start_s
        self._sleepers: list[tuple[float, asyncio.Future[None]]] = []

    def now_s(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> None:
        self._now_s += dt_s
        still: list[tuple[float, asyncio.Future[None]]] = []
        for deadline, fut in self._sleepers:
            if deadline <= self._now_s:
                if not fut.done():
                    fut.set_result(None)
            else:
                still.append((deadline, fut))
        self._sleepers = still

    async def sleep(self, dt_s: float) -> None:
        if dt_s <= 0.0:
            # The deadline has already passed: yield once, as asyncio.sleep(0) does, but never wait
            # for an advance() (a loop behind schedule would otherwise stall until the test moves time).
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._sleepers.append((self._now_s + dt_s, fut))
        await fut


class LinkClock:
    """The autopilot's clock, seen from here.

    Before the first sample it runs as the local monotonic clock; afterwards it follows the
    TIMESYNC / message-timestamp estimate, including the rate (a SITL faster than real time).
    `sleep(dt_s)` sleeps `dt_s` of autopilot time.
    """

    MAX_SLEEP_CHUNK_S = 0.05  # re-evaluate the rate estimate at least this often while sleeping

    def __init__(self, estimator: TimeSyncEstimator | None = None) -> None:
        self.sync = estimator or TimeSyncEstimator()
        self._last_out_s = float("-inf")

    def local_now_s(self) -> float:
        return time.monotonic()

    def now_s(self) -> float:
        t = self.sync.remote_from_local(time.monotonic())
        # Monotonic within one autopilot boot: estimate refinements must not step time backwards.
        if t < self._last_out_s and self._last_out_s - t < 1.0:
            return self._last_out_s
        self._last_out_s = t
        return t

    @property
    def rate(self) -> float:
        return self.sync.rate

    def elapsed_since_local(self, local_s: float) -> float:
        """Autopilot seconds since the local monotonic instant `local_s` (needs only the rate, so it
        stays right across the first sync and across an autopilot reboot)."""
        return self.sync.rate * (time.monotonic() - local_s)

    async def sleep(self, dt_s: float) -> None:
        # Accumulate elapsed autopilot time chunk by chunk at the current rate estimate, instead of
        # comparing absolute times: the absolute clock jumps when it first syncs or the autopilot reboots.
        left = max(0.0, dt_s)
        while left > 0.0:
            rate = max(self.sync.rate, 1e-3)
            chunk_local = min(left / rate, self.MAX_SLEEP_CHUNK_S)
            t0 = time.monotonic()
            await asyncio.sleep(chunk_local)
            left -= (time.monotonic() - t0) * rate
