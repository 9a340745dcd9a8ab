"""Vehicle odometry from whatever the autopilot streams (pure: timestamps come from the messages).

PX4 sends ODOMETRY (frame LOCAL_NED, child BODY_FRD: velocity is in the body frame and is rotated
into NED here). ArduPilot never sends ODOMETRY and streams only what is requested, so there the
state is composed from LOCAL_POSITION_NED + ATTITUDE_QUATERNION, with body rates from HIGHRES_IMU
when it is newer. A composed sample is emitted for each position message whose attitude is at most
ATTITUDE_MAX_AGE_S older. Messages with non-finite fields are counted and dropped.
"""

from __future__ import annotations

import math
from typing import Any

from flightd.geometry import is_finite_vec, quat_normalize, quat_rotate
from flightd.msgs import Odometry, Quat, Vec3

ATTITUDE_MAX_AGE_S = 0.1  # older attitude would smear position and rotation of a composed sample
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12


class OdometryComposer:
    def __init__(self) -> None:
        self.rejected = 0
        self.emitted = 0
        self.saw_odometry = False
        self._att: tuple[float, Quat, Vec3] | None = None  # (t_s, q, rates)
        self._imu_rates: tuple[float, Vec3] | None = None

    def feed(self, msg: Any) -> Odometry | None:
        kind = msg.get_type()
        try:
            if kind == "ODOMETRY":
                return self._odometry(msg)
            if kind == "ATTITUDE_QUATERNION":
                self._attitude(msg)
            elif kind == "HIGHRES_IMU":
                rates = (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))
                if is_finite_vec(rates):
                    self._imu_rates = (msg.time_usec * 1e-6, rates)
            elif kind == "LOCAL_POSITION_NED" and not self.saw_odometry:
                return self._compose(msg)
        except (ValueError, TypeError):
            self.rejected += 1
        return None

    def _odometry(self, m: Any) -> Odometry | None:
        p = (float(m.x), float(m.y), float(m.z))
        q = quat_normalize(tuple(float(c) for c in m.q))  # type: ignore[arg-type]
        v_child = (float(m.vx), float(m.vy), float(m.vz))
        w = (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))
        if m.frame_id not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD) or not (
            is_finite_vec(p) and is_finite_vec(v_child) and is_finite_vec(w)
        ):
            self.rejected += 1
            return None
        v_ned = quat_rotate(q, v_child) if m.child_frame_id == MAV_FRAME_BODY_FRD else v_child
        self.saw_odometry = True
        self.emitted += 1
        return Odometry(m.time_usec * 1e-6, p, v_ned, q, w, "odometry", int(m.reset_counter))

    def _attitude(self, m: Any) -> None:
        q = quat_normalize((float(m.q1), float(m.q2), float(m.q3), float(m.q4)))
        rates = (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))
        if not is_finite_vec(rates):
            raise ValueError("non-finite rates")
        self._att = (m.time_boot_ms * 1e-3, q, rates)

    def _compose(self, m: Any) -> Odometry | None:
        t_s = m.time_boot_ms * 1e-3
        p = (float(m.x), float(m.y), float(m.z))
        v = (float(m.vx), float(m.vy), float(m.vz))
        if self._att is None or not (is_finite_vec(p) and is_finite_vec(v)):
            self.rejected += 1
            return None
        t_att, q, rates = self._att
        if abs(t_s - t_att) > ATTITUDE_MAX_AGE_S:
            self.rejected += 1
            return None
        if self._imu_rates is not None and self._imu_rates[0] > t_att:
            rates = self._imu_rates[1]
        self.emitted += 1
        return Odometry(t_s, p, v, q, rates, "composed", 0)


def message_time_s(msg: Any) -> float | None:
    """The autopilot timestamp a message carries, in seconds, if it has one."""
    t_us = getattr(msg, "time_usec", None)
    if t_us is not None and msg.get_type() != "SYSTEM_TIME":
        t = t_us * 1e-6
        return t if math.isfinite(t) else None
    t_ms = getattr(msg, "time_boot_ms", None)
    if t_ms is not None:
        return t_ms * 1e-3
    return None
