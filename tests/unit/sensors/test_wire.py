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


def test_rgbd_frame_round_trip_keeps_colour_and_depth_exactly():
    from flightd.sensors.wire import pack_rgbd, unpack_rgbd

    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (24, 32), dtype=np.uint16)
    depth[0, 0], depth[0, 1] = 65535, 0  # the invalid codes survive too
    data = blob(
        FrameKind.RGBD, 7, 1.25, pack_rgbd(color, depth), {"intrinsics": [32, 24, 30.0, 30.0, 15.5, 11.5]}
    )
    frames = FrameDecoder().feed(data)
    assert len(frames) == 1 and frames[0].kind is FrameKind.RGBD and frames[0].t_s == 1.25
    out = unpack_rgbd(frames[0].array)
    assert out is not None
    assert np.array_equal(out[0], color) and np.array_equal(out[1], depth) and out[1].dtype == np.uint16
    assert frames[0].extra["intrinsics"][2] == 30.0


def test_unpack_rgbd_refuses_other_layouts():
    from flightd.sensors.wire import pack_rgbd, unpack_rgbd

    assert unpack_rgbd(np.zeros((4, 4, 3), np.uint8)) is None
    assert unpack_rgbd(np.zeros((4, 4, 5), np.uint16)) is None
    assert unpack_rgbd(np.zeros((0, 4, 5), np.uint8)) is None
    import pytest

    with pytest.raises(ValueError, match="depth must be uint16"):
        pack_rgbd(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32))
