"""SYSTEM_TIME: the simulator sends its Unix time on its boot clock; the link keeps the offset
(Unix s - boot s) the recorder stamps with, and ignores an autopilot that has no Unix time yet."""

from __future__ import annotations

import pytest

from flightd.bus import Bus
from flightd.link.codec import MavCodec, mavlink
from flightd.link.connection import LinkConfig, MavlinkConnection
from flightd.sim.autopilot import Autopilot
from flightd.sim.scenario import load_scenario
from flightd.sim.streams import OFFBOARD_DEFAULT_RATES_HZ

PEER = ("127.0.0.1", 14580)


def _from_autopilot(msg):
    (decoded,) = MavCodec(1, 191).decode(MavCodec(1, 1).encode(msg), datagram=True)
    return decoded


def test_the_sim_sends_unix_time_on_its_boot_clock():
    ap = Autopilot(load_scenario(None))
    assert OFFBOARD_DEFAULT_RATES_HZ[mavlink.MAVLINK_MSG_ID_SYSTEM_TIME] == 1.0
    m = ap._msg_system_time()
    assert m.time_boot_ms == ap.t_us // 1000
    assert m.time_unix_usec == ap.unix_boot_us + ap.t_us and m.time_unix_usec > 1.7e15


async def test_the_link_keeps_the_autopilots_unix_offset():
    link = MavlinkConnection(LinkConfig(url="udpin:127.0.0.1:0"), Bus())
    try:
        await _feed(link)
    finally:
        await link.close()


async def _feed(link: MavlinkConnection) -> None:
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
    link._handle(_from_autopilot(hb), PEER, PEER)
    assert link.unix_offset_s is None
    link._handle(_from_autopilot(mavlink.MAVLink_system_time_message(0, 5000)), PEER, PEER)
    assert link.unix_offset_s is None  # no Unix time yet (ArduPilot before GPS time)
    link._handle(
        _from_autopilot(mavlink.MAVLink_system_time_message(1_800_000_012_500_000, 12_500)), PEER, PEER
    )
    assert link.unix_offset_s == pytest.approx(1_800_000_000.0)
