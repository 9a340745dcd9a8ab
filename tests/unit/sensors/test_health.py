"""Source health: waiting -> ok -> stalled -> dead, with drop and late counting."""

from __future__ import annotations

from flightd.sensors.health import SourceHealth, SourceState


def test_state_transitions_and_counters():
    h = SourceHealth("cam", 30.0, stall_timeout_s=0.5, dead_timeout_s=5.0, late_after_s=0.1)
    assert h.update(0.0) is SourceState.WAITING
    h.on_frame(1, 0.0, 0.01)
    assert h.update(0.2) is SourceState.OK
    h.on_frame(4, 0.1, 0.3)  # frames 2 and 3 never came; arrived 0.2 s after capture: late
    assert h.dropped == 2 and h.late == 1
    assert h.update(1.0) is SourceState.STALLED
    assert h.update(6.0) is SourceState.DEAD
    h.on_frame(5, 6.0, 6.01)
    assert h.update(6.05) is SourceState.OK
    h.ended = True
    assert h.update(6.05) is SourceState.DEAD
