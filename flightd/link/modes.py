"""Flight-mode encodings of the two autopilots flightd talks to.

PX4 packs its mode into HEARTBEAT.custom_mode as (main_mode << 16) | (sub_mode << 24) and is
switched with MAV_CMD_DO_SET_MODE(param1=MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2=main, param3=sub).
ArduCopter's custom_mode is the plain mode number (GUIDED = 4).
"""

from __future__ import annotations

from enum import IntEnum

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128


class Px4MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def px4_split_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    main, sub = px4_split_custom_mode(custom_mode)
    try:
        m = Px4MainMode(main)
    except ValueError:
        return f"PX4_{main}_{sub}"
    if m is Px4MainMode.AUTO:
        try:
            return f"AUTO.{Px4AutoSubMode(sub).name}"
        except ValueError:
            return f"AUTO.{sub}"
    return m.name


PX4_OFFBOARD = px4_custom_mode(Px4MainMode.OFFBOARD)
PX4_POSCTL = px4_custom_mode(Px4MainMode.POSCTL)
PX4_HOLD = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
PX4_LAND = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND)


class CopterMode(IntEnum):
    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


def copter_mode_name(custom_mode: int) -> str:
    try:
        return CopterMode(custom_mode).name
    except ValueError:
        return f"COPTER_{custom_mode}"
