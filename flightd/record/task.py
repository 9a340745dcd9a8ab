"""The recorder task: one reader per bus topic hands every value it sees to the Foxglove publisher
(flightd.record.publish) in a single worker thread, which writes the MCAP file and feeds the live
WebSocket server (flightd.record.live); publishers never wait on the disk or a client.

Subscribes: every topic named in the profile (default: all perception, control and link topics),
while recording or serving live. Values a topic replaced before the recorder read them are
counted as dropped on that topic. Besides the bus: the tracker's live tracks with each detection
(`tracks()`, read on the loop), the mission's policies view at POLICIES_RATE_HZ (`policies()`), and
the daemon's structlog lines (`log_event`, from any thread).

The readers hand each message to the writer thread's FIFO and go straight back to their topic, so
a slow camera frame (rectify + JPEG + lossless replay copy) never makes the 200 Hz odometry reader
miss samples, and the file keeps the order in which messages arrived. The FIFO is bounded
(MAX_PENDING messages, of which at most MAX_PENDING_FRAMES camera / ToF frames); what does not fit
is dropped and counted (`status()["write_dropped"]`). A frame no sink wants (not recording, no
live client on /camera or /tof) is not queued at all.

Every message is stamped with its receive time here, on the loop, in Unix ns on the autopilot's
clock (`now_ns`, flightd.record.timebase.UnixTime in the daemon): the FIFO keeps those stamps in
order, on every channel and across them. A ticker asks the writer thread every FLUSH_TICK_S
whether a flush is due, so a recording that went quiet still reaches the disk (within
FLUSH_PERIOD_S + FLUSH_TICK_S); the .tlog is stamped on the same clock and flushed by the same
ticker.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import foxglove

from flightd.bus import Bus
from flightd.log import get_logger, set_event_sink
from flightd.perception.camera import KannalaBrandtCamera
from flightd.perception.extrinsics import RigExtrinsics
from flightd.record.live import LiveServer
from flightd.record.mcap_log import McapRecorder, UtcClock, pack_replay_input
from flightd.record.publish import Publisher, RecordSettings
from flightd.record.tlog import TlogWriter

log = get_logger("flightd.record")

MAX_PENDING = 4096  # messages waiting for the writer thread: ~20 s of 200 Hz odometry
MAX_PENDING_FRAMES = 8  # camera / ToF frames among them (a raw 1440x1080 frame is 4.7 MB)
PACK_THREADS = 2  # lossless replay copies are zstd-compressed in parallel (zstandard releases the GIL)
PACK_ZSTD_LEVEL = 1  # as small as level 3 on camera frames (1.11 vs 1.10 MB), a little faster
FRAME_TYPES = ("CameraFrame", "ToFFrame")
FLUSH_TICK_S = 0.25  # how often the writer checks whether a wall-clock flush is due
POLICIES_RATE_HZ = 10.0  # the mission's policies view on /policies (wall clock)
LIVE_POLL_S = 0.1  # how often the readers ask whether a live client listens at all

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
    "frame_latency",  # each camera frame's stamps from capture to setpoint (flightd record latency)
    "mission_status",
    "contact",
)


def _log_flush(rec: McapRecorder) -> None:
    # How far the file on disk goes: what a kill -9 now would leave (debug: once a second).
    log.debug(
        "recording flushed",
        file=str(rec.path),
        messages=rec.flushed_messages,
        last_log_time_ns=rec.last_log_time_ns,
    )


class RecorderTask:
    def __init__(
        self,
        bus: Bus,
        directory: str | Path,
        topics: tuple[str, ...] = DEFAULT_TOPICS,
        *,
        replay_inputs: bool = False,
        settings: RecordSettings | None = None,
        rig: RigExtrinsics | None = None,
        lens: KannalaBrandtCamera | None = None,
        now_ns: Callable[[], int | None] | None = None,
        unix_offset_s: Callable[[], tuple[float, str] | None] | None = None,
        arm_angle_rad: float = 0.0,
        tracks: Callable[[], Any] | None = None,
        policies: Callable[[], tuple[float, dict[str, Any]] | None] | None = None,
        live: LiveServer | None = None,
    ) -> None:
        self.bus = bus
        self.replay_inputs = replay_inputs  # also write camera / ToF losslessly for `flightd replay`
        self.dir = Path(directory)
        self.topics = topics
        # Log times (Unix ns); None while the time base is not chosen yet (flightd.record.timebase)
        self.now_ns: Callable[[], int | None] = now_ns or UtcClock()
        self._utc = UtcClock()
        self.context = foxglove.Context()
        self.publisher = Publisher(
            self.context,
            rig=rig,
            lens=lens,
            settings=settings,
            unix_offset_s=unix_offset_s,
            arm_angle_rad=arm_angle_rad,
        )
        self.tracks = tracks
        self.policies = policies
        self.live = live
        if live is not None:
            live.context = self.context
        self.mcap: McapRecorder | None = None
        self.tlog: TlogWriter | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="recorder")
        self._pack_pool = ThreadPoolExecutor(PACK_THREADS, thread_name_prefix="recorder-pack")
        self._tasks: list[asyncio.Task[None]] = []
        self._lock = threading.Lock()  # the pending counters change on the loop and in the writer
        self._pending = 0
        self._pending_frames = 0
        self.write_dropped = 0
        self.write_errors = 0
        self.before_time_base = 0  # messages left out before the Unix time base was chosen
        self.live_serving = False
        self._live_checked_s = -math.inf
        self._live_any = False

    @property
    def recording(self) -> bool:
        return self.mcap is not None

    @property
    def active(self) -> bool:
        return self.mcap is not None or self.live_serving

    def start(self) -> Path:
        """Open a new recording (MCAP + tlog) named by the wall-clock time; returns the MCAP path."""
        if self.mcap is not None:
            return self.mcap.path
        self.dir.mkdir(parents=True, exist_ok=True)
        stem = time.strftime("flight-%Y%m%d-%H%M%S")
        # one base for the MCAP and the tlog, from the first message
        self.mcap = McapRecorder(
            self.dir / f"{stem}.mcap",
            replay_inputs=self.replay_inputs,
            clock_ns=self._utc,  # times the wall-clock flushes; every message's log time is given
            publisher=self.publisher,
        )
        self.tlog = TlogWriter(self.dir / f"{stem}.tlog", clock_ns=self._log_time_or_utc)
        self.mcap.on_flush = _log_flush
        self._follow_topics()
        log.info("recording started", mcap=str(self.mcap.path), topics=len(self._tasks))
        return self.mcap.path

    def start_live(self) -> int:
        """Serve the channels live (the LiveServer given); returns its port."""
        if self.live is None:
            raise RuntimeError("no live server configured")
        port = self.live.start()
        self.live_serving = True
        self._follow_topics()
        return port

    def _follow_topics(self) -> None:
        if self._tasks:
            return
        self.publisher.prepare(self._pack_pool)
        for name in self.topics:
            topic = self.bus.find(name)  # only topics this build publishes
            if topic is not None:
                self._pool.submit(self.publisher.declare, f"/{name}", topic.msg_type)
                self._tasks.append(
                    asyncio.create_task(self._follow(name, topic.subscribe()), name=f"rec {name}")
                )
        self._tasks.append(asyncio.create_task(self._ticker(), name="rec flush"))
        set_event_sink(self.log_event)

    def _log_time_or_utc(self) -> int:
        t = self.now_ns()
        return self._utc() if t is None else t

    def _stamp(self) -> int | None:
        t = self.now_ns()
        if t is None:
            self.before_time_base += 1
        return t

    def on_mavlink(self, frame: bytes) -> None:
        """Raw MAVLink frames in either direction (the link calls this)."""
        if self.tlog is not None:
            self.tlog.write(frame)

    def log_event(self, event: dict[str, Any]) -> None:
        """A structlog line (any thread): to /log, after what is queued."""
        if not self.active:
            return
        t_ns = self._stamp()
        if t_ns is None:
            return
        with self._lock:
            if self._pending >= MAX_PENDING:
                self.write_dropped += 1
                return
            self._pending += 1
        self._pool.submit(self.publisher.log_event, event, t_ns).add_done_callback(
            lambda f: self._written(f, False)
        )

    async def _follow(self, name: str, sub: Any) -> None:
        while self.active:
            msg = await sub.next()
            if not self.active:
                return
            self._submit(f"/{name}", msg)

    async def _ticker(self) -> None:
        next_policies = time.monotonic()
        while self.active:
            await asyncio.sleep(FLUSH_TICK_S if self.policies is None else 1.0 / POLICIES_RATE_HZ)
            rec = self.mcap
            if rec is not None:
                self._pool.submit(rec.tick).add_done_callback(self._ticked)  # after what is queued
            if self.tlog is not None:
                self.tlog.flush_if_due()
            if self.policies is not None and time.monotonic() >= next_policies:
                next_policies = time.monotonic() + 1.0 / POLICIES_RATE_HZ
                got = self.policies()
                if got is not None:
                    self._job(lambda pub, t_ns, got=got: pub.policies(got[0], got[1], t_ns))

    def _job(self, fn: Callable[[Publisher, int], None]) -> None:
        t_ns = self._stamp()
        if t_ns is None:
            return
        rec = self.mcap
        with self._lock:
            if self._pending >= MAX_PENDING:
                self.write_dropped += 1
                return
            self._pending += 1

        def run() -> None:
            fn(self.publisher, t_ns)
            if rec is not None:
                rec.wrote(t_ns)

        self._pool.submit(run).add_done_callback(lambda f: self._written(f, False))

    def _live_listened(self) -> bool:
        """Whether a live client is subscribed to any channel (asked of the SDK at most every
        LIVE_POLL_S: it is per channel)."""
        now = time.monotonic()
        if now >= self._live_checked_s + LIVE_POLL_S:
            self._live_checked_s = now
            self._live_any = self.publisher.any_sink()
        return self._live_any

    def _wanted(self, kind: str) -> bool:
        """Whether a frame has a sink: the file, or a live client on its channel."""
        if self.mcap is not None:
            return True
        ch = self.publisher.ch_image if kind == "CameraFrame" else self.publisher.ch_tof
        return bool(ch.has_sinks())

    def _submit(self, topic: str, msg: Any) -> None:
        if self.mcap is None and not self._live_listened():
            return  # serving live, nobody subscribed: nothing to encode
        kind = type(msg).__name__
        frame = kind in FRAME_TYPES
        if frame and not self._wanted(kind):
            return
        t_ns = self._stamp()  # receive time, before any queueing
        if t_ns is None:
            return
        rec = self.mcap
        extra = None
        if kind == "Detections" and self.tracks is not None:
            extra = self.tracks()  # the tracker's state now, read on its own loop
        with self._lock:
            if self._pending >= MAX_PENDING or (frame and self._pending_frames >= MAX_PENDING_FRAMES):
                self.write_dropped += 1
                return
            self._pending += 1
            self._pending_frames += frame
        pub = self.publisher

        def write(packed: bytes | None) -> None:
            if rec is not None and rec.closed:
                return
            pub.publish(topic, msg, packed, t_ns, extra)
            if rec is not None:
                rec.wrote(t_ns)

        if frame and rec is not None and rec.replay_inputs:
            packing = self._pack_pool.submit(pack_replay_input, msg, PACK_ZSTD_LEVEL)
            # The writer takes jobs in order and waits for this one's packing only when it is due.
            fut = self._pool.submit(lambda: write(packing.result()))
        else:
            fut = self._pool.submit(write, None)  # one thread: FIFO, order kept
        fut.add_done_callback(lambda f: self._written(f, frame))

    def _written(self, fut: Future[None], frame: bool) -> None:
        with self._lock:
            self._pending -= 1
            self._pending_frames -= frame
        self._ticked(fut)

    def _ticked(self, fut: Future[None]) -> None:
        if not fut.cancelled() and fut.exception() is not None:
            self.write_errors += 1  # e.g. disk full: counted and logged, the flight goes on
            if self.write_errors in (1, 10, 100, 1000):
                log.error("recording write failed", error=str(fut.exception()), count=self.write_errors)

    async def _stop_readers(self) -> None:
        set_event_sink(None)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()

    async def stop(self) -> None:
        """Stop recording (the live view, if serving, goes on)."""
        rec, self.mcap = self.mcap, None
        if not self.active:
            await self._stop_readers()
        if rec is not None:

            def close() -> None:
                self.publisher.replay_inputs = False
                rec.close()

            await asyncio.get_running_loop().run_in_executor(self._pool, close)
            log.info("recording stopped", mcap=str(rec.path), messages=rec.messages)
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    async def close(self) -> None:
        """Stop recording and the live view."""
        self.live_serving = False
        await self.stop()
        await self._stop_readers()
        if self.live is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.live.stop)

    def status(self) -> dict[str, Any]:
        return {
            "recording": self.recording,
            "file": str(self.mcap.path) if self.mcap else None,
            "messages": self.mcap.messages if self.mcap else 0,
            "flushed": self.mcap.flushed_messages if self.mcap else 0,  # on disk: what kill -9 leaves
            "pending": self._pending,
            "write_dropped": self.write_dropped,
            "write_errors": self.write_errors,
            "before_time_base": self.before_time_base,
            "live": {"serving": self.live_serving, "port": self.live.port if self.live else 0},
        }
