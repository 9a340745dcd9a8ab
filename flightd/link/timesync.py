"""Estimate of the autopilot's clock from here (pure: the caller supplies every time).

Model: remote_s = rate * local_s + offset_s, fitted by least squares over a sliding window of
samples. Samples come from TIMESYNC round trips (remote time at the midpoint of the round trip) and
from message timestamps (time_usec / time_boot_ms at arrival). `rate` is 1 against a real autopilot
and the speed-up factor against a SITL faster than real time. A step back of the remote clock by
more than RESET_JUMP_S means the autopilot rebooted: the window restarts and `epoch` counts it.
"""

from __future__ import annotations

from collections import deque

RESET_JUMP_S = 1.0  # remote time going back this far is a reboot, not jitter
MIN_SPACING_S = 0.02  # keep at most one sample per 20 ms of local time in the window
WINDOW = 64  # samples in the fit (about 1.3 s at full sample rate, more when sparse)
MIN_SPAN_FOR_RATE_S = 0.3  # local span needed before the rate is fitted rather than assumed 1
MAX_RTT_S = 0.5  # TIMESYNC round trips slower than this carry no useful timing
RATE_LIMITS = (0.01, 1000.0)


class TimeSyncEstimator:
    def __init__(self) -> None:
        self._samples: deque[tuple[float, float]] = deque(maxlen=WINDOW)
        self.rate = 1.0
        self.offset_s = 0.0
        self.synced = False
        self.epoch = 0
        self.last_remote_s = float("-inf")
        self.rtt_s = float("nan")
        self.rejected = 0

    def remote_from_local(self, local_s: float) -> float:
        if not self.synced:
            return local_s
        return self.rate * local_s + self.offset_s

    def local_from_remote(self, remote_s: float) -> float:
        if not self.synced:
            return remote_s
        return (remote_s - self.offset_s) / self.rate

    def add_roundtrip(self, local_sent_s: float, remote_s: float, local_recv_s: float) -> bool:
        """A TIMESYNC answer: we sent at local_sent_s, the peer stamped remote_s, it arrived at local_recv_s."""
        rtt = local_recv_s - local_sent_s
        if not (0.0 <= rtt <= MAX_RTT_S) or remote_s != remote_s:
            self.rejected += 1
            return False
        self.rtt_s = rtt
        self._add(0.5 * (local_sent_s + local_recv_s), remote_s, force=True)
        return True

    def add_timestamp(self, local_recv_s: float, remote_s: float) -> None:
        """A message stamped remote_s by the autopilot arrived at local_recv_s."""
        if remote_s != remote_s or remote_s < 0.0:
            self.rejected += 1
            return
        self._add(local_recv_s, remote_s, force=False)

    def _add(self, local_s: float, remote_s: float, *, force: bool) -> None:
        if remote_s < self.last_remote_s - RESET_JUMP_S:
            self._samples.clear()
            self.synced = False
            self.rate = 1.0
            self.epoch += 1
            self.last_remote_s = float("-inf")
        self.last_remote_s = max(self.last_remote_s, remote_s)
        if self._samples and not force and local_s - self._samples[-1][0] < MIN_SPACING_S:
            return
        self._samples.append((local_s, remote_s))
        self._fit()

    def _fit(self) -> None:
        n = len(self._samples)
        mean_l = sum(s[0] for s in self._samples) / n
        mean_r = sum(s[1] for s in self._samples) / n
        span = self._samples[-1][0] - self._samples[0][0]
        if n >= 3 and span >= MIN_SPAN_FOR_RATE_S:
            sxx = sum((s[0] - mean_l) ** 2 for s in self._samples)
            sxy = sum((s[0] - mean_l) * (s[1] - mean_r) for s in self._samples)
            if sxx > 0.0:
                lo, hi = RATE_LIMITS
                self.rate = min(hi, max(lo, sxy / sxx))
        self.offset_s = mean_r - self.rate * mean_l
        self.synced = True
