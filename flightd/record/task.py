"""The recorder task: one reader per bus topic writes every value it sees to MCAP; JPEG encoding and
file writes run in a single worker thread so publishers never wait on the disk.

Subscribes: every topic named in the profile (default: all perception, control and link topics).
Values a topic replaced before the recorder read them are counted as dropped on that topic.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from flightd.bus import Bus
from flightd.log import get_logger
from flightd.record.mcap_log import McapRecorder
from flightd.record.tlog import TlogWriter

log = get_logger("flightd.record")

DEFAULT_TOPICS = (
    "odometry",
    "vehicle_status",
    "link_status",
    "setpoint",
    "control_state",
    "camera",
    "tof",
    "detections",
    "detections_3d",
    "wall_plane",
    "servo_state",
    "target_estimate",
)


class RecorderTask:
    def __init__(
        self,
        bus: Bus,
        directory: str | Path,
        topics: tuple[str, ...] = DEFAULT_TOPICS,
        *,
        replay_inputs: bool = False,
    ) -> None:
        self.bus = bus
        self.replay_inputs = replay_inputs  # also write camera / ToF losslessly for `flightd replay`
        self.dir = Path(directory)
        self.topics = topics
        self.mcap: McapRecorder | None = None
        self.tlog: TlogWriter | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="recorder")
        self._tasks: list[asyncio.Task[None]] = []

    @property
    def recording(self) -> bool:
        return self.mcap is not None

    def start(self) -> Path:
        """Open a new recording (MCAP + tlog) named by the wall-clock time; returns the MCAP path."""
        if self.mcap is not None:
            return self.mcap.path
        self.dir.mkdir(parents=True, exist_ok=True)
        stem = time.strftime("flight-%Y%m%d-%H%M%S")
        self.mcap = McapRecorder(self.dir / f"{stem}.mcap", replay_inputs=self.replay_inputs)
        self.tlog = TlogWriter(self.dir / f"{stem}.tlog")
        for name in self.topics:
            topic = self.bus.find(name)  # only topics this build publishes
            if topic is not None:
                self._tasks.append(
                    asyncio.create_task(self._follow(name, topic.subscribe()), name=f"rec {name}")
                )
        log.info("recording started", mcap=str(self.mcap.path), topics=len(self._tasks))
        return self.mcap.path

    def on_mavlink(self, frame: bytes) -> None:
        """Raw MAVLink frames in either direction (the link calls this)."""
        if self.tlog is not None:
            self.tlog.write(frame)

    async def _follow(self, name: str, sub: Any) -> None:
        loop = asyncio.get_running_loop()
        while self.mcap is not None:
            msg = await sub.next()
            rec = self.mcap
            if rec is None:
                return
            await loop.run_in_executor(self._pool, rec.record, f"/{name}", msg)

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        rec, self.mcap = self.mcap, None
        if rec is not None:
            await asyncio.get_running_loop().run_in_executor(self._pool, rec.close)
            log.info("recording stopped", mcap=str(rec.path), messages=rec.messages)
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    def status(self) -> dict[str, Any]:
        return {
            "recording": self.recording,
            "file": str(self.mcap.path) if self.mcap else None,
            "messages": self.mcap.messages if self.mcap else 0,
        }
