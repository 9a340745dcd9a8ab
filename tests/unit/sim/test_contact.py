"""The wall contact model: spring on the wall and block face, a hole that holds a seated tip."""

from __future__ import annotations

import numpy as np

from flightd.perception.extrinsics import RigExtrinsics
from flightd.sim.contact import ContactConfig, WallContact
from flightd.sim.scenario import Scenario

LEVEL = (1.0, 0.0, 0.0, 0.0)


def _contact() -> tuple[WallContact, np.ndarray]:
    sc = Scenario()
    rig = RigExtrinsics(sc.rig)
    c = WallContact(ContactConfig(), sc.scene, rig, lambda: 0.0)
    tip_b = rig.p_tip_body(0.0)
    return c, tip_b


def _body_for_tip(tip_b: np.ndarray, tip_world: np.ndarray) -> tuple[float, float, float]:
    p = tip_world - tip_b  # level attitude: body axes = NED
    return (float(p[0]), float(p[1]), float(p[2]))


def test_no_force_in_free_air_and_a_spring_on_the_bare_wall() -> None:
    c, tip_b = _contact()
    hole = c.hole_centres_world()[0]
    free = _body_for_tip(tip_b, hole + np.array([-0.2, 0.0, 0.0]))
    assert c(free, (0.0, 0.0, 0.0), LEVEL) == (0.0, 0.0, 0.0)
    # 10 cm beside the block, 2 mm into the wall (wall at x = 3.0, tip radius 1.5 mm)
    wall_tip = np.array([3.0 - 0.0015 + 0.002, hole[1] + 0.1, hole[2]])
    f = c(_body_for_tip(tip_b, wall_tip), (0.0, 0.0, 0.0), LEVEL)
    assert f[0] < 0.0 and abs(f[0] - (-3000.0 * 0.002)) < 1e-6  # pushes back, k * delta
    assert c.truth().touching and not c.truth().in_hole


def test_the_block_face_stops_the_tip_short_of_the_wall_unless_it_is_in_the_hole() -> None:
    c, tip_b = _contact()
    hole = c.hole_centres_world()[0]  # on the face, 1 cm proud of the wall
    beside = hole + np.array([0.0015 - 0.0015 + 0.001, 0.006, 0.0])  # 6 mm off-centre: on the face
    f = c(_body_for_tip(tip_b, beside - np.array([0.0015, 0.0, 0.0])), (0.0, 0.0, 0.0), LEVEL)
    assert f[0] < -1.0  # 1 mm into the face
    centred = hole + np.array([0.004, 0.001, 0.0])  # past the face, inside the capture radius
    f = c(_body_for_tip(tip_b, centred), (0.0, 0.0, 0.0), LEVEL)
    assert f == (0.0, 0.0, 0.0) and c.truth().in_hole
    # pushed sideways beyond the free play, the hole wall pushes back
    sideways = hole + np.array([0.004, 0.004, 0.0])
    f = c(_body_for_tip(tip_b, sideways), (0.0, 0.0, 0.0), LEVEL)
    assert f[1] < 0.0 and c.truth().in_hole
    assert abs(c.truth().lateral_error_m - 0.004) < 1e-9


def test_friction_opposes_sliding_on_the_wall() -> None:
    c, tip_b = _contact()
    hole = c.hole_centres_world()[0]
    wall_tip = np.array([3.0 - 0.0015 + 0.002, hole[1] + 0.1, hole[2]])
    f = c(_body_for_tip(tip_b, wall_tip), (0.0, 0.2, 0.0), LEVEL)
    assert f[1] < 0.0 and abs(f[1]) <= 0.3 * abs(f[0]) + 1e-9


def test_the_truth_record_is_plain_json() -> None:
    import json

    from flightd.sim.autopilot import Autopilot

    sc = Scenario()
    ap = Autopilot(sc, seed=0)
    rig = RigExtrinsics(sc.rig)
    ap.attach_contact(WallContact(ContactConfig(), sc.scene, rig, lambda: 0.0))
    ap.vehicle.contact_force(ap.vehicle.p_ned_m, (0.0, 0.0, 0.0), LEVEL)  # type: ignore[misc]
    rec = ap.truth_record()
    assert json.loads(json.dumps(rec))["touching"] is False
    assert "target_true_body_m" in rec
