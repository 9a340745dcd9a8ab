"""Sensor frame framing: round trips, resynchronisation after garbage, refusal of absurd headers."""

from __future__ import annotations

import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.sensors.wire import FrameDecoder, FrameKind, encode_frame


def blob(*args, **kw) -> bytes:
    return b"".join(bytes(b) for b in encode_frame(*args, **kw))


@settings(max_examples=60)
@given(
    st.sampled_from([np.uint8, np.uint16, np.float32, np.float64]),
    st.integers(1, 40),
    st.integers(1, 30),
    st.integers(1, 3),
    st.integers(1, 5000),
)
def test_round_trip_in_random_chunks(dtype, h, w, c, chunk):
    rng = np.random.default_rng(h * 1000 + w)
    a = (rng.random((h, w, c)) * 200).astype(dtype)
    data = blob(FrameKind.TOF, 42, 3.5, a, {"arm_angle_rad": 0.25})
    d = FrameDecoder()
    out = []
    for i in range(0, len(data), chunk):
        out += d.feed(data[i : i + chunk])
    assert len(out) == 1
    f = out[0]
    assert (
        f.kind is FrameKind.TOF and f.frame_id == 42 and f.t_s == 3.5 and f.extra == {"arm_angle_rad": 0.25}
    )
    assert f.array.dtype == a.dtype and np.array_equal(f.array, a, equal_nan=True)


def test_garbage_between_frames_is_skipped_and_good_frames_survive():
    rnd = random.Random(7)
    a = np.arange(48, dtype=np.uint8).reshape(4, 4, 3)
    good = blob(FrameKind.RGB, 1, 0.1, a)
    stream = b""
    n_good = 0
    for i in range(200):
        junk = bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 300)))
        if i % 7 == 3:  # a header with an absurd payload length
            bad = bytearray(good)
            bad[-len(a.tobytes()) - 8 : -len(a.tobytes())] = (2**62).to_bytes(8, "little")
            junk += bytes(bad)
        stream += junk + good
        n_good += 1
    d = FrameDecoder()
    out = []
    for i in range(0, len(stream), 997):
        out += d.feed(stream[i : i + 997])
    assert len(out) == n_good
    assert all(np.array_equal(f.array, a) for f in out)
    assert d.rejected >= 200 // 7


def test_unframeable_dtype_is_refused_with_the_allowed_list():
    import pytest

    with pytest.raises(ValueError, match="cannot be framed; allowed"):
        encode_frame(FrameKind.RGB, 0, 0.0, np.zeros(3, dtype=np.complex64))
