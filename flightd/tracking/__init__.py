"""Tracking: the target estimator (thesis 3.1.3): KDE initialisation, gating, update methods,
extrapolation at the odometry rate, reset, several targets with operator selection."""

from flightd.tracking.core import (
    ResetReason,
    TargetState,
    TargetTracker,
    TrackerConfig,
    TrackerStatus,
    TrackEstimate,
    kde_density,
    kde_mode,
    rigid_body_velocity_frd,
)

__all__ = [
    "ResetReason",
    "TargetState",
    "TargetTracker",
    "TrackEstimate",
    "TrackerConfig",
    "TrackerStatus",
    "kde_density",
    "kde_mode",
    "rigid_body_velocity_frd",
]
