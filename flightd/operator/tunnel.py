"""Introspection over MAVLink: a request names a provider, the reply is its JSON dict in TUNNEL chunks
(pure codec: bytes in, bytes out; no asyncio, no sockets).

Both directions travel in TUNNEL (common.xml message 385: payload_type, payload_length, 128-byte
payload), in the private payload-type range (>= 32768):

    REQUEST (PAYLOAD_REQUEST = 32800), from the console:
        u8 version | u16 request id | u8 op | data
        op OP_GET:    data = provider name (UTF-8, at most MAX_NAME_BYTES)
        op OP_RESEND: data = u16 chunk indices the console still lacks (at most MAX_RESEND per request)
    REPLY chunk (PAYLOAD_REPLY = 32801), from the daemon:
        u8 version | u16 request id | u16 chunk index | u16 chunk count | data (<= CHUNK_DATA_BYTES)

All integers little-endian. The chunks' data, concatenated in index order, is the body: zlib of the
JSON object {"ok": true, "data": {...}} or {"ok": false, "error": "..."}. A body is capped at
MAX_BODY_BYTES (compressed) and at MAX_DECOMPRESSED_BYTES once inflated, so neither side can be
made to hold an unbounded reply.

`Reassembler` collects one request's chunks in any order, ignores duplicates and chunks of other
requests, tells which are still missing, and rejects chunks that contradict each other (a
different count or different data for an index).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

PAYLOAD_REQUEST = 32800  # MAV_TUNNEL_PAYLOAD_TYPE: private range starts at 32768
PAYLOAD_REPLY = 32801
TUNNEL_PAYLOAD_BYTES = 128  # TUNNEL.payload is uint8[128]
VERSION = 1

OP_GET = 1
OP_RESEND = 2

_REQ = struct.Struct("<BHB")
_CHUNK = struct.Struct("<BHHH")
CHUNK_DATA_BYTES = TUNNEL_PAYLOAD_BYTES - _CHUNK.size  # 121
MAX_NAME_BYTES = TUNNEL_PAYLOAD_BYTES - _REQ.size
MAX_RESEND = (TUNNEL_PAYLOAD_BYTES - _REQ.size) // 2  # indices one resend request can carry
MAX_BODY_BYTES = 32 * 1024  # compressed reply cap: 271 chunks, a few seconds on a 57600-baud radio
MAX_CHUNKS = -(-MAX_BODY_BYTES // CHUNK_DATA_BYTES)
MAX_DECOMPRESSED_BYTES = 1024 * 1024  # an inflated reply larger than this is refused (zip bomb)


class TunnelError(ValueError):
    """A payload that is not a valid request or reply chunk, or a body that cannot be decoded."""


@dataclass(frozen=True, slots=True)
class Request:
    request_id: int
    op: int
    name: str = ""  # OP_GET
    indices: tuple[int, ...] = ()  # OP_RESEND


@dataclass(frozen=True, slots=True)
class Chunk:
    request_id: int
    index: int
    count: int
    data: bytes


# --- requests ---------------------------------------------------------------------------------------


def encode_get(request_id: int, name: str) -> bytes:
    raw = name.encode()
    if not raw or len(raw) > MAX_NAME_BYTES:
        raise TunnelError(f"provider name must have 1 to {MAX_NAME_BYTES} bytes, has {len(raw)}")
    return _REQ.pack(VERSION, request_id & 0xFFFF, OP_GET) + raw


def encode_resend(request_id: int, indices: Sequence[int]) -> bytes:
    if not indices or len(indices) > MAX_RESEND:
        raise TunnelError(f"a resend names 1 to {MAX_RESEND} chunks, not {len(indices)}")
    return _REQ.pack(VERSION, request_id & 0xFFFF, OP_RESEND) + struct.pack(f"<{len(indices)}H", *indices)


def decode_request(payload: bytes) -> Request:
    if len(payload) < _REQ.size:
        raise TunnelError(f"request of {len(payload)} bytes is shorter than its {_REQ.size}-byte header")
    version, rid, op = _REQ.unpack_from(payload)
    if version != VERSION:
        raise TunnelError(f"request version {version}, expected {VERSION}")
    data = bytes(payload[_REQ.size :])
    if op == OP_GET:
        try:
            name = data.decode()
        except UnicodeDecodeError:
            raise TunnelError("provider name is not UTF-8") from None
        if not name:
            raise TunnelError("request names no provider")
        return Request(rid, op, name=name)
    if op == OP_RESEND:
        if not data or len(data) % 2:
            raise TunnelError(f"resend list of {len(data)} bytes is not a list of u16 indices")
        return Request(rid, op, indices=struct.unpack(f"<{len(data) // 2}H", data))
    raise TunnelError(f"unknown request op {op}")


# --- replies ----------------------------------------------------------------------------------------


def encode_body(obj: dict[str, Any]) -> bytes:
    """zlib(JSON) of a reply object; TunnelError when it exceeds MAX_BODY_BYTES compressed."""
    try:
        text = json.dumps(obj, separators=(",", ":"), default=str, allow_nan=False)
    except ValueError as e:  # NaN / inf: providers pass values through record.mcap_log.to_jsonable
        raise TunnelError(f"reply is not JSON-encodable: {e}") from None
    body = zlib.compress(text.encode(), 6)
    if len(body) > MAX_BODY_BYTES:
        raise TunnelError(f"reply of {len(body)} bytes (compressed) exceeds the {MAX_BODY_BYTES}-byte cap")
    return body


def decode_body(body: bytes) -> dict[str, Any]:
    d = zlib.decompressobj()
    try:
        raw = d.decompress(body, MAX_DECOMPRESSED_BYTES)
    except zlib.error as e:
        raise TunnelError(f"reply body does not inflate: {e}") from None
    if d.unconsumed_tail:
        raise TunnelError(f"reply inflates beyond {MAX_DECOMPRESSED_BYTES} bytes")
    try:
        obj = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as e:
        raise TunnelError(f"reply body is not JSON: {e}") from None
    if not isinstance(obj, dict):
        raise TunnelError("reply body is not a JSON object")
    return obj


def chunk_body(request_id: int, body: bytes) -> list[bytes]:
    """The TUNNEL payloads of one reply, in index order (one empty chunk for an empty body)."""
    if len(body) > MAX_BODY_BYTES:
        raise TunnelError(f"reply of {len(body)} bytes exceeds the {MAX_BODY_BYTES}-byte cap")
    pieces = [body[i : i + CHUNK_DATA_BYTES] for i in range(0, len(body), CHUNK_DATA_BYTES)] or [b""]
    n = len(pieces)
    return [_CHUNK.pack(VERSION, request_id & 0xFFFF, i, n) + p for i, p in enumerate(pieces)]


def decode_chunk(payload: bytes) -> Chunk:
    if len(payload) < _CHUNK.size:
        raise TunnelError(f"chunk of {len(payload)} bytes is shorter than its {_CHUNK.size}-byte header")
    version, rid, index, count = _CHUNK.unpack_from(payload)
    if version != VERSION:
        raise TunnelError(f"chunk version {version}, expected {VERSION}")
    if not 0 < count <= MAX_CHUNKS:
        raise TunnelError(f"chunk count {count} outside [1, {MAX_CHUNKS}]")
    if index >= count:
        raise TunnelError(f"chunk index {index} >= count {count}")
    return Chunk(rid, index, count, bytes(payload[_CHUNK.size :]))


class Reassembler:
    """One request's reply: `add()` chunks in any order, `missing()`, then `body()` once complete."""

    def __init__(self, request_id: int) -> None:
        self.request_id = request_id & 0xFFFF
        self.count: int | None = None
        self._parts: dict[int, bytes] = {}
        self.duplicates = 0

    def add(self, chunk: Chunk) -> bool:
        """True when the chunk was new for this request; TunnelError when it contradicts the others."""
        if chunk.request_id != self.request_id:
            return False
        if self.count is None:
            self.count = chunk.count
        elif chunk.count != self.count:
            raise TunnelError(f"chunk count changed from {self.count} to {chunk.count}")
        old = self._parts.get(chunk.index)
        if old is not None:
            if old != chunk.data:
                raise TunnelError(f"chunk {chunk.index} arrived twice with different data")
            self.duplicates += 1
            return False
        self._parts[chunk.index] = chunk.data
        return True

    @property
    def complete(self) -> bool:
        return self.count is not None and len(self._parts) == self.count

    def missing(self) -> list[int]:
        """Indices not yet received ([] also before the first chunk: the count is unknown then)."""
        return [i for i in range(self.count or 0) if i not in self._parts]

    def body(self) -> bytes:
        if not self.complete:
            raise TunnelError(f"reply incomplete: missing chunks {self.missing()[:10]}")
        return b"".join(self._parts[i] for i in range(len(self._parts)))
