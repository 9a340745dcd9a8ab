"""MavCodec: encode/decode round trips, loss and truncation counting, per-stream parsers, signing."""

from __future__ import annotations

import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.link.signing import SigningConfig, UnsignedPolicy

from .mavframes import (
    REPRESENTATIVE,
    UNKNOWN_IDS,
    expected,
    field_values,
    fields,
    heartbeat,
    odometry,
    radio_status,
    raw_frame,
    same,
    with_bad_crc,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
SIGNATURE_LEN = 13


def _signed(key: bytes = KEY, **kw: Any) -> SigningConfig:
    return SigningConfig(key=key, **kw)


def _pair(
    signing_tx: SigningConfig | None = None, signing_rx: SigningConfig | None = None
) -> tuple[MavCodec, MavCodec]:
    """(vehicle-side encoder sysid 1, companion-side decoder sysid 255)."""
    return MavCodec(1, 1, signing_tx), MavCodec(255, 190, signing_rx)


def _types(msgs: list[MAVLinkMessage]) -> list[str]:
    return [m.get_type() for m in msgs]


# --- round trips --------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", REPRESENTATIVE, ids=lambda c: c.msgname)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), sysid=st.integers(1, 255), compid=st.integers(0, 255))
def test_decoded_fields_equal_encoded_ones(
    cls: type[MAVLinkMessage], signed: bool, data: st.DataObject, sysid: int, compid: int
) -> None:
    # Given any field values a caller may pass for this message
    values = data.draw(field_values(cls), label="fields")
    signing = _signed() if signed else None
    tx, rx = MavCodec(sysid, compid, signing), MavCodec(255, 190, signing)
    # When it is encoded and decoded as one datagram
    frame = tx.encode(cls(**values))
    out = rx.decode(frame, datagram=True)
    # Then exactly that message comes out, from that sender, with every field as sent (floats
    # rounded to float32, strings cut at their first NUL).
    assert _types(out) == [cls.msgname], rx.stats.as_dict()
    m = out[0]
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_signed()) == (sysid, compid, signed)
    for name, _, _ in fields(cls):
        want = expected(cls, name, values[name])
        assert same(getattr(m, name), want), (name, getattr(m, name), want)
    assert rx.stats.rx_errors == 0


def test_sequence_number_increments_and_wraps() -> None:
    tx, rx = _pair()
    seqs: list[int] = []
    for _ in range(300):
        seqs.extend(m.get_seq() for m in rx.decode(tx.encode(heartbeat()), datagram=True))
    assert seqs == [i % 256 for i in range(300)]
    # Wrapping from 255 to 0 is not a loss.
    assert rx.stats.rx_seq_lost == 0
    assert (tx.stats.tx_messages, rx.stats.rx_messages) == (300, 300)


def test_tx_stats_count_frames_and_bytes() -> None:
    tx = MavCodec(1, 1)
    frames = [tx.encode(heartbeat()), tx.encode(odometry())]
    assert (tx.stats.tx_messages, tx.stats.tx_bytes) == (2, sum(map(len, frames)))
    assert tx.system_id == 1 and tx.component_id == 1


# --- loss and malformed input -------------------------------------------------------------------


def test_sequence_gaps_are_counted_per_sender() -> None:
    # Given two senders, each of whose frames 3, 4 and 7 are lost on the way
    a, b = MavCodec(1, 1), MavCodec(2, 1)
    rx = MavCodec(255, 190)
    for i in range(10):
        fa, fb = a.encode(heartbeat()), b.encode(heartbeat())
        if i not in (3, 4, 7):
            # Interleaved senders do not look like loss to each other.
            rx.decode(fa, datagram=True)
            rx.decode(fb, datagram=True)
    assert rx.stats.rx_seq_lost == 2 * 3
    assert rx.stats.rx_messages == 2 * 7


