"""The mission controller's wall distance between ToF frames: the last plane, moved with the
vehicle's velocity by its age (n . x + d = 0 seen from a body displaced by v dt has d' = d + n . v dt)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.control.limits import Limits
from flightd.control.policies import PoliciesConfig
from flightd.mission.controller import MissionController, PlaneBody
from flightd.mission.core import MissionConfig
from flightd.msgs import Odometry
from flightd.perception.extrinsics import RigExtrinsics

LIMITS = Limits(max_accel_mps2=3.0, max_velocity_mps=1.0, max_tilt_rad=math.radians(30), max_altitude_m=10.0)


def controller() -> MissionController:
    return MissionController(MissionConfig(), PoliciesConfig(), RigExtrinsics(), LIMITS)


@pytest.mark.parametrize(
    ("v_north_mps", "age_s", "tip_m"),
    [
        (1.0, 0.4, 0.6),  # towards the wall at 1 m/s: 1 m - 0.4 m (not 1.4 m)
        (-0.5, 0.3, 1.15),  # away from it at 0.5 m/s: 1 m + 0.15 m
        (0.0, 0.45, 1.0),  # hovering: the plane stays
    ],
)
def test_an_old_plane_moves_with_the_vehicle_velocity(v_north_mps: float, age_s: float, tip_m: float) -> None:
    # Given: the default rig, its tip 1 m ahead of the body origin ...
    ctrl = controller()
    assert np.allclose(ctrl.rig.p_tip_body(0.0), (1.0, 0.0, 0.0))
    # ... and a wall 2 m north of the body origin (1 m from the tip), level, seen at t = 0
    n_b = np.array([-1.0, 0.0, 0.0])  # from the wall towards the vehicle
    ctrl.plane = PlaneBody(0.0, n_b, 2.0)
    # When: the controller steps age_s later, the vehicle flying north at v_north_mps
    odom = Odometry(age_s, (0.0, 0.0, -1.5), (v_north_mps, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    out = ctrl.step(age_s, odom, None, 0.0, math.nan, True)
    # Then: the tip is 1 m - v age from the wall
    assert out.wall_distance_m == pytest.approx(tip_m, abs=1e-9)


@pytest.mark.parametrize("wall_yaw_deg", [0.0, 12.0, -25.0])
def test_the_tip_to_normal_angle_of_an_angled_wall(wall_yaw_deg: float) -> None:
    # Given the default rig (tip axis = body forward at arm angle 0) and a wall turned by wall_yaw_deg
    ctrl = controller()
    a = math.radians(wall_yaw_deg)
    n_b = np.array([-math.cos(a), -math.sin(a), 0.0])  # out of the wall, towards the vehicle
    ctrl.plane = PlaneBody(0.0, n_b, 2.0)
    odom = Odometry(0.01, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    out = ctrl.step(0.01, odom, None, 0.0, math.nan, True)
    # Then the angle the mission checks before APPROACH is the wall's yaw to the body
    assert out.square_error_deg == pytest.approx(abs(wall_yaw_deg), abs=1e-6)
    # and with no plane it is unknown
    ctrl.plane = None
    assert math.isnan(ctrl.step(0.02, odom, None, 0.0, math.nan, True).square_error_deg)
