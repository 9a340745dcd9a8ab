"""Unix time on the autopilot's clock, for the recorder's log times (pure: clocks are passed in).

flightd's stamps (`t_s`) are the autopilot's boot seconds as the LinkClock estimates them. A
recording wants Unix time, so that Foxglove shows real dates, on that same clock, so that a stamp
and a log time are one base. `UnixTime` keeps the offset (Unix s = boot s + offset). Its source is
chosen once, the first time one is ready, and kept, so the timeline never changes base midway:

1. `system_time`: the autopilot's own SYSTEM_TIME (time_unix_usec - time_boot_ms; PX4 and the
   simulator send it, ArduPilot once it has GPS time), as the link last heard it; taken when it
   is heard within WAIT_SYSTEM_TIME_S of the link clock's sync;
2. `timesync`: the link clock is synced (TIMESYNC and message stamps) but no SYSTEM_TIME came: the
   host's UTC is pinned to the boot clock once (again after a re-anchor, a rebooted autopilot), so
   Unix time then runs at the autopilot's rate;
3. `host`: no sync within GIVE_UP_S of the first question (a sensors-only recording, no link):
   the host's UTC.

Until a source is chosen `offset()` and `now_ns()` return None: the recorder leaves those first
messages out (counted) rather than put them on a base the flight then leaves. `now_ns()` never
steps back (a small back-step of a refined offset holds until time passes it), so the log times
are non-decreasing over the whole file.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

SYSTEM_TIME, TIMESYNC, HOST = "system_time", "timesync", "host"
WAIT_SYSTEM_TIME_S = 2.5  # wall s after the sync to hear a SYSTEM_TIME (PX4 sends it at 1 Hz)
GIVE_UP_S = 5.0  # wall s without a sync before the host's UTC is taken


class UnixTime:
    def __init__(
        self,
        clock: Any,
        autopilot_offset_s: Callable[[], float | None] = lambda: None,
        wall_s: Callable[[], float] = time.time,
        mono_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.clock = clock  # LinkClock (now_s(), sync.synced, sync.epoch)
        self.autopilot_offset_s = autopilot_offset_s
        self.wall_s = wall_s
        self.mono_s = mono_s
        self.source: str | None = None
        self._first_s: float | None = None
        self._synced_s: float | None = None
        self._pinned: tuple[int, float] | None = None  # (sync epoch, offset) of `timesync`
        self._last_ap: float | None = None
        self._last_ns = 0

    def _synced(self) -> bool:
        return bool(getattr(getattr(self.clock, "sync", None), "synced", False))

    def _choose(self) -> str | None:
        now = self.mono_s()
        if self._first_s is None:
            self._first_s = now
        synced = self._synced()
        if synced and self._synced_s is None:
            self._synced_s = now
        ap = self.autopilot_offset_s()
        if synced and ap is not None and math.isfinite(ap):
            return SYSTEM_TIME
        if synced and self._synced_s is not None and now - self._synced_s >= WAIT_SYSTEM_TIME_S:
            return TIMESYNC
        if not synced and now - self._first_s >= GIVE_UP_S:
            return HOST
        return None

    def offset(self) -> tuple[float, str] | None:
        """(offset, source): Unix s = daemon-clock s + offset; None until a source is chosen."""
        if self.source is None:
            self.source = self._choose()
            if self.source is None:
                return None
        if self.source == SYSTEM_TIME:
            ap = self.autopilot_offset_s()
            if ap is not None and math.isfinite(ap):
                self._last_ap = ap
            return (self._last_ap if self._last_ap is not None else 0.0), SYSTEM_TIME
        if self.source == TIMESYNC:
            epoch = int(getattr(self.clock.sync, "epoch", 0))
            if self._pinned is None or self._pinned[0] != epoch:
                self._pinned = (epoch, self.wall_s() - self.clock.now_s())
            return self._pinned[1], TIMESYNC
        return self.wall_s() - self.clock.now_s(), HOST

    def now_ns(self) -> int | None:
        off = self.offset()
        if off is None:
            return None
        t_ns = round((self.clock.now_s() + off[0]) * 1e9)
        self._last_ns = max(self._last_ns, t_ns)
        return self._last_ns