def test_reordered_or_repeated_frame_is_not_loss() -> None:
    tx, rx = _pair()
    f0, f1, f2 = (tx.encode(heartbeat()) for _ in range(3))
    for f in (f0, f2, f1, f2):  # f1 arrives late, f2 twice
        rx.decode(f, datagram=True)
    # f0 -> f2 is one lost; the late f1 and the repeat are "gaps" of >= 128 and not counted.
    assert rx.stats.rx_seq_lost == 1


@pytest.mark.parametrize("keep", [1, 2, 3, 10, -1])
def test_truncated_datagram_is_counted_and_does_not_swallow_the_next(keep: int) -> None:
    tx, rx = _pair()
    cut = tx.encode(odometry())[:keep]
    good = tx.encode(odometry())
    # When a datagram holds only part of a frame, then the next datagram holds a whole one
    assert rx.decode(cut, datagram=True) == []
    assert rx.stats.rx_truncated == 1
    # Then the parser restarted at the datagram boundary and the next frame is intact.
    assert _types(rx.decode(good, datagram=True)) == ["ODOMETRY"]
    assert rx.stats.rx_errors == 1


def test_stream_mode_waits_for_the_rest_of_a_frame() -> None:
    # Given a byte stream (tcp, serial), a frame split over three chunks is put back together
    tx, rx = _pair()
    f = tx.encode(odometry())
    assert rx.decode(f[:5]) == [] and rx.decode(f[5:40]) == []
    assert _types(rx.decode(f[40:])) == ["ODOMETRY"]
    assert rx.stats.rx_truncated == 0


def test_several_frames_in_one_datagram() -> None:
    tx, rx = _pair()
    blob = tx.encode(heartbeat()) + tx.encode(odometry()) + tx.encode(radio_status())
    assert _types(rx.decode(blob, datagram=True)) == ["HEARTBEAT", "ODOMETRY", "RADIO_STATUS"]


def test_bad_crc_is_counted_and_dropped() -> None:
    tx, rx = _pair()
    assert rx.decode(with_bad_crc(tx.encode(heartbeat())), datagram=True) == []
    assert (rx.stats.rx_bad_crc, rx.stats.rx_errors, rx.stats.rx_messages) == (1, 1, 0)


def test_garbage_before_a_frame_is_a_bad_prefix() -> None:
    tx, rx = _pair()
    out = rx.decode(b"\x00hello\x01" + tx.encode(heartbeat()), datagram=True)
    assert _types(out) == ["HEARTBEAT"]
    assert rx.stats.rx_bad_prefix == 1


@pytest.mark.parametrize("msgid", UNKNOWN_IDS[:6] + UNKNOWN_IDS[-3:])
def test_unknown_message_id_is_counted_and_dropped(msgid: int) -> None:
    rx = MavCodec(255, 190)
    assert rx.decode(raw_frame(msgid, b"\x01\x02\x03"), datagram=True) == []
    assert (rx.stats.rx_unknown_id, rx.stats.rx_errors) == (1, 1)


def test_unknown_incompat_flags_are_refused() -> None:
    tx, rx = _pair()
    f = bytearray(tx.encode(heartbeat()))
    f[2] = 0x02  # an incompatibility flag this parser does not know
    assert rx.decode(bytes(f), datagram=True) == []
    assert rx.stats.rx_bad_length == 1


def test_decode_survives_a_parser_that_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    # Given a parser that raises something beyond MAVError on hostile input
    tx, rx = _pair()

    def boom(_data: bytes) -> None:
        raise struct.error("hostile")

    monkeypatch.setattr(rx.mav, "parse_buffer", boom)
    # Then decode returns nothing, counts it, and resets the parser state.
    assert rx.decode(b"\xfd\x09", datagram=False) == []
    assert rx.stats.rx_other_errors == 1
    assert rx.mav.buf_len() == 0
    monkeypatch.undo()
    assert _types(rx.decode(tx.encode(heartbeat()), datagram=True)) == ["HEARTBEAT"]


