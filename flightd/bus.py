"""In-process message bus: named topics with latest-value semantics (like PX4 uORB), and a few
bounded queues for things that must not be overwritten (operator commands).

Every topic counts what was published, what its readers missed (`dropped`) and when it last
changed, so `top`-style introspection reads the same numbers the tasks see.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


RATE_WINDOW_S = 1.0  # `top`'s publish rate covers about the last second


@dataclass(slots=True)
class TopicStats:
    """Counters of one topic or queue. `on_publish` is O(1): the control loop publishes at 200 Hz.

    The rate is a sliding-window estimate from two fixed windows of RATE_WINDOW_S on the host's
    monotonic clock (the count of the previous window weighted by how much of it still overlaps
    the last second, plus the current one's), so it needs no list of publish times and falls to 0
    within two windows after a topic goes silent.
    """

    name: str
    published: int = 0
    dropped: int = 0
    last_t_s: float = float("nan")  # message time of the newest value (daemon clock)
    last_mono_s: float = float("nan")  # host monotonic time of the newest publish
    _win: int = -1  # index of the current rate window
    _win_count: int = 0
    _prev_count: int = 0

    def on_publish(self, mono_s: float) -> None:
        self.published += 1
        self.last_mono_s = mono_s
        win = int(mono_s // RATE_WINDOW_S)
        if win != self._win:
            self._prev_count = self._win_count if win == self._win + 1 else 0
            self._win, self._win_count = win, 0
        self._win_count += 1

    def rate_hz(self, mono_s: float) -> float:
        win = int(mono_s // RATE_WINDOW_S)
        frac = mono_s / RATE_WINDOW_S - win  # how far into the current window `now` is
        if win == self._win:
            return (self._prev_count * (1.0 - frac) + self._win_count) / RATE_WINDOW_S
        if win == self._win + 1:
            return self._win_count * (1.0 - frac) / RATE_WINDOW_S
        return 0.0

    def age_s(self, mono_s: float) -> float:
        """Host seconds since the newest publish (NaN before the first)."""
        return mono_s - self.last_mono_s

    def as_dict(self, mono_s: float) -> dict[str, Any]:
        age = self.age_s(mono_s)
        return {
            "name": self.name,
            "published": self.published,
            "dropped": self.dropped,
            "rate_hz": round(self.rate_hz(mono_s), 2),
            "age_s": round(age, 3) if math.isfinite(age) else None,
            "last_t_s": self.last_t_s if math.isfinite(self.last_t_s) else None,
        }


class Topic(Generic[T]):
    """Latest-value slot. Readers either peek (`latest`) or wait for the next value (`Subscription`)."""

    def __init__(
        self, name: str, msg_type: type[T] | None = None, *, now: Callable[[], float] = time.monotonic
    ) -> None:
        self.name = name
        self.msg_type = msg_type
        self.stats = TopicStats(name)
        self._now = now
        self._value: T | None = None
        self._seq = 0
        self._changed = asyncio.Event() if _has_loop() else None

    def publish(self, msg: T, t_s: float | None = None) -> None:
        if self.msg_type is not None and not isinstance(msg, self.msg_type):
            raise TypeError(f"topic {self.name!r} carries {self.msg_type.__name__}, got {type(msg).__name__}")
        self._value = msg
        self._seq += 1
        self.stats.on_publish(self._now())
        stamp = t_s if t_s is not None else getattr(msg, "t_s", None)
        if stamp is not None:
            self.stats.last_t_s = float(stamp)
        ev = self._event()
        ev.set()
        # A fresh event per generation: waiters of this generation wake, later ones wait again.
        self._changed = asyncio.Event()

    def latest(self) -> T | None:
        return self._value

    @property
    def seq(self) -> int:
        return self._seq

    def _event(self) -> asyncio.Event:
        if self._changed is None:
            self._changed = asyncio.Event()
        return self._changed

    async def wait_after(self, seq: int) -> tuple[int, T]:
        while self._seq <= seq or self._value is None:
            await self._event().wait()
        return self._seq, self._value

    def subscribe(self) -> Subscription[T]:
        return Subscription(self)


class Subscription(Generic[T]):
    """A reader's cursor on a topic; values it never saw because newer ones replaced them are counted."""

    def __init__(self, topic: Topic[T]) -> None:
        self.topic = topic
        self._seen = topic.seq
        self.missed = 0

    async def next(self) -> T:
        seq, value = await self.topic.wait_after(self._seen)
        self._advance_to(seq)
        return value

    def poll(self) -> T | None:
        """The newest value if one arrived since the last read, else None (never blocks)."""
        if self.topic.seq <= self._seen:
            return None
        self._advance_to(self.topic.seq)
        return self.topic.latest()

    def _advance_to(self, seq: int) -> None:
        # Values published between the last read and this one were replaced unseen: count them.
        if seq > self._seen + 1:
            lost = seq - self._seen - 1
            self.missed += lost
            self.topic.stats.dropped += lost
        self._seen = seq


class BoundedQueue(Generic[T]):
    """FIFO for messages that must each be seen; when full, the oldest is dropped and counted."""

    def __init__(self, name: str, maxsize: int = 8, *, now: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.stats = TopicStats(name)
        self._now = now
        self._q: asyncio.Queue[T] = asyncio.Queue(maxsize=maxsize)

    def put(self, msg: T) -> None:
        if self._q.full():
            self._q.get_nowait()
            self.stats.dropped += 1
        self._q.put_nowait(msg)
        self.stats.on_publish(self._now())
        stamp = getattr(msg, "t_s", None)
        if stamp is not None:
            self.stats.last_t_s = float(stamp)

    async def get(self) -> T:
        return await self._q.get()

    def get_nowait(self) -> T | None:
        try:
            return self._q.get_nowait()
        except asyncio.QueueEmpty:
            return None


class Bus:
    """Registry of topics and queues by name; `topic()` creates on first use with a fixed type."""

    def __init__(self, *, now: Callable[[], float] = time.monotonic) -> None:
        self.now = now  # host monotonic seconds, for rates and ages (tests inject their own)
        self._topics: dict[str, Topic[Any]] = {}
        self._queues: dict[str, BoundedQueue[Any]] = {}

    def topic(self, name: str, msg_type: type[T]) -> Topic[T]:
        existing = self._topics.get(name)
        if existing is not None:
            if existing.msg_type is not msg_type:
                raise TypeError(f"topic {name!r} is {existing.msg_type}, asked as {msg_type}")
            return existing
        t: Topic[T] = Topic(name, msg_type, now=self.now)
        self._topics[name] = t
        return t

    def find(self, name: str) -> Topic[Any] | None:
        """The topic of that name if something created it, else None (introspection, recording)."""
        return self._topics.get(name)

    def queue(self, name: str, maxsize: int = 8) -> BoundedQueue[Any]:
        if name not in self._queues:
            self._queues[name] = BoundedQueue(name, maxsize, now=self.now)
        return self._queues[name]

    def stats(self) -> list[TopicStats]:
        return [t.stats for t in self._topics.values()] + [q.stats for q in self._queues.values()]

    def top(self) -> list[dict[str, Any]]:
        """Every topic and queue with rate, age, published and dropped, by name (`flightctl top`)."""
        now = self.now()
        return sorted((st.as_dict(now) for st in self.stats()), key=lambda d: d["name"])


def _has_loop() -> bool:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True
