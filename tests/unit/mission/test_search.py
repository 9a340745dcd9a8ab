"""ACQUIRE searches when nothing suitable is confirmed: a heading sweep within +-search_yaw_max_deg,
after acquire_min_s, until a target is found (the ALIGN reason says which and why) or the acquire
timeout starts the existing retry; with no search configured ACQUIRE only hovers, as before."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from flightd.mission import MissionCommandKind, MissionConfig, MissionState
from flightd.mission.controller import target_why
from flightd.tracking import TargetState, TrackEstimate

from .test_core import Sim, cmd

S = MissionState
SEARCH = MissionConfig(
    acquire_min_s=3.0, acquire_timeout_s=40.0, search_yaw_max_deg=30.0, search_yaw_rate_dps=6.0
)


def test_acquire_sweeps_the_heading_within_its_limits_after_settling() -> None:
    sim = Sim(SEARCH)
    sim.target_from_s = math.inf
    sim.tick(commands=(cmd(MissionCommandKind.ENGAGE),))
    yaws, rates, ts = [], [], []
    while sim.t_s < 38.0:
        out = sim.tick()
        assert out.state is S.ACQUIRE
        yaws.append(out.search_yaw_rad)
        rates.append(out.search_yaw_rate_radps)
        ts.append(out.t_s)
    y, t = np.degrees(yaws), np.array(ts)
    assert np.all(y[t < 3.0] == 0.0)  # still while the view settles
    assert y.max() <= 30.0 + 1e-9 and y.min() >= -30.0 - 1e-9
    assert y.max() > 29.5 and y.min() < -29.5  # both sides reached within one sweep (3 + 20 s)
    assert t[np.argmax(y)] < t[np.argmin(y)]  # right first, then left
    steps = np.diff(y)
    assert np.abs(steps).max() <= 6.0 * 0.02 + 1e-6  # no jump: the rate limit holds
    # the feed-forward rate agrees with the sweep's slope
    moving = np.abs(np.degrees(rates[1:])) > 0
    assert np.allclose(np.sign(steps[moving]), np.sign(np.array(rates[1:])[moving]))
    assert "searching" in sim.out.waiting_for


def test_without_a_search_acquire_only_hovers() -> None:
    sim = Sim(dataclasses.replace(SEARCH, search_yaw_max_deg=0.0))
    sim.target_from_s = math.inf
    sim.tick(commands=(cmd(MissionCommandKind.ENGAGE),))
    while sim.t_s < 20.0:
        out = sim.tick()
        assert out.search_yaw_rad == 0.0 and out.search_yaw_rate_radps == 0.0


def test_a_target_found_while_searching_stops_the_sweep_and_says_why() -> None:
    sim = Sim(SEARCH)
    sim.target_from_s = 9.0
    sim.tick(commands=(cmd(MissionCommandKind.ENGAGE),))
    why = "track 7, chosen by identity: block evidence 0.62 over 40 detections"
    out = sim.run_until(S.ALIGN, target_why=why)
    (event,) = [e for e in out.events if e.to_state is S.ALIGN]
    assert "after searching 6.0 s" in event.reason and why in event.reason
    assert out.search_yaw_rad == 0.0


def test_the_search_keeps_the_acquire_timeout_and_its_retries() -> None:
    sim = Sim(SEARCH)
    sim.target_from_s = math.inf
    sim.tick(commands=(cmd(MissionCommandKind.ENGAGE),))
    while sim.core.attempt < 2:
        assert sim.t_s < 45.0, "no retry"
        out = sim.tick()
    recover = [e for o in sim.log for e in o.events if e.to_state is S.RECOVER]
    assert len(recover) == 1 and recover[0].reason.startswith("acquire_timeout") and recover[0].t_s >= 40.0
    assert out.state is S.ACQUIRE and out.attempt == 2 and out.retries == 1
    # the retry's sweep starts again from its own settle time
    assert out.search_yaw_rad == 0.0


def test_target_why_names_the_track_and_its_evidence() -> None:
    nan3 = (math.nan,) * 3
    est = TrackEstimate(
        1.0, 4, True, TargetState.FOUND, True, True, nan3, nan3, nan3, nan3, nan3, 1.0, True, 30, 1.0,
        evidence=0.5, evidence_hits=30, chosen_by="identity",
    )  # fmt: skip
    assert target_why(est) == "track 4, chosen by identity: block evidence 0.50 over 30 detections"
    assert target_why(dataclasses.replace(est, chosen_by="")) == ""
    assert target_why(None) == ""