def test_stats_dict_sums_errors() -> None:
    tx, rx = _pair()
    rx.decode(with_bad_crc(tx.encode(heartbeat())), datagram=True)
    rx.decode(b"\x00", datagram=True)
    rx.decode(tx.encode(heartbeat())[:4], datagram=True)
    d = rx.stats.as_dict()
    assert (d["rx_bad_crc"], d["rx_bad_prefix"], d["rx_truncated"], d["rx_errors"]) == (1, 1, 1, 3)
    assert d["rx_bytes"] == rx.stats.rx_bytes > 0


# --- per-stream parsers -------------------------------------------------------------------------


def test_interleaved_streams_keep_separate_parser_state() -> None:
    # Given two tcpin clients whose frames arrive in interleaved halves
    a, b, rx = MavCodec(1, 1), MavCodec(2, 1), MavCodec(255, 190)
    fa, fb = a.encode(odometry()), b.encode(heartbeat())
    out: list[MAVLinkMessage] = []
    for chunk, stream in ((fa[:17], "A"), (fb[:9], "B"), (fa[17:], "A"), (fb[9:], "B")):
        out += rx.decode(chunk, stream=stream)
    # Then each stream's frame is reassembled from its own bytes only.
    assert sorted((m.get_srcSystem(), m.get_type()) for m in out) == [(1, "ODOMETRY"), (2, "HEARTBEAT")]
    assert rx.stats.rx_errors == 0


def test_one_shared_parser_would_corrupt_interleaved_streams() -> None:
    # The control case for the test above: the same chunks through one parser are lost.
    a, b, rx = MavCodec(1, 1), MavCodec(2, 1), MavCodec(255, 190)
    fa, fb = a.encode(odometry()), b.encode(heartbeat())
    out: list[MAVLinkMessage] = []
    for chunk in (fa[:17], fb[:9], fa[17:], fb[9:]):
        out += rx.decode(chunk)
    assert len(out) < 2
    assert rx.stats.rx_errors > 0


def test_forget_stream_drops_its_partial_frame() -> None:
    # Given a client that disconnected half-way through a frame
    tx, rx = _pair()
    f = tx.encode(odometry())
    rx.decode(f[:30], stream="client-1")
    rx.forget_stream("client-1")
    # Then the rest of that frame, arriving under the same key, does not complete it
    assert rx.decode(f[30:], stream="client-1") == []
    # (where without forget_stream it would have)
    control = MavCodec(255, 190)
    control.decode(f[:30], stream="client-1")
    assert _types(control.decode(f[30:], stream="client-1")) == ["ODOMETRY"]


def test_forgetting_the_default_stream_is_a_no_op() -> None:
    tx, rx = _pair()
    rx.forget_stream(None)
    assert _types(rx.decode(tx.encode(heartbeat()), datagram=True)) == ["HEARTBEAT"]


# --- signing ------------------------------------------------------------------------------------


def test_signed_out_carries_a_signature_that_verifies() -> None:
    tx, rx = _pair(_signed(link_id=7), _signed())
    unsigned_len = len(MavCodec(1, 1).encode(heartbeat()))
    f = tx.encode(heartbeat())
    assert f[2] & mavlink.MAVLINK_IFLAG_SIGNED
    assert len(f) == unsigned_len + SIGNATURE_LEN
    assert f[-SIGNATURE_LEN] == 7  # link id
    out = rx.decode(f, datagram=True)
    assert _types(out) == ["HEARTBEAT"]
    assert out[0].get_signed() and out[0].get_link_id() == 7


def test_signing_key_without_sign_outgoing_sends_unsigned() -> None:
    tx = MavCodec(1, 1, _signed(sign_outgoing=False))
    f = tx.encode(heartbeat())
    assert not f[2] & mavlink.MAVLINK_IFLAG_SIGNED


def test_wrong_key_is_counted_and_dropped() -> None:
    tx, rx = _pair(_signed(OTHER_KEY), _signed(KEY))
    assert rx.decode(tx.encode(heartbeat()), datagram=True) == []
    assert (rx.stats.rx_bad_signature, rx.stats.rx_messages) == (1, 0)


