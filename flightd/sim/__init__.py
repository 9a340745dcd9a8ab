"""Simulated PX4-like autopilot (`flightd sim`): SITL-style MAVLink on UDP, fully actuated vehicle.

Layout: `vehicle` (pure rigid-body dynamics and sensor models), `autopilot` (pure PX4-like logic:
modes, arming, offboard rules, failsafe, servo, params, commands, telemetry), `streams` (per-link
message rates in sim time), `scenario` (validated YAML set-up), `server` (asyncio sockets and
pacing), `main` (the command line). Frames: local NED world, FRD body, quaternions (w, x, y, z).
"""

from __future__ import annotations

from flightd.sim.scenario import Scenario, load_scenario

__all__ = ["Scenario", "load_scenario", "main"]


def main(argv: list[str] | None = None) -> int:
    """`flightd sim` entry point (imported lazily so `python -m flightd.sim.main` runs cleanly)."""
    from flightd.sim.main import main as _main

    return _main(argv)
