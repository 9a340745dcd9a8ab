"""The ArduPilot test harness's observer reads a long STATUSTEXT whole, as ArduPilot chunks it."""

from __future__ import annotations

from flightd.link.codec import MavCodec, mavlink
from flightd.operator.statustext import chunk
from tests.integration.ardupilot.harness import Observer


def test_the_observer_reassembles_chunked_statustext():
    obs = Observer(port=0)
    autopilot = MavCodec(1, 1)
    text = "PreArm: EKF3 waiting for external navigation source to be ready; check EK3_SRC1_POSXY"
    try:
        for seq, text_id, part in [(s, i, p) for i, s, p in chunk(text, 7)]:
            msg = mavlink.MAVLink_statustext_message(4, part, text_id, seq)
            obs._on_bytes(autopilot.encode(msg), None)
    finally:
        obs._rc_sock.close()
    assert [t for _, t in obs.statustext] == [text]
