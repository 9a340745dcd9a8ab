"""Unix time on the autopilot's clock, for the recorder's log times (pure: clocks are passed in).

flightd's stamps (`t_s`) are the autopilot's boot seconds as the LinkClock estimates them. A
recording wants Unix time, so that Foxglove shows real dates, on that same clock, so that a stamp
and a log time are one base. `UnixTime` keeps the offset (Unix s = boot s + offset), from the best
source at hand:

1. `system_time`: the autopilot's own SYSTEM_TIME (time_unix_usec - time_boot_ms; PX4 and the
   simulator send it, ArduPilot once it has GPS time), as the link last heard it;
2. `timesync`: the link clock is synced (TIMESYNC and message stamps), but the autopilot knows no
   Unix time: the host's UTC is pinned to the boot clock once, at the first synced reading (again
   after a re-anchor, a rebooted autopilot), so Unix time then runs at the autopilot's rate;
3. `host`: no sync yet: the host's UTC.

`now_ns()` is the daemon clock's present instant in Unix ns and never steps back (a later, better
offset that lands behind an earlier reading holds until time passes it), so the recorder's log
times are non-decreasing over the whole file.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

SYSTEM_TIME, TIMESYNC, HOST = "system_time", "timesync", "host"


class UnixTime:
    def __init__(
        self,
        clock: Any,
        autopilot_offset_s: Callable[[], float | None] = lambda: None,
        wall_s: Callable[[], float] = time.time,
    ) -> None:
        self.clock = clock  # LinkClock (now_s(), sync.synced, sync.epoch)
        self.autopilot_offset_s = autopilot_offset_s
        self.wall_s = wall_s
        self._pinned: tuple[int, float] | None = None  # (sync epoch, offset)
        self._last_ns = 0

    def offset(self) -> tuple[float, str]:
        """(offset, source): Unix s = daemon-clock s + offset."""
        sync = getattr(self.clock, "sync", None)
        synced = bool(getattr(sync, "synced", False))
        ap = self.autopilot_offset_s()
        if synced and ap is not None and math.isfinite(ap):
            return ap, SYSTEM_TIME
        if synced:
            epoch = int(getattr(sync, "epoch", 0))
            if self._pinned is None or self._pinned[0] != epoch:
                self._pinned = (epoch, self.wall_s() - self.clock.now_s())
            return self._pinned[1], TIMESYNC
        return self.wall_s() - self.clock.now_s(), HOST

    def now_ns(self) -> int:
        off, _src = self.offset()
        t_ns = round((self.clock.now_s() + off) * 1e9)
        self._last_ns = max(self._last_ns, t_ns)
        return self._last_ns
