"""Odometry from ODOMETRY (PX4) or composed from LOCAL_POSITION_NED + ATTITUDE_QUATERNION (ArduPilot)."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from flightd.geometry import quat_rotate
from flightd.link.codec import MavCodec, mavlink
from flightd.link.odometry import OdometryComposer

NAN9 = [math.nan] * 21


def roundtrip(msg):
    """Through the real codec, so field types are what arrives from a socket."""
    a, b = MavCodec(1, 1), MavCodec(1, 191)
    (m,) = b.decode(a.encode(msg))
    return m


def odometry_msg(t_us: int, p, q, v_body, w, child=12):
    return roundtrip(
        mavlink.MAVLink_odometry_message(t_us, 1, child, *p, list(q), *v_body, *w, NAN9, NAN9, 3, 1, 100)
    )


def test_odometry_velocity_in_body_frame_is_rotated_to_ned():
    # Given a vehicle yawed 90 degrees (facing east) flying forward at 1 m/s in its body frame
    q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    o = OdometryComposer().feed(odometry_msg(2_500_000, (1, 2, -3), q, (1.0, 0.0, 0.0), (0.0, 0.0, 0.1)))
    # Then it moves east in NED, at the message's time, with its reset counter
    assert o is not None and o.t_s == 2.5 and o.reset_counter == 3
    assert math.isclose(o.v_ned_mps[1], 1.0, abs_tol=1e-6) and abs(o.v_ned_mps[0]) < 1e-6
    assert o.source == "odometry"


def test_composed_from_local_position_and_attitude():
    c = OdometryComposer()
    q = (1.0, 0.0, 0.0, 0.0)
    assert c.feed(roundtrip(mavlink.MAVLink_attitude_quaternion_message(1000, *q, 0.1, 0.2, 0.3))) is None
    o = c.feed(roundtrip(mavlink.MAVLink_local_position_ned_message(1010, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0)))
    assert o is not None and o.source == "composed"
    assert o.p_ned_m == (1.0, 2.0, -3.0) and o.v_ned_mps == (0.5, 0.0, 0.0)
    assert math.isclose(o.w_frd_radps[2], 0.3, rel_tol=1e-6)
    assert math.isclose(o.t_s, 1.01)


def test_composed_rejects_stale_attitude_and_prefers_newer_imu_rates():
    c = OdometryComposer()
    c.feed(roundtrip(mavlink.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0.0, 0.0, 0.0)))
    # Attitude 0.5 s older than the position: no sample
    assert c.feed(roundtrip(mavlink.MAVLink_local_position_ned_message(1500, 0, 0, 0, 0, 0, 0))) is None
    assert c.rejected == 1
    c.feed(
        roundtrip(
            mavlink.MAVLink_highres_imu_message(1_505_000, 0, 0, 0, 0.0, 0.0, 0.7, 0, 0, 0, 0, 0, 0, 0, 0)
        )
    )
    c.feed(roundtrip(mavlink.MAVLink_attitude_quaternion_message(1500, 1, 0, 0, 0, 0.0, 0.0, 0.1)))
    c.feed(
        roundtrip(
            mavlink.MAVLink_highres_imu_message(1_505_000, 0, 0, 0, 0.0, 0.0, 0.7, 0, 0, 0, 0, 0, 0, 0, 0)
        )
    )
    o = c.feed(roundtrip(mavlink.MAVLink_local_position_ned_message(1510, 0, 0, 0, 0, 0, 0)))
    assert o is not None and math.isclose(o.w_frd_radps[2], 0.7, rel_tol=1e-6)


def test_once_odometry_arrives_local_position_is_not_composed_twice():
    c = OdometryComposer()
    c.feed(odometry_msg(1_000_000, (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), (0, 0, 0)))
    c.feed(roundtrip(mavlink.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0, 0, 0)))
    assert c.feed(roundtrip(mavlink.MAVLink_local_position_ned_message(1000, 0, 0, 0, 0, 0, 0))) is None


def test_nan_odometry_is_counted_and_dropped():
    c = OdometryComposer()
    assert c.feed(odometry_msg(1, (math.nan, 0, 0), (1, 0, 0, 0), (0, 0, 0), (0, 0, 0))) is None
    assert c.feed(odometry_msg(1, (0, 0, 0), (0, 0, 0, 0), (0, 0, 0), (0, 0, 0))) is None  # zero quaternion
    assert c.rejected == 2


@given(st.tuples(*[st.floats(-1, 1)] * 4), st.tuples(*[st.floats(-10, 10)] * 3))
def test_body_velocity_rotation_preserves_speed(q, v):
    if math.sqrt(sum(x * x for x in q)) < 0.1:
        return
    o = OdometryComposer().feed(odometry_msg(1, (0, 0, 0), q, v, (0, 0, 0)))
    assert o is not None
    speed_in = math.sqrt(sum(x * x for x in v))
    speed_out = math.sqrt(sum(x * x for x in o.v_ned_mps))
    assert math.isclose(speed_in, speed_out, rel_tol=1e-4, abs_tol=1e-4)
    back = quat_rotate((o.q_wxyz[0], -o.q_wxyz[1], -o.q_wxyz[2], -o.q_wxyz[3]), o.v_ned_mps)
    assert all(math.isclose(a, b, abs_tol=1e-3) for a, b in zip(back, v, strict=True))
