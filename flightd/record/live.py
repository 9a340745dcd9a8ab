"""The live view: the recorder's channels served over the Foxglove WebSocket protocol
(`foxglove.websocket.v1`, foxglove-sdk's server), for Foxglove's "Open connection" on
ws://HOST:PORT.

The server is a sink on the recorder's `foxglove.Context` (flightd.record.publish), so a client
sees the same channels as the file, live, except the lossless replay inputs. It runs on the SDK's
own threads; nothing here touches the asyncio loop. Each client has a bounded queue (`backlog`
messages): a client too slow for it loses the oldest messages (images first, by volume), the
daemon never waits for it. Images are encoded only while a sink (the file or a client subscribed
to /camera) wants them.
"""

from __future__ import annotations

from typing import Any

import foxglove

from flightd.log import get_logger
from flightd.record.publish import REPLAY_PREFIX

log = get_logger("flightd.record.live")


def _not_replay(ch: Any) -> bool:
    return not str(ch.topic).startswith(REPLAY_PREFIX)


class LiveServer:
    def __init__(self, context: foxglove.Context, host: str, port: int, backlog: int) -> None:
        self.context = context
        self.host = host
        self.requested_port = port
        self.backlog = backlog
        self.server: Any = None

    @property
    def port(self) -> int:
        return int(self.server.port) if self.server is not None else 0

    def start(self) -> int:
        """Bind and serve; returns the port (OSError-like RuntimeError from the SDK on a clash)."""
        if self.server is None:
            self.server = foxglove.start_server(
                name="flightd",
                host=self.host,
                port=self.requested_port,
                context=self.context,
                channel_filter=_not_replay,
                message_backlog_size=self.backlog,
            )
            log.info("live view serving", url=f"ws://{self.host}:{self.port}", backlog=self.backlog)
        return self.port

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
            log.info("live view stopped")