def test_replayed_signed_frame_is_dropped() -> None:
    tx, rx = _pair(_signed(), _signed())
    f = tx.encode(heartbeat())
    assert len(rx.decode(f, datagram=True)) == 1
    assert rx.decode(f, datagram=True) == []
    assert rx.stats.rx_bad_signature == 1


def test_unsigned_frame_on_a_reject_link_is_dropped_but_radio_status_passes() -> None:
    # Given a link that requires signatures, and a sender without a key
    tx, rx = _pair(None, _signed(unsigned=UnsignedPolicy.REJECT))
    # Then ordinary unsigned frames are dropped and counted ...
    assert rx.decode(tx.encode(heartbeat()), datagram=True) == []
    assert rx.decode(tx.encode(odometry()), datagram=True) == []
    assert rx.stats.rx_bad_signature == 2
    # ... but RADIO_STATUS, which radios inject unsigned, is accepted.
    assert _types(rx.decode(tx.encode(radio_status()), datagram=True)) == ["RADIO_STATUS"]


def test_accept_policy_accepts_unsigned() -> None:
    tx, rx = _pair(None, _signed(unsigned=UnsignedPolicy.ACCEPT))
    out = rx.decode(tx.encode(heartbeat()), datagram=True)
    assert _types(out) == ["HEARTBEAT"] and not out[0].get_signed()
    assert rx.stats.rx_errors == 0


def test_accept_policy_still_verifies_signed_frames() -> None:
    # "unsigned frames pass; signed ones must still verify": a frame signed with another key is
    # not an unsigned frame and must not pass.
    tx, rx = _pair(_signed(OTHER_KEY), _signed(KEY, unsigned=UnsignedPolicy.ACCEPT))
    assert rx.decode(tx.encode(heartbeat()), datagram=True) == []
    assert rx.stats.rx_bad_signature == 1


def test_badly_signed_radio_status_is_dropped() -> None:
    tx, rx = _pair(_signed(OTHER_KEY), _signed(KEY))
    assert rx.decode(tx.encode(radio_status()), datagram=True) == []
    assert rx.stats.rx_bad_signature == 1


def test_forged_signature_cannot_lock_out_the_real_sender() -> None:
    # Given a signed link that has heard the vehicle
    tx, rx = _pair(_signed(), _signed())
    assert len(rx.decode(tx.encode(heartbeat()), datagram=True)) == 1
    # When an attacker without the key replays a frame with the signing timestamp set to the
    # maximum (the CRC does not cover the signature block, so the frame passes the CRC check)
    forged = bytearray(tx.encode(heartbeat()))
    forged[-12:-6] = b"\xff" * 6
    assert rx.decode(bytes(forged), datagram=True) == []
    assert rx.stats.rx_bad_signature == 1
    # Then the vehicle's next genuine frames still verify.
    for _ in range(3):
        assert _types(rx.decode(tx.encode(heartbeat()), datagram=True)) == ["HEARTBEAT"]
    assert rx.stats.rx_bad_signature == 1


def test_unknown_id_on_a_signed_link_is_counted_as_unknown() -> None:
    rx = MavCodec(255, 190, _signed())
    assert rx.decode(raw_frame(UNKNOWN_IDS[-1], b"\x00\x01"), datagram=True) == []
    assert rx.stats.rx_unknown_id == 1


def test_unsigned_codec_accepts_signed_frames_without_verifying() -> None:
    # A link with no key cannot verify; signed frames from a signing peer still get through.
    tx, rx = _pair(_signed(), None)
    assert _types(rx.decode(tx.encode(heartbeat()), datagram=True)) == ["HEARTBEAT"]


def test_each_stream_verifies_with_the_same_key() -> None:
    tx, rx = _pair(_signed(), _signed())
    f1, f2 = tx.encode(heartbeat()), tx.encode(odometry())
    assert _types(rx.decode(f1, stream="A")) == ["HEARTBEAT"]
    assert _types(rx.decode(f2, stream="B")) == ["ODOMETRY"]
