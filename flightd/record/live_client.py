"""A minimal client of the Foxglove WebSocket protocol, for checking and benchmarking the live view.

It speaks to `flightd.record.live`'s server as Foxglove's app does: offers the `foxglove.sdk.v1` and
`foxglove.websocket.v1` subprotocols, subscribes to the advertised channels it is asked for (all
by default) and counts each topic's MessageData frames, keeping the last payload of each. The
`websockets` package is imported only when the client runs (it is a development dependency).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import struct
from collections import defaultdict
from typing import Any

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # what Foxglove's app offers
OP_MESSAGE_DATA = 1  # binary opcode: u8 opcode, u32 subscription id, u64 log time, payload


class FoxgloveClient:
    """Subscribes to `topics` (None: every channel) as they are advertised and counts their messages."""

    def __init__(self, port: int, topics: tuple[str, ...] | None = None, host: str = "127.0.0.1") -> None:
        self.url = f"ws://{host}:{port}"
        self.topics = topics
        self.counts: dict[str, int] = defaultdict(int)
        self.last: dict[str, bytes] = {}
        self.advertised: dict[str, dict[str, Any]] = {}
        self.subprotocol: str | None = None
        self._subs: dict[int, str] = {}
        self._stop = asyncio.Event()
        self._stall_s = 0.0
        self.task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        import websockets

        async with websockets.connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:  # type: ignore[arg-type]
            self.subprotocol = ws.subprotocol
            while not self._stop.is_set():
                if self._stall_s > 0.0:  # a client that stops reading: the server's queue fills
                    stall, self._stall_s = self._stall_s, 0.0
                    await asyncio.sleep(stall)
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    await self._on_text(ws, json.loads(m))
                elif m[0] == OP_MESSAGE_DATA:
                    (sid,) = struct.unpack_from("<I", m, 1)
                    topic = self._subs.get(sid, "?")
                    self.counts[topic] += 1
                    self.last[topic] = bytes(m[13:])

    async def _on_text(self, ws: Any, d: dict[str, Any]) -> None:
        if d.get("op") != "advertise":
            return
        subs = []
        for ch in d["channels"]:
            self.advertised[ch["topic"]] = ch
            if self.topics is None or ch["topic"] in self.topics:
                sid = len(self._subs) + 1
                self._subs[sid] = ch["topic"]
                subs.append({"id": sid, "channelId": ch["id"]})
        if subs:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def stall(self, seconds: float) -> None:
        """Stop reading for `seconds` (a client on a congested link, or frozen)."""
        self._stall_s = seconds

    def start(self) -> None:
        self.task = asyncio.create_task(self._run(), name="foxglove client")

    async def wait_for(self, want: dict[str, int], timeout_s: float) -> None:
        """Until each topic has at least its count of messages; AssertionError after timeout_s."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while any(self.counts[t] < n for t, n in want.items()):
            if self.task is not None and self.task.done():
                self.task.result()  # raises what ended it
            assert loop.time() < deadline, (dict(self.counts), list(self.advertised))
            await asyncio.sleep(0.1)

    async def close(self) -> None:
        self._stop.set()
        if self.task is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.task, 5)
