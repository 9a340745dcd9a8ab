"""Fuzzing MavCodec with random and mutated frames (deterministic seeds).

Over all tests here the codec sees well over 100 000 frames: purely random bytes, valid frames with
one byte changed, truncated frames, frames with a bad CRC, frames with an unknown message id (valid
header and CRC), frames signed with the wrong key or not signed at all on a signed link, and
concatenations of good and bad frames in one datagram or split at random points of a byte stream.

What must hold:
- `decode()` never raises.
- Datagram mode: every good frame is recovered, whatever the datagrams around it or the junk after
  it in its own datagram held (the parser restarts at each datagram boundary).
- Stream mode: every good frame that starts where the parser is in step (at the start, after a
  recovered frame, or after junk with no frame marker in it) is recovered, wherever the chunks split.
- The counters add up: each kind of bad frame lands in its own counter, one count per frame.

Good frames carry a unique counter in one field, so a decoded frame is identified by its bytes.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from flightd.link.codec import MavCodec, MAVLinkMessage, mavlink
from flightd.link.signing import SigningConfig
from flightd.link.transport import UdpTransport
from flightd.link.url import parse_url

from .mavframes import UNKNOWN_IDS, heartbeat, random_fields, raw_frame, with_bad_crc

SEED = 0x5EED_F1D
KEY = bytes(range(100, 132))
WRONG_KEY = bytes(range(32))
MARKERS = (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2)

# Frames fed per test; the sum is the fuzz budget (>= 100 000 frames).
N_PER_CATEGORY = 4_000  # per bad-frame category, each bad frame followed by a good one
N_DATAGRAMS_UNSIGNED = 24_000
N_DATAGRAMS_SIGNED = 8_000
N_STREAM_ITEMS_UNSIGNED = 24_000
N_STREAM_ITEMS_SIGNED = 8_000

# Message types whose first integer field can carry a unique counter.
COUNTER_FIELDS: dict[type[MAVLinkMessage], str] = {
    mavlink.MAVLink_heartbeat_message: "custom_mode",
    mavlink.MAVLink_odometry_message: "time_usec",
    mavlink.MAVLink_system_time_message: "time_unix_usec",
    mavlink.MAVLink_timesync_message: "tc1",
    mavlink.MAVLink_local_position_ned_message: "time_boot_ms",
    mavlink.MAVLink_highres_imu_message: "time_usec",
    mavlink.MAVLink_attitude_quaternion_message: "time_boot_ms",
    mavlink.MAVLink_set_position_target_local_ned_message: "time_boot_ms",
}


class GoodFrames:
    """Encodes valid frames, each unique (a counter field), and remembers them by their bytes."""

    def __init__(self, codec: MavCodec, rng: random.Random, first_id: int = 0) -> None:
        self.codec = codec
        self.rng = rng
        self.next_id = first_id
        self.by_bytes: dict[bytes, int] = {}
        self._protos = [
            (cls(**random_fields(cls, rng)), name) for cls, name in COUNTER_FIELDS.items() for _ in range(4)
        ]

    def make(self) -> bytes:
        msg, counter = self.rng.choice(self._protos)
        setattr(msg, counter, self.next_id)
        frame = self.codec.encode(msg)
        self.by_bytes[frame] = self.next_id
        self.next_id += 1
        return frame


class Junk:
    """Bad input of each kind. Base frames for mutation come from a separate encoder (`base`)."""

    KINDS_ANY = ("random", "flip", "truncated", "bad_crc", "unknown_id")

    def __init__(
        self,
        rng: random.Random,
        nrng: np.random.Generator,
        base: GoodFrames,
        wrong_key: GoodFrames | None = None,
        unsigned: GoodFrames | None = None,
    ) -> None:
        self.rng = rng
        self.base = base
        self.wrong_key = wrong_key
        self.unsigned = unsigned
        # One bulk draw of random bytes; junk is sliced from it (cheap, and still seeded).
        self._pool = nrng.bytes(1 << 21)
        self.kinds = (
            self.KINDS_ANY + (("wrong_sig",) if wrong_key else ()) + (("unsigned",) if unsigned else ())
        )

    def random_bytes(self, n: int | None = None) -> bytes:
        n = n if n is not None else self.rng.randint(1, 300)
        at = self.rng.randrange(0, len(self._pool) - n)
        return self._pool[at : at + n]

    def marker_free(self) -> bytes:
        """Random bytes with no frame marker: a parser in step stays in step across them."""
        b = bytearray(self.random_bytes())
        for i, c in enumerate(b):
            if c in MARKERS:
                b[i] = 0x00
        return bytes(b)

    def flip(self, pick: Callable[[int], int] | None = None) -> tuple[bytes, int, int]:
        """A base frame with one byte changed, at `pick(frame length)` or anywhere; returns
        (frame, position, new value)."""
        b = bytearray(self.base.make())
        pos = pick(len(b)) if pick is not None else self.rng.randrange(len(b))
        b[pos] ^= self.rng.randint(1, 255)
        return bytes(b), pos, b[pos]

    def truncated(self) -> bytes:
        f = self.base.make()
        return f[: self.rng.randint(1, len(f) - 1)]

    def bad_crc(self) -> bytes:
        return with_bad_crc(self.base.make())

    def unknown_id(self) -> bytes:
        return raw_frame(
            self.rng.choice(UNKNOWN_IDS),
            self.random_bytes(self.rng.randint(1, 255)),
            seq=self.rng.randrange(256),
            sysid=self.rng.randint(1, 255),
            compid=self.rng.randrange(256),
            crc_extra=self.rng.randrange(256),
        )

    def make(self, kind: str | None = None) -> bytes:
        kind = kind or self.rng.choice(self.kinds)
        if kind == "random":
            return self.random_bytes()
        if kind == "flip":
            return self.flip()[0]
        if kind == "truncated":
            return self.truncated()
        if kind == "bad_crc":
            return self.bad_crc()
        if kind == "unknown_id":
            return self.unknown_id()
        if kind == "wrong_sig":
            assert self.wrong_key is not None
            f = bytearray(self.wrong_key.make())
            if self.rng.random() < 0.5:
                # A forger also picks the signing timestamp: anywhere in its 48 bits, often far ahead.
                f[-12:-6] = self.rng.randrange(1 << 48).to_bytes(6, "little")
            return bytes(f)
        if kind == "unsigned":
            assert self.unsigned is not None
            return self.unsigned.make()
        raise AssertionError(kind)


@dataclass
class Rig:
    rx: MavCodec
    good: GoodFrames
    junk: Junk
    rng: random.Random
    fed_bytes: int = 0
    decoded: list[MAVLinkMessage] = field(default_factory=list)

    def feed(self, data: bytes, *, datagram: bool) -> None:
        self.fed_bytes += len(data)
        self.decoded.extend(self.rx.decode(data, datagram=datagram))

    def recovered_ids(self) -> tuple[list[int], int]:
        """Ids of the good frames that came out, in order, and the number of decoded frames that
        are not good frames (phantoms: junk that happened to pass every check).

        An intact frame of the junk's own base sender is not a phantom: that sender holds the key,
        so when mutation left one of its frames whole (a flip in an earlier frame of a datagram, say),
        accepting it is right."""
        ids, phantoms = [], 0
        for m in self.decoded:
            buf = bytes(m.get_msgbuf())
            i = self.good.by_bytes.get(buf)
            if i is not None:
                ids.append(i)
            elif buf not in self.junk.base.by_bytes:
                phantoms += 1
        return ids, phantoms


def _rig(seed: int, *, signed: bool) -> Rig:
    rng = random.Random(seed)
    nrng = np.random.default_rng(seed)
    signing = SigningConfig(KEY) if signed else None
    good = GoodFrames(MavCodec(1, 1, signing), rng)
    # Junk bases come from another sender with the same key; their ids never collide with good ones.
    base = GoodFrames(MavCodec(7, 1, signing), rng, first_id=1 << 31)
    wrong = GoodFrames(MavCodec(1, 1, SigningConfig(WRONG_KEY)), rng, first_id=1 << 30) if signed else None
    unsigned = GoodFrames(MavCodec(1, 1), rng, first_id=3 << 29) if signed else None
    return Rig(MavCodec(255, 190, signing), good, Junk(rng, nrng, base, wrong, unsigned), rng)


class _Timer:
    """Prints how long a block took for `n` units (frames, datagrams, stream items); asserts nothing."""

    def __init__(self, label: str, n: int, unit: str = "frames") -> None:
        self.label, self.n, self.unit = label, n, unit

    def __enter__(self) -> _Timer:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        dt = time.perf_counter() - self.t0
        print(f"\n[fuzz] {self.label}: {self.n} {self.unit} in {dt:.2f} s ({self.n / dt:,.0f} {self.unit}/s)")


# --- each kind of bad frame, one per datagram, then a good one ---------------------------------

# (kind, signed link, counter that must count each one exactly once)
CATEGORIES = [
    ("random", False, None),
    ("truncated", False, "rx_truncated"),
    ("bad_crc", False, "rx_bad_crc"),
    ("unknown_id", False, "rx_unknown_id"),
    ("unknown_id", True, "rx_unknown_id"),
    ("wrong_sig", True, "rx_bad_signature"),
    ("unsigned", True, "rx_bad_signature"),
]


def test_budget_is_at_least_100k_frames() -> None:
    # Lower bound of frames fed: category tests (CATEGORIES plus the two byte-change tests) feed one
    # bad and one good frame per case; mixed tests feed at least one frame per datagram or item.
    total = (
        (len(CATEGORIES) + 2) * 2 * N_PER_CATEGORY
        + N_DATAGRAMS_UNSIGNED
        + N_DATAGRAMS_SIGNED
        + N_STREAM_ITEMS_UNSIGNED
        + N_STREAM_ITEMS_SIGNED
    )
    assert total >= 100_000


@pytest.mark.parametrize(
    ("kind", "signed", "counter"),
    CATEGORIES,
    ids=[f"{k}-{'signed' if s else 'plain'}" for k, s, _ in CATEGORIES],
)
def test_each_bad_kind_is_counted_once_and_the_next_good_frame_survives(
    kind: str, signed: bool, counter: str | None
) -> None:
    rig = _rig(SEED + 100 * CATEGORIES.index((kind, signed, counter)), signed=signed)
    with _Timer(f"category {kind} signed={signed}", 2 * N_PER_CATEGORY):
        for _ in range(N_PER_CATEGORY):
            rig.feed(rig.junk.make(kind), datagram=True)
            rig.feed(rig.good.make(), datagram=True)
    s = rig.rx.stats
    ids, phantoms = rig.recovered_ids()
    assert ids == list(range(N_PER_CATEGORY))
    assert phantoms == 0
    assert s.rx_messages == N_PER_CATEGORY
    assert s.rx_bytes == rig.fed_bytes
    assert s.rx_seq_lost == 0  # junk comes from other senders or never decodes: no false loss
    if counter is None:  # random bytes: at least one error each, of whatever kind
        assert s.rx_errors >= N_PER_CATEGORY
    else:
        assert getattr(s, counter) == N_PER_CATEGORY, s.as_dict()
        assert s.rx_errors == N_PER_CATEGORY, s.as_dict()


def test_single_byte_changes_are_caught_by_crc_or_header_checks() -> None:
    # Given frames with one byte changed anywhere but the magic, length and message id bytes (which
    # move the frame boundary or the CRC seed) ...
    rig = _rig(SEED + 1, signed=False)
    expect_crc = expect_trunc = expect_flags = 0
    with _Timer("single-byte changes", 2 * N_PER_CATEGORY):
        for _ in range(N_PER_CATEGORY):
            bad, pos, value = rig.junk.flip(lambda n: rig.rng.choice([2, 3, 4, 5, 6, *range(10, n)]))
            if pos == 2:
                # incompat_flags: the "signed" bit makes the frame 13 bytes longer than the datagram
                if value & mavlink.MAVLINK_IFLAG_SIGNED:
                    expect_trunc += 1
                else:
                    expect_flags += 1
            else:
                expect_crc += 1
            rig.feed(bad, datagram=True)
            rig.feed(rig.good.make(), datagram=True)
    # ... then none is delivered, and each is counted where its kind says.
    s = rig.rx.stats
    ids, phantoms = rig.recovered_ids()
    assert (len(ids), phantoms) == (N_PER_CATEGORY, 0)
    assert (s.rx_bad_crc, s.rx_truncated, s.rx_bad_length) == (expect_crc, expect_trunc, expect_flags)
    assert s.rx_errors == N_PER_CATEGORY
    assert expect_crc and expect_trunc and expect_flags  # every branch was exercised


def _at(pos: int) -> Callable[[int], int]:
    return lambda _frame_len: pos


def test_boundary_byte_changes_never_break_the_parser() -> None:
    # Changing the magic, length or message id byte can, rarely, yield a frame that passes (another
    # message with the same crc_extra, a shorter frame whose CRC happens to match). Not delivering
    # garbage is then impossible in general; what must hold is that nothing raises, the next datagram
    # is intact, and such passes stay rare.
    rig = _rig(SEED + 2, signed=False)
    with _Timer("boundary-byte changes", 2 * N_PER_CATEGORY):
        for i in range(N_PER_CATEGORY):
            boundary_byte = (0, 1, 7, 8, 9)[i % 5]
            rig.feed(rig.junk.flip(_at(boundary_byte))[0], datagram=True)
            rig.feed(rig.good.make(), datagram=True)
    ids, phantoms = rig.recovered_ids()
    print(f"[fuzz] boundary-byte changes that decoded as some message: {phantoms} of {N_PER_CATEGORY}")
    assert ids == list(range(N_PER_CATEGORY))
    assert phantoms <= N_PER_CATEGORY // 100
    assert rig.rx.stats.rx_errors + phantoms >= N_PER_CATEGORY


# --- mixed datagrams ----------------------------------------------------------------------------


def _datagram_mix(rig: Rig, n: int) -> tuple[int, int]:
    """Feed n datagrams: good frames alone, good frames then junk, or junk alone.
    Returns (good frames sent, datagrams holding junk)."""
    rng, n_good, n_junky = rig.rng, 0, 0
    for _ in range(n):
        r = rng.random()
        parts: list[bytes] = []
        if r < 0.6:
            k = rng.randint(1, 3)
            parts += [rig.good.make() for _ in range(k)]
            n_good += k
        if r >= 0.4:
            parts += [rig.junk.make() for _ in range(rng.randint(1, 3))]
            n_junky += 1
        rig.feed(b"".join(parts), datagram=True)
    return n_good, n_junky


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_datagrams_of_good_and_bad_frames(signed: bool) -> None:
    n = N_DATAGRAMS_SIGNED if signed else N_DATAGRAMS_UNSIGNED
    rig = _rig(SEED + 10 + signed, signed=signed)
    with _Timer(f"mixed datagrams signed={signed}", n, "datagrams"):
        n_good, n_junky = _datagram_mix(rig, n)
    s = rig.rx.stats
    ids, phantoms = rig.recovered_ids()
    print(
        f"[fuzz] mixed datagrams signed={signed}: {n_good} good frames, {n_junky} junk datagrams, "
        f"phantoms {phantoms}, stats {s.as_dict()}"
    )
    # Every good frame came out, once, in order, whatever shared its datagram after it.
    assert ids == list(range(n_good))
    # Every datagram with junk in it left at least one mark in the counters (or passed as a phantom).
    assert s.rx_errors + phantoms >= n_junky
    assert s.rx_bytes == rig.fed_bytes
    assert s.rx_messages == len(rig.decoded)
    assert s.rx_seq_lost == 0  # none of the good sender's frames was lost, and junk is not "loss"
    if signed:
        # Nothing without a valid signature gets through a signed link: no phantoms at all.
        assert phantoms == 0
        assert s.rx_bad_signature > 0
    else:
        assert phantoms <= n_junky // 1000 + 5
    assert min(s.rx_bad_prefix, s.rx_bad_crc, s.rx_truncated, s.rx_unknown_id) > 0


# --- byte streams split anywhere -------------------------------------------------------------------


def _chunks(data: bytes, rng: random.Random) -> Iterator[bytes]:
    """Split at random points: many tiny chunks (serial) and some large ones (TCP)."""
    i = 0
    while i < len(data):
        n = rng.randint(1, 16) if rng.random() < 0.3 else rng.randint(17, 700)
        yield data[i : i + n]
        i += n


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_stream_of_good_and_bad_frames_split_anywhere(signed: bool) -> None:
    n = N_STREAM_ITEMS_SIGNED if signed else N_STREAM_ITEMS_UNSIGNED
    rig = _rig(SEED + 20 + signed, signed=signed)
    rng = rig.rng
    # Given a byte stream of good frames, marker-free noise and arbitrary junk
    items: list[tuple[str, bytes]] = []
    for _ in range(n):
        r = rng.random()
        if r < 0.55:
            items.append(("good", rig.good.make()))
        elif r < 0.7:
            items.append(("noise", rig.junk.marker_free()))
        else:
            items.append(("junk", rig.junk.make()))
    stream = b"".join(b for _, b in items)
    # When it arrives in chunks cut at random points
    with _Timer(f"stream signed={signed}", n, "items"):
        for chunk in _chunks(stream, rng):
            rig.feed(chunk, datagram=False)
    ids, phantoms = rig.recovered_ids()
    got = set(ids)
    # Then every good frame that starts where the parser is in step is recovered.
    in_step, must, missed = True, 0, []
    for kind, data in items:
        if kind == "good":
            i = rig.good.by_bytes[data]
            if in_step:
                must += 1
                if i not in got:
                    missed.append(i)
            in_step = i in got
        elif kind == "junk":
            in_step = False
    s = rig.rx.stats
    print(
        f"[fuzz] stream signed={signed}: {len(ids)} of {len(rig.good.by_bytes)} good frames recovered, "
        f"{must} guaranteed, phantoms {phantoms}, stats {s.as_dict()}"
    )
    assert missed == []
    assert must > n // 4  # the guarantee covered a good part of the stream
    assert ids == sorted(got) and len(ids) == len(got)  # in order, none twice
    assert s.rx_truncated == 0  # a stream has no datagram boundaries to truncate at
    assert s.rx_bytes == len(stream)
    if signed:
        assert phantoms == 0
        # The good sender's frames that were swallowed by junk show up as sequence gaps, exactly.
        assert s.rx_seq_lost == len(rig.good.by_bytes) - len(ids)
    else:
        assert phantoms <= 5


# --- a real UDP pair on loopback ---------------------------------------------------------------------


async def _until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    async with asyncio.timeout(timeout_s):  # loopback delivers in microseconds; this only bounds a hang
        while not cond():
            await asyncio.sleep(0.001)


def _has_read(codec: MavCodec, n_bytes: int) -> Callable[[], bool]:
    return lambda: codec.stats.rx_bytes >= n_bytes


async def test_udp_pair_survives_a_garbage_burst(free_udp_port: Callable[[], int]) -> None:
    # Given a udpin endpoint decoding datagrams and a udpout peer
    port = free_udp_port()
    rx_codec, tx_codec = MavCodec(255, 190), MavCodec(1, 1)
    received: list[MAVLinkMessage] = []
    handler_errors: list[BaseException] = []

    def on_bytes(data: bytes, _peer: Any) -> None:
        try:
            received.extend(rx_codec.decode(data, datagram=True))
        except BaseException as e:  # the transport would log and swallow it; the test must see it
            handler_errors.append(e)
            raise

    replies: list[MAVLinkMessage] = []
    reply_codec = MavCodec(1, 1)
    server = UdpTransport(parse_url(f"udpin:127.0.0.1:{port}"), on_bytes)
    client = UdpTransport(
        parse_url(f"udpout:127.0.0.1:{port}"),
        lambda d, _p: replies.extend(reply_codec.decode(d, datagram=True)),
    )
    await server.start()
    await client.start()
    try:
        # When the peer sends a burst of 3000 garbage datagrams of every kind (paced in batches so the
        # socket buffer never overflows: the point is the parser, not UDP loss)
        rig = _rig(SEED + 30, signed=False)
        sent = 0
        for batch in range(60):
            for j in range(50):
                junk = b"" if (batch, j) == (0, 0) else rig.junk.make()
                if j == 49:
                    junk = rig.junk.random_bytes(8000)  # a large one per batch
                client.send(junk)
                sent += len(junk)
            await _until(_has_read(rx_codec, sent))
        # ending with the header of a frame that promises 255 more bytes than its datagram holds
        tail = tx_codec.encode(mavlink.MAVLink_statustext_message(6, b"x" * 50))[:10]
        client.send(tail)
        sent += len(tail)
        await _until(_has_read(rx_codec, sent))
        # and then good frames
        good = [tx_codec.encode(heartbeat()) for _ in range(200)]
        for f in good:
            client.send(f)
        await _until(lambda: len(received) >= len(good))
        # Then the reader never raised, the garbage was counted, and every good frame came through.
        assert handler_errors == []
        assert [bytes(m.get_msgbuf()) for m in received] == good
        assert rx_codec.stats.rx_errors >= 3000  # every non-empty garbage datagram left a mark
        assert rx_codec.stats.rx_seq_lost == 0
        # And the link still works the other way: udpin answers the peer it heard last.
        server.send(MavCodec(255, 190).encode(heartbeat()))
        await _until(lambda: len(replies) == 1)
        assert replies[0].get_srcSystem() == 255
        assert server.tx_dropped == 0 and client.tx_dropped == 0
    finally:
        await client.close()
        await server.close()
