"""Test helpers for the simulator: a fake ground station that talks to a pure Autopilot.

Messages go through a real MavCodec encode / decode round trip, so field types and truncation are
what the sim sees on the wire.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.sim.autopilot import LINK_OFFBOARD, Autopilot, Out

GCS_SYSID = 245
GCS_COMPID = 190
IGNORE_P = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
IGNORE_V = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
IGNORE_A = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
IGNORE_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
MASK_VELOCITY = IGNORE_P | IGNORE_A | IGNORE_YAW_RATE  # velocity + yaw (MAVSDK set_velocity_ned)
MASK_POSITION = IGNORE_V | IGNORE_A | IGNORE_YAW_RATE  # position + yaw
MASK_ACCELERATION = IGNORE_P | IGNORE_V | IGNORE_YAW_RATE  # acceleration + yaw


class FakeGcs:
    """A peer on one link of the autopilot; sim time only moves through `run()`."""

    def __init__(self, ap: Autopilot, link: int = LINK_OFFBOARD) -> None:
        self.ap = ap
        self.link = link
        self._tx = MavCodec(GCS_SYSID, GCS_COMPID)
        self._rx = MavCodec(1, 1)  # the sim's decoder
        self.received: list[Out] = []

    def send(self, msg: MAVLinkMessage) -> list[Out]:
        data = self._tx.encode(msg)
        out: list[Out] = []
        for m in self._rx.decode(data, datagram=True):
            out.extend(self.ap.handle(m, self.link))
        self.received.extend(out)
        return out

    def command(self, command: int, *params: float, use_int: bool = False) -> tuple[Any, list[Out]]:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if use_int:
            msg = mavlink.MAVLink_command_int_message(
                1, 1, 0, command, 0, 0, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6]
            )
        else:
            msg = mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)
        out = self.send(msg)
        acks = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1, f"expected one COMMAND_ACK, got {out}"
        return acks[0], [o for o in out if o.msg.get_type() != "COMMAND_ACK"]

    def setpoint(
        self,
        mask: int,
        *,
        p: tuple[float, float, float] = (0.0, 0.0, 0.0),
        v: tuple[float, float, float] = (0.0, 0.0, 0.0),
        a: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        frame: int = mavlink.MAV_FRAME_LOCAL_NED,
    ) -> None:
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, frame, mask, *p, *v, *a, yaw_rad, 0.0
            )
        )

    def stream(self, mask: int, **kw: Any) -> Callable[[], None]:
        """A setpoint sender for `run(..., every_step=...)`: the same SET_POSITION_TARGET_LOCAL_NED each call."""
        return lambda: self.setpoint(mask, **kw)

    def run(
        self, seconds: float, every_step: Callable[[], None] | None = None, every_s: float = 0.05
    ) -> list[Out]:
        """Step the sim for `seconds`, calling `every_step` every `every_s` (e.g. a 20 Hz setpoint stream)."""
        out: list[Out] = []
        steps = round(seconds / self.ap.dt_s)
        every_n = max(1, round(every_s / self.ap.dt_s))
        for k in range(steps):
            if every_step is not None and k % every_n == 0:
                every_step()
            out.extend(self.ap.step())
        self.received.extend(out)
        return out

    def arm(self, force: bool = False) -> Any:
        ack, _ = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)
        return ack

    def set_mode(self, main: int, sub: int = 0) -> Any:
        ack, _ = self.command(
            mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub
        )
        return ack


def texts(out: list[Out]) -> list[str]:
    return [o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT"]


def of_type(out: list[Out], mtype: str, link: int | None = LINK_OFFBOARD) -> list[MAVLinkMessage]:
    return [o.msg for o in out if o.msg.get_type() == mtype and (link is None or o.link in (link, None))]
