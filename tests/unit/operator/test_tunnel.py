"""The introspection codec: requests and chunked replies round-trip in any order, duplicates are
harmless, gaps are named, and malformed or oversized input is refused with a TunnelError."""

from __future__ import annotations

import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.operator.tunnel import (
    CHUNK_DATA_BYTES,
    MAX_BODY_BYTES,
    MAX_RESEND,
    OP_GET,
    OP_RESEND,
    TUNNEL_PAYLOAD_BYTES,
    Reassembler,
    TunnelError,
    chunk_body,
    decode_body,
    decode_chunk,
    decode_request,
    encode_body,
    encode_get,
    encode_resend,
)

bodies = st.binary(min_size=0, max_size=6 * CHUNK_DATA_BYTES + 17)
rids = st.integers(0, 0xFFFF)


def _reassemble(rid: int, payloads: list[bytes]) -> Reassembler:
    r = Reassembler(rid)
    for p in payloads:
        r.add(decode_chunk(p))
    return r


@settings(max_examples=200, deadline=None)
@given(rids, bodies, st.randoms(use_true_random=False))
def test_any_chunk_order_reassembles_the_body(rid, body, rnd):
    chunks = chunk_body(rid, body)
    assert all(len(c) <= TUNNEL_PAYLOAD_BYTES for c in chunks)
    rnd.shuffle(chunks)
    r = _reassemble(rid, chunks)
    assert r.complete and r.missing() == []
    assert r.body() == body


@settings(max_examples=200, deadline=None)
@given(rids, bodies, st.data())
def test_duplicates_are_ignored(rid, body, data):
    chunks = chunk_body(rid, body)
    extra = data.draw(st.lists(st.sampled_from(chunks), max_size=10))
    order = data.draw(st.permutations(chunks + extra))
    r = _reassemble(rid, order)
    assert r.body() == body and r.duplicates == len(extra)


@settings(max_examples=200, deadline=None)
@given(rids, st.binary(min_size=CHUNK_DATA_BYTES + 1, max_size=8 * CHUNK_DATA_BYTES), st.data())
def test_a_missing_chunk_is_detected_and_named(rid, body, data):
    chunks = chunk_body(rid, body)
    # (every chunk lost leaves the count unknown: the console then repeats the whole request)
    lost = data.draw(st.sets(st.integers(0, len(chunks) - 1), min_size=1, max_size=len(chunks) - 1))
    r = _reassemble(rid, [c for i, c in enumerate(chunks) if i not in lost])
    assert not r.complete and r.missing() == sorted(lost)
    with pytest.raises(TunnelError, match="incomplete"):
        r.body()
    # the resend of exactly those completes it
    for i in r.missing():
        r.add(decode_chunk(chunks[i]))
    assert r.body() == body


@given(rids, st.text(min_size=1, max_size=30))
def test_get_requests_round_trip(rid, name):
    raw = name.encode()
    if len(raw) > TUNNEL_PAYLOAD_BYTES - 4:
        return
    req = decode_request(encode_get(rid, name))
    assert (req.request_id, req.op, req.name) == (rid, OP_GET, name)


@given(rids, st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=MAX_RESEND))
def test_resend_requests_round_trip(rid, indices):
    req = decode_request(encode_resend(rid, indices))
    assert (req.request_id, req.op, req.indices) == (rid, OP_RESEND, tuple(indices))


@given(
    st.dictionaries(
        st.text(max_size=8),
        st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
    )
)
def test_bodies_round_trip(obj):
    assert decode_body(encode_body({"ok": True, "data": obj})) == {"ok": True, "data": obj}


def test_chunks_of_another_request_are_not_taken():
    r = Reassembler(5)
    assert not r.add(decode_chunk(chunk_body(6, b"x")[0]))
    assert r.count is None and not r.complete


def test_contradicting_chunks_are_refused():
    a = chunk_body(1, b"a" * 300)
    b = chunk_body(1, b"b" * 500)
    r = Reassembler(1)
    r.add(decode_chunk(a[0]))
    with pytest.raises(TunnelError, match="count changed"):
        r.add(decode_chunk(b[0]))
    c = chunk_body(1, b"c" * 300)
    with pytest.raises(TunnelError, match="different data"):
        r.add(decode_chunk(c[0]))


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\x01\x00", "shorter"),
        (b"\x09\x00\x00\x01\x00\x01\x00", "version"),
        (b"\x01\x00\x00\x05\x00\x01\x00", "index 5 >= count 1"),
        (b"\x01\x00\x00\x00\x00\x00\x00", "count 0"),
    ],
)
def test_malformed_chunks_are_refused(payload, match):
    with pytest.raises(TunnelError, match=match):
        decode_chunk(payload)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\x01", "shorter"),
        (b"\x02\x00\x00\x01top", "version"),
        (b"\x01\x00\x00\x07", "unknown request op"),
        (b"\x01\x00\x00\x01", "no provider"),
        (b"\x01\x00\x00\x01\xff\xfe", "UTF-8"),
        (b"\x01\x00\x00\x02\x01", "u16"),
    ],
)
def test_malformed_requests_are_refused(payload, match):
    with pytest.raises(TunnelError, match=match):
        decode_request(payload)


def test_size_caps():
    with pytest.raises(TunnelError, match="cap"):
        chunk_body(1, b"x" * (MAX_BODY_BYTES + 1))
    rnd = __import__("random").Random(1)
    with pytest.raises(TunnelError, match="cap"):
        encode_body({"noise": [rnd.random() for _ in range(20000)]})
    bomb = zlib.compress(b" " * (4 * 1024 * 1024))
    with pytest.raises(TunnelError, match="inflates beyond"):
        decode_body(bomb)
    with pytest.raises(TunnelError, match="not JSON"):
        decode_body(zlib.compress(b"{nope"))
    with pytest.raises(TunnelError, match="1 to"):
        encode_get(1, "x" * 200)
    with pytest.raises(TunnelError, match="not JSON-encodable"):
        encode_body({"x": float("nan")})
