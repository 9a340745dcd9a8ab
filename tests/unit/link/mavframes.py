"""Helpers for codec tests: hypothesis strategies for message fields, float32 rounding, and raw
MAVLink 2 frames built by hand (unknown message ids, bad CRCs) that pymavlink would never encode."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

from hypothesis import strategies as st

from flightd.link.codec import MAVLinkMessage, mavlink

FLT_MAX = 3.4028234663852886e38

# A representative set: what flightd sends and what it reads most.
REPRESENTATIVE: tuple[type[MAVLinkMessage], ...] = (
    mavlink.MAVLink_heartbeat_message,
    mavlink.MAVLink_odometry_message,
    mavlink.MAVLink_set_position_target_local_ned_message,
    mavlink.MAVLink_set_attitude_target_message,
    mavlink.MAVLink_command_long_message,
    mavlink.MAVLink_command_ack_message,
    mavlink.MAVLink_timesync_message,
    mavlink.MAVLink_param_value_message,
    mavlink.MAVLink_param_set_message,
    mavlink.MAVLink_statustext_message,
    mavlink.MAVLink_local_position_ned_message,
    mavlink.MAVLink_attitude_quaternion_message,
    mavlink.MAVLink_system_time_message,
    mavlink.MAVLink_radio_status_message,
    mavlink.MAVLink_landing_target_message,
    mavlink.MAVLink_highres_imu_message,
)

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def float32(x: float) -> float:
    """x as it travels in a MAVLink float field."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def fields(cls: type[MAVLinkMessage]) -> list[tuple[str, str, int]]:
    """(name, C type, array length or 0) for each constructor argument of `cls`."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return [(n, t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]


def _scalar(ctype: str) -> st.SearchStrategy[Any]:
    if ctype in _INT_RANGES:
        lo, hi = _INT_RANGES[ctype]
        return st.integers(lo, hi)
    if ctype == "float":
        # Any double a caller may pass, within float32 range; NaN and inf travel too.
        return st.floats(-FLT_MAX, FLT_MAX) | st.sampled_from([math.nan, math.inf, -math.inf])
    if ctype == "double":
        return st.floats(allow_nan=True, allow_infinity=True)
    raise AssertionError(f"no strategy for {ctype}")


def field_values(cls: type[MAVLinkMessage]) -> st.SearchStrategy[dict[str, Any]]:
    """Constructor keyword arguments covering every field's full range."""
    parts: dict[str, st.SearchStrategy[Any]] = {}
    for name, ctype, n in fields(cls):
        if ctype == "char":
            # Printable ASCII without NUL (NUL ends a MAVLink string), up to the field's length.
            parts[name] = st.binary(max_size=n).map(lambda b: bytes(0x20 + (c % 95) for c in b))
        elif n:
            parts[name] = st.lists(_scalar(ctype), min_size=n, max_size=n)
        else:
            parts[name] = _scalar(ctype)
    return st.fixed_dictionaries(parts)


def expected(cls: type[MAVLinkMessage], name: str, value: Any) -> Any:
    """What a receiver must read for `value` sent in field `name`."""
    ctype = dict((n, t) for n, t, _ in fields(cls))[name]
    if ctype == "float":
        return [float32(v) for v in value] if isinstance(value, list) else float32(value)
    if ctype == "char":
        return value.decode("ascii")
    return value


def same(a: Any, b: Any) -> bool:
    """Equality in which NaN equals NaN (ODOMETRY uses NaN covariance for 'unknown')."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def heartbeat() -> MAVLinkMessage:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def odometry(t_us: int = 0) -> MAVLinkMessage:
    return mavlink.MAVLink_odometry_message(
        t_us,
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        1.0,
        -2.0,
        -3.5,
        [1.0, 0.0, 0.0, 0.0],
        0.1,
        0.2,
        0.3,
        0.01,
        0.02,
        0.03,
        [math.nan] * 21,
        [math.nan] * 21,
        0,
        0,
        100,
    )


def radio_status() -> MAVLinkMessage:
    return mavlink.MAVLink_radio_status_message(200, 190, 80, 10, 5, 0, 0)


# Ids that this dialect does not define, spread over the 24-bit id space.
UNKNOWN_IDS: tuple[int, ...] = tuple(
    i
    for i in (*range(1, 400, 7), 20000, 50001, 77777, 2**16 + 5, 2**23, 2**24 - 1)
    if i not in mavlink.mavlink_map
)


def raw_frame(
    msgid: int,
    payload: bytes,
    *,
    seq: int = 0,
    sysid: int = 1,
    compid: int = 1,
    crc_extra: int = 0,
    incompat: int = 0,
) -> bytes:
    """A MAVLink 2 frame with a correct X.25 checksum over header and payload plus `crc_extra`."""
    header = struct.pack(
        "<BBBBBBBHB",
        mavlink.PROTOCOL_MARKER_V2,
        len(payload),
        incompat,
        0,
        seq,
        sysid,
        compid,
        msgid & 0xFFFF,
        msgid >> 16,
    )
    crc = mavlink.x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def with_bad_crc(frame: bytes) -> bytes:
    """`frame` with its checksum inverted (signature, if any, untouched)."""
    b = bytearray(frame)
    crc_at = 10 + b[1]
    b[crc_at] ^= 0xFF
    b[crc_at + 1] ^= 0xFF
    return bytes(b)


def random_fields(cls: type[MAVLinkMessage], rng: random.Random) -> dict[str, Any]:
    """Plausible constructor arguments drawn from `rng` (deterministic, cheap; not a full-range sweep)."""

    def scalar(ctype: str) -> Any:
        if ctype in _INT_RANGES:
            lo, hi = _INT_RANGES[ctype]
            return rng.randint(lo, hi)
        return rng.uniform(-1.0e3, 1.0e3)

    out: dict[str, Any] = {}
    for name, ctype, n in fields(cls):
        if ctype == "char":
            out[name] = bytes(rng.randint(0x20, 0x7E) for _ in range(rng.randint(0, n)))
        elif n:
            out[name] = [scalar(ctype) for _ in range(n)]
        else:
            out[name] = scalar(ctype)
    return out
