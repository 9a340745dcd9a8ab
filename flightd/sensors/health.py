"""Frame-source health (pure): counts received, dropped and late frames and says when a source
has stalled or died, from frame timestamps and the caller's clock readings."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class SourceState(enum.StrEnum):
    WAITING = "waiting"  # no frame yet
    OK = "ok"
    STALLED = "stalled"  # no frame for stall_timeout_s
    DEAD = "dead"  # no frame for dead_timeout_s, or the backend ended


@dataclass(slots=True)
class SourceHealth:
    name: str
    nominal_rate_hz: float
    stall_timeout_s: float = 0.5
    dead_timeout_s: float = 5.0
    late_after_s: float = 0.1  # a frame older than this when it arrives counts as late
    received: int = 0
    dropped: int = 0  # gaps in frame ids
    late: int = 0
    rejected: int = 0  # malformed frames (NaN-only, wrong shape)
    last_frame_id: int = -1
    last_t_s: float = float("nan")
    last_arrival_s: float = float("nan")
    state: SourceState = SourceState.WAITING
    ended: bool = False

    def on_frame(self, frame_id: int, t_s: float, now_s: float) -> None:
        if self.last_frame_id >= 0 and frame_id > self.last_frame_id + 1:
            self.dropped += frame_id - self.last_frame_id - 1
        self.last_frame_id = frame_id
        if now_s - t_s > self.late_after_s:
            self.late += 1
        self.received += 1
        self.last_t_s = t_s
        self.last_arrival_s = now_s

    def update(self, now_s: float) -> SourceState:
        """The state at `now_s`; the caller logs transitions."""
        if self.ended:
            self.state = SourceState.DEAD
        elif self.received == 0:
            self.state = SourceState.WAITING
        else:
            silent = now_s - self.last_arrival_s
            if silent < 0 or silent <= self.stall_timeout_s:  # a clock step back is not a stall
                self.state = SourceState.OK
            elif silent <= self.dead_timeout_s:
                self.state = SourceState.STALLED
            else:
                self.state = SourceState.DEAD
        return self.state

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "state": str(self.state),
            "received": self.received,
            "dropped": self.dropped,
            "late": self.late,
            "rejected": self.rejected,
            "last_t_s": self.last_t_s,
        }
