"""In-process message bus: named topics with latest-value semantics (like PX4 uORB), and a few
bounded queues for things that must not be overwritten (operator commands).

Every topic counts what was published, what its readers missed (`dropped`) and when it last
changed, so `top`-style introspection reads the same numbers the tasks see.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


@dataclass(slots=True)
class TopicStats:
    name: str
    published: int = 0
    dropped: int = 0
    last_t_s: float = float("nan")


class Topic(Generic[T]):
    """Latest-value slot. Readers either peek (`latest`) or wait for the next value (`Subscription`)."""

    def __init__(self, name: str, msg_type: type[T] | None = None) -> None:
        self.name = name
        self.msg_type = msg_type
        self.stats = TopicStats(name)
        self._value: T | None = None
        self._seq = 0
        self._changed = asyncio.Event() if _has_loop() else None

    def publish(self, msg: T, t_s: float | None = None) -> None:
        if self.msg_type is not None and not isinstance(msg, self.msg_type):
            raise TypeError(f"topic {self.name!r} carries {self.msg_type.__name__}, got {type(msg).__name__}")
        self._value = msg
        self._seq += 1
        self.stats.published += 1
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

    def __init__(self, name: str, maxsize: int = 8) -> None:
        self.name = name
        self.stats = TopicStats(name)
        self._q: asyncio.Queue[T] = asyncio.Queue(maxsize=maxsize)

    def put(self, msg: T) -> None:
        if self._q.full():
            self._q.get_nowait()
            self.stats.dropped += 1
        self._q.put_nowait(msg)
        self.stats.published += 1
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

    def __init__(self) -> None:
        self._topics: dict[str, Topic[Any]] = {}
        self._queues: dict[str, BoundedQueue[Any]] = {}

    def topic(self, name: str, msg_type: type[T]) -> Topic[T]:
        existing = self._topics.get(name)
        if existing is not None:
            if existing.msg_type is not msg_type:
                raise TypeError(f"topic {name!r} is {existing.msg_type}, asked as {msg_type}")
            return existing
        t: Topic[T] = Topic(name, msg_type)
        self._topics[name] = t
        return t

    def find(self, name: str) -> Topic[Any] | None:
        """The topic of that name if something created it, else None (introspection, recording)."""
        return self._topics.get(name)

    def queue(self, name: str, maxsize: int = 8) -> BoundedQueue[Any]:
        if name not in self._queues:
            self._queues[name] = BoundedQueue(name, maxsize)
        return self._queues[name]

    def stats(self) -> list[TopicStats]:
        return [t.stats for t in self._topics.values()] + [q.stats for q in self._queues.values()]


def _has_loop() -> bool:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True
