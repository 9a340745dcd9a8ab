"""The simulated autopilot's GPS-denied estimator: vision odometry drives its position, without
vision it dead-reckons on the IMU and then reports no position at all (as PX4 without aiding)."""

from __future__ import annotations

import math

import pytest

from flightd.link.codec import MavCodec, mavlink
from flightd.sim.autopilot import LINK_OFFBOARD, Autopilot
from flightd.sim.scenario import scenario_from_dict
from flightd.sim.vehicle import G_MPS2, Estimate, ImuSample
from flightd.sim.vision_fusion import MAV_FRAME_LOCAL_FRD, VisionFusion, VisionSample

DT = 0.005
LEVEL = (1.0, 0.0, 0.0, 0.0)
AT_REST = ImuSample((0.0, 0.0, -G_MPS2), (0.0, 0.0, 0.0))


def ahrs(q=LEVEL) -> Estimate:
    return Estimate((9.0, 9.0, 9.0), (0.0, 0.0, 0.0), q, (0.0, 0.0, 0.0), 0)


def vis(t_s, p, v=None, q=LEVEL, reset=0) -> VisionSample:
    return VisionSample(t_s, p, v, q, False, reset)


def run(f: VisionFusion, t0: float, seconds: float, imu=AT_REST, q=LEVEL) -> tuple[float, Estimate]:
    t = t0
    est = None
    for _ in range(round(seconds / DT)):
        t += DT
        est = f.step(t, ahrs(q), imu, DT)
    assert est is not None
    return t, est


def test_no_position_until_vision_then_it_is_the_vision_pose():
    # Given a fusion that has only dead-reckoned
    f = VisionFusion(timeout_s=0.5, gain=0.5)
    t, _ = run(f, 0.0, 1.0)
    assert not f.valid(t)
    # When the first vision sample arrives, then the estimate is the vision pose (not the AHRS's)
    f.on_vision(vis(t, (1.0, 2.0, -1.5), (0.1, 0.0, 0.0)), t)
    assert f.valid(t)
    t, est = run(f, t, DT)
    assert est.p_ned_m == pytest.approx((1.0 + 0.1 * DT, 2.0, -1.5), abs=1e-6)
    assert est.q_wxyz == LEVEL  # attitude stays the AHRS's
    assert f.resets == 1 and est.reset_counter == 1


def test_converges_to_a_moved_vision_position_and_ignores_the_ahrs_position():
    f = VisionFusion(timeout_s=0.5, gain=0.5)
    f.on_vision(vis(0.0, (0.0, 0.0, -1.0)), 0.0)
    t = 0.0
    for _ in range(30):  # 1 s of 30 Hz vision at 10 cm north of where the IMU says
        t, est = run(f, t, 1 / 30)
        f.on_vision(vis(t, (0.1, 0.0, -1.0), (0.0, 0.0, 0.0)), t)
    t, est = run(f, t, DT)
    assert est.p_ned_m[0] == pytest.approx(0.1, abs=2e-3)
    assert math.hypot(*est.v_ned_mps) < 0.01


def test_delayed_vision_is_fused_against_the_state_at_its_capture_time():
    # Given a vehicle flying north at 1 m/s (IMU at rest: constant velocity), vision exact but 100 ms late
    f = VisionFusion(timeout_s=0.5, gain=1.0)
    f.on_vision(vis(0.0, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0)), 0.0)
    t = 0.0
    for _ in range(20):
        t, est = run(f, t, 1 / 30)
        f.on_vision(vis(t - 0.1, (t - 0.1, 0.0, -1.0), (1.0, 0.0, 0.0)), t)
    # Then the present estimate is the present truth, not the 100 ms old one
    t, est = run(f, t, DT)
    assert est.p_ned_m[0] == pytest.approx(t, abs=1e-3)


def test_without_vision_it_drifts_and_then_reports_no_position():
    f = VisionFusion(timeout_s=0.5, gain=0.5)
    f.on_vision(vis(0.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), 0.0)
    biased = ImuSample((0.05, 0.0, -G_MPS2), (0.0, 0.0, 0.0))  # 0.05 m/s² accelerometer bias
    t, est = run(f, 0.0, 0.4, imu=biased)
    assert f.valid(t)
    t, est = run(f, t, 1.6, imu=biased)
    assert not f.valid(t)
    assert est.p_ned_m[0] == pytest.approx(0.5 * 0.05 * 2.0**2, rel=0.05)  # p = a t² / 2


def test_frd_vision_frame_is_rotated_onto_local_ned_by_the_yaw_difference():
    # The AHRS heads east (yaw 90 deg); the vision frame's x axis is the vehicle's forward at start
    q_east = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    f = VisionFusion()
    run(f, 0.0, DT, q=q_east)
    f.on_vision(VisionSample(0.0, (1.0, 0.0, 0.0), None, LEVEL, False, 0), 0.0)
    assert f.p[0] == pytest.approx(0.0, abs=1e-9) and f.p[1] == pytest.approx(1.0)


def _odometry(t_s: float, p, frame: int = MAV_FRAME_LOCAL_FRD, reset: int = 0):
    nan21 = [float("nan")] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        round(t_s * 1e6),
        frame,
        12,
        p[0],
        p[1],
        p[2],
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        nan21,
        nan21,
        reset,
        mavlink.MAV_ESTIMATOR_TYPE_VISION,
        100,
    )


def test_autopilot_position_comes_from_the_companion_vision_only():
    ap = Autopilot(
        scenario_from_dict({"odometry": {"source": "vision", "ekf_init_s": 0.0, "vision_timeout_s": 0.3}})
    )
    tx, rx = MavCodec(1, 191), MavCodec(1, 1)  # the companion shares the vehicle's system id
    for _ in range(100):
        ap.step()
    # Without vision: no position, no arming
    assert not ap.ekf_ready and ap._msg_local_position_ned() is None and ap._msg_odometry() is None
    # With vision ODOMETRY at 30 Hz: the autopilot reports the vision position
    for _ in range(30):
        for m in rx.decode(tx.encode(_odometry(ap.t_s, (0.5, -0.25, -0.02))), datagram=True):
            ap.handle(m, LINK_OFFBOARD)
        for _ in range(7):
            ap.step()
    lp = ap._msg_local_position_ned()
    assert lp is not None and (lp.x, lp.y) == pytest.approx((0.5, -0.25), abs=0.01)
    assert ap.status()["vision"]["fused"] == 30 and ap.truth_record()["vision_fused"] == 30
    assert ap.truth_record()["p_ned_m"][0] == pytest.approx(0.0)  # the truth log keeps the truth
    # When vision stops: after the timeout the position is gone again
    for _ in range(80):
        ap.step()
    assert not ap.ekf_ready and ap._msg_local_position_ned() is None


def test_default_scenario_ignores_companion_odometry():
    ap = Autopilot(scenario_from_dict({}))
    tx, rx = MavCodec(1, 191), MavCodec(1, 1)
    for _ in range(300):
        ap.step()
    for m in rx.decode(tx.encode(_odometry(ap.t_s, (5.0, 5.0, -1.0))), datagram=True):
        ap.handle(m, LINK_OFFBOARD)
    ap.step()
    lp = ap._msg_local_position_ned()
    assert lp is not None and abs(lp.x) < 0.05
    assert ap.vision is None and "vision" not in ap.status()
