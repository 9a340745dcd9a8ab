"""Per-link telemetry stream scheduler in simulation time (pure: the caller passes the time).

Each link has its own table of message intervals in integer microseconds of sim time, like a PX4
mavlink instance: the defaults below, changed by MAV_CMD_SET_MESSAGE_INTERVAL (-1 disables, 0
restores the default). Messages are emitted on the first physics step at or after their due time;
the next due time advances by whole intervals, so the average rate is exact even when the interval
is not a multiple of the step, and a stream never bursts to catch up. The fastest rate is one
message per physics step.

Default rates (Hz), offboard API link (PX4 "onboard" mode on 14540) / ground-station link (14550):
see OFFBOARD_DEFAULT_RATES_HZ and GCS_DEFAULT_RATES_HZ.
"""

from __future__ import annotations

from flightd.link.codec import mavlink

DISABLED = -1

OFFBOARD_DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,  # Unix time of the autopilot (PX4 streams it too)
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 10.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 50.0,  # EE_FORCE, the tip's force sensor (with contact)
}

GCS_DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 0.0,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 2.0,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.0,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 0.0,
}


# ArduCopter (autopilot.flavour: ardupilot) streams only what is asked for with SET_MESSAGE_INTERVAL
# (HEARTBEAT always, at 1 Hz); it has no ODOMETRY or ACTUATOR_OUTPUT_STATUS stream at all. Same on
# both links. NAMED_VALUE_FLOAT is the sim's tip force sensor (EE_FORCE), off until asked for too.
ARDUPILOT_DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.0,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.0,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 0.0,
}


def interval_us_from_rate(rate_hz: float) -> int:
    return DISABLED if rate_hz <= 0.0 else round(1e6 / rate_hz)


class StreamScheduler:
    """Which streamed messages are due on one link. Only ids in `defaults_hz` can be streamed."""

    def __init__(self, defaults_hz: dict[int, float], step_us: int) -> None:
        self.step_us = step_us
        self._default_us = {mid: interval_us_from_rate(r) for mid, r in defaults_hz.items()}
        self._interval_us = dict(self._default_us)
        self._next_us: dict[int, int] = dict.fromkeys(self._default_us, 0)
        self._order = list(self._default_us)  # emission order within a step: as declared

    def streamable(self, msg_id: int) -> bool:
        return msg_id in self._default_us

    def interval_us(self, msg_id: int) -> int:
        """Current interval; DISABLED (-1) when off. KeyError for ids that are not streamable."""
        return self._interval_us[msg_id]

    def set_interval(self, msg_id: int, interval_us: int, now_us: int) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics; False for ids this link cannot stream."""
        if msg_id not in self._default_us:
            return False
        if interval_us == 0:
            new = self._default_us[msg_id]
        elif interval_us < 0:
            new = DISABLED
        else:
            new = max(self.step_us, interval_us)  # one message per physics step at most
        self._interval_us[msg_id] = new
        self._next_us[msg_id] = now_us  # start the new rate at once
        return True

    def due(self, now_us: int) -> list[int]:
        out: list[int] = []
        for mid in self._order:
            iv = self._interval_us[mid]
            if iv <= 0:
                continue
            nxt = self._next_us[mid]
            if now_us >= nxt:
                out.append(mid)
                nxt += iv
                if nxt <= now_us:  # fell behind (e.g. after a rate change): restart, never burst
                    nxt = now_us + iv
                self._next_us[mid] = nxt
        return out
