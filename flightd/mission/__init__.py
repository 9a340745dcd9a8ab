"""Mission: the task state machine of the peg-insertion mission (DESIGN.md "Mission state
machine"): which policies run, their weights and the distance reference, with every state change
and its reason."""

from flightd.mission.core import (
    POLICY_WEIGHTS,
    TRANSITIONS,
    AbortReason,
    DistanceMode,
    MissionCommand,
    MissionCommandKind,
    MissionConfig,
    MissionCore,
    MissionEvent,
    MissionInputs,
    MissionOutput,
    MissionState,
    PolicyWeights,
)

__all__ = [
    "POLICY_WEIGHTS",
    "TRANSITIONS",
    "AbortReason",
    "DistanceMode",
    "MissionCommand",
    "MissionCommandKind",
    "MissionConfig",
    "MissionCore",
    "MissionEvent",
    "MissionInputs",
    "MissionOutput",
    "MissionState",
    "PolicyWeights",
]
