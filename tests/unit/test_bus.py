"""Bus: latest-value topics with counted misses, bounded queues that drop the oldest, typed topics."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import pytest

from flightd.bus import BoundedQueue, Bus, Subscription, Topic


@dataclass(frozen=True, slots=True)
class Sample:
    t_s: float
    value: int


@dataclass(frozen=True, slots=True)
class Other:
    t_s: float


async def _settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


class TestTopic:
    def test_latest_is_none_until_published_then_the_newest(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        assert topic.latest() is None
        for i in range(3):
            topic.publish(Sample(t_s=float(i), value=i))
        assert topic.latest() == Sample(2.0, 2)
        assert topic.seq == 3

    def test_stats_count_publishes_and_stamp_the_last(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        assert math.isnan(topic.stats.last_t_s)
        topic.publish(Sample(t_s=1.5, value=0))
        assert (topic.stats.published, topic.stats.last_t_s) == (1, 1.5)
        # An explicit stamp wins over the message's own t_s.
        topic.publish(Sample(t_s=1.5, value=0), t_s=9.0)
        assert (topic.stats.published, topic.stats.last_t_s) == (2, 9.0)

    def test_untimed_message_leaves_last_t_s_alone(self) -> None:
        topic: Topic[str] = Topic("text")
        topic.publish("hello")
        assert topic.stats.published == 1
        assert math.isnan(topic.stats.last_t_s)

    def test_publish_of_the_wrong_type_is_refused_and_not_stored(self) -> None:
        topic: Topic[Sample] = Topic("odometry", Sample)
        with pytest.raises(TypeError, match=r"topic 'odometry' carries Sample, got Other"):
            topic.publish(Other(0.0))  # type: ignore[arg-type]
        assert topic.latest() is None
        assert topic.stats.published == 0

    def test_topic_made_outside_a_loop_works_inside_one(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)  # no running loop here
        sub = topic.subscribe()

        async def main() -> Sample:
            async with asyncio.timeout(1.0):
                reader = asyncio.create_task(sub.next())
                await _settle()
                topic.publish(Sample(0.0, 7))
                return await reader

        assert asyncio.run(main()) == Sample(0.0, 7)


class TestSubscription:
    async def test_next_waits_for_a_new_value(self) -> None:
        # Given a topic that already holds a value when the reader subscribes
        topic: Topic[Sample] = Topic("s", Sample)
        topic.publish(Sample(0.0, 0))
        sub = topic.subscribe()
        reader = asyncio.create_task(sub.next())
        await _settle()
        # Then the reader waits for a value published after it subscribed
        assert not reader.done()
        topic.publish(Sample(1.0, 1))
        async with asyncio.timeout(1.0):
            assert await reader == Sample(1.0, 1)
        assert sub.missed == 0

    async def test_next_counts_values_it_never_saw(self) -> None:
        # Given a slow reader and three publishes between its reads
        topic: Topic[Sample] = Topic("s", Sample)
        sub = topic.subscribe()
        for i in range(3):
            topic.publish(Sample(float(i), i))
        # When it reads, it gets the newest, and the two it never saw are counted
        async with asyncio.timeout(1.0):
            assert await sub.next() == Sample(2.0, 2)
        assert sub.missed == 2
        assert topic.stats.dropped == 2

    async def test_every_waiting_reader_wakes_on_one_publish(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        subs = [topic.subscribe() for _ in range(3)]
        readers = [asyncio.create_task(s.next()) for s in subs]
        await _settle()
        topic.publish(Sample(0.0, 42))
        async with asyncio.timeout(1.0):
            got = await asyncio.gather(*readers)
        assert got == [Sample(0.0, 42)] * 3
        assert all(s.missed == 0 for s in subs)

    async def test_misses_are_per_reader(self) -> None:
        # Given a fast reader that sees every value and a slow one that reads once at the end
        topic: Topic[Sample] = Topic("s", Sample)
        fast, slow = topic.subscribe(), topic.subscribe()
        for i in range(5):
            topic.publish(Sample(float(i), i))
            async with asyncio.timeout(1.0):
                assert (await fast.next()).value == i
        async with asyncio.timeout(1.0):
            assert (await slow.next()).value == 4
        assert (fast.missed, slow.missed) == (0, 4)
        assert topic.stats.dropped == 4

    def test_poll_never_blocks_and_returns_each_new_value_once(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        sub = topic.subscribe()
        assert sub.poll() is None
        topic.publish(Sample(0.0, 1))
        assert sub.poll() == Sample(0.0, 1)
        assert sub.poll() is None

    def test_poll_counts_values_it_skipped(self) -> None:
        # Given three publishes between two polls
        topic: Topic[Sample] = Topic("s", Sample)
        sub = topic.subscribe()
        for i in range(3):
            topic.publish(Sample(float(i), i))
        # Then poll returns the newest and counts the two replaced ones, as next() does
        assert sub.poll() == Sample(2.0, 2)
        assert sub.missed == 2
        assert topic.stats.dropped == 2

    async def test_poll_and_next_share_one_cursor(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        sub = topic.subscribe()
        topic.publish(Sample(0.0, 0))
        assert sub.poll() == Sample(0.0, 0)
        topic.publish(Sample(1.0, 1))
        async with asyncio.timeout(1.0):
            assert await sub.next() == Sample(1.0, 1)
        assert sub.poll() is None
        assert sub.missed == 0

    def test_subscribe_returns_a_fresh_cursor(self) -> None:
        topic: Topic[Sample] = Topic("s", Sample)
        a, b = topic.subscribe(), topic.subscribe()
        assert isinstance(a, Subscription) and a is not b


class TestBoundedQueue:
    def test_fifo_under_capacity(self) -> None:
        q: BoundedQueue[int] = BoundedQueue("cmd", maxsize=3)
        for i in range(3):
            q.put(i)
        assert [q.get_nowait() for _ in range(4)] == [0, 1, 2, None]
        assert q.stats.dropped == 0

    def test_full_queue_drops_the_oldest_and_counts(self) -> None:
        # Given a queue of 3 that receives 5 commands before anyone reads
        q: BoundedQueue[Sample] = BoundedQueue("cmd", maxsize=3)
        for i in range(5):
            q.put(Sample(float(i), i))
        # Then the two oldest are gone, counted, and the newest three come out in order
        assert [q.get_nowait() for _ in range(3)] == [Sample(float(i), i) for i in (2, 3, 4)]
        assert q.get_nowait() is None
        assert (q.stats.published, q.stats.dropped, q.stats.last_t_s) == (5, 2, 4.0)

    async def test_get_waits_for_a_put(self) -> None:
        q: BoundedQueue[str] = BoundedQueue("cmd")
        getter = asyncio.create_task(q.get())
        await _settle()
        assert not getter.done()
        q.put("arm")
        async with asyncio.timeout(1.0):
            assert await getter == "arm"


class TestBus:
    def test_topic_is_created_once_per_name(self) -> None:
        bus = Bus()
        t = bus.topic("odometry", Sample)
        assert bus.topic("odometry", Sample) is t

    def test_same_name_with_another_type_is_refused(self) -> None:
        bus = Bus()
        bus.topic("odometry", Sample)
        with pytest.raises(TypeError, match=r"topic 'odometry' is .*Sample.*, asked as .*Other"):
            bus.topic("odometry", Other)

    def test_bus_topics_check_the_type_on_publish(self) -> None:
        bus = Bus()
        t = bus.topic("odometry", Sample)
        with pytest.raises(TypeError, match="carries Sample"):
            t.publish(Other(0.0))  # type: ignore[arg-type]

    def test_queue_is_created_once_per_name(self) -> None:
        bus = Bus()
        assert bus.queue("cmd", maxsize=4) is bus.queue("cmd")

    def test_stats_list_every_topic_and_queue(self) -> None:
        bus = Bus()
        bus.topic("a", Sample).publish(Sample(1.0, 1))
        bus.topic("b", Other)
        bus.queue("cmd").put("x")
        stats = {s.name: s for s in bus.stats()}
        assert set(stats) == {"a", "b", "cmd"}
        assert (stats["a"].published, stats["b"].published, stats["cmd"].published) == (1, 0, 1)


class FakeMonotonic:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class TestTopStatistics:
    def test_rate_over_the_last_second_and_age_of_the_last_message(self) -> None:
        clock = FakeMonotonic()
        bus = Bus(now=clock)
        topic = bus.topic("odometry", Sample)
        # Given 200 Hz for two seconds
        for i in range(400):
            topic.publish(Sample(t_s=i / 200, value=i))
            clock.t += 0.005
        (row,) = bus.top()
        # Then the rate is 200 Hz, the newest message is one period old, everything counted
        assert row["rate_hz"] == pytest.approx(200.0, abs=2.0)
        assert row["age_s"] == pytest.approx(0.005)
        assert row["published"] == 400 and row["dropped"] == 0
        assert row["last_t_s"] == pytest.approx(399 / 200)

    def test_a_silent_topic_decays_to_zero_and_ages(self) -> None:
        clock = FakeMonotonic()
        bus = Bus(now=clock)
        topic = bus.topic("camera", Sample)
        for i in range(30):
            topic.publish(Sample(t_s=i / 30, value=i))
            clock.t += 1 / 30
        assert bus.top()[0]["rate_hz"] == pytest.approx(30.0, abs=1.5)
        clock.t += 0.5
        assert 0.0 < bus.top()[0]["rate_hz"] < 30.0
        clock.t += 2.0
        row = bus.top()[0]
        assert row["rate_hz"] == 0.0 and row["age_s"] == pytest.approx(2.5 + 1 / 30, abs=1e-3)

    def test_rates_of_changing_frequency_follow_within_a_window(self) -> None:
        clock = FakeMonotonic(0.0)
        stats = Topic("x", Sample, now=clock).stats
        for _ in range(100):  # 100 Hz
            stats.on_publish(clock.t)
            clock.t += 0.01
        for _ in range(200):  # then 10 Hz for 20 s
            stats.on_publish(clock.t)
            clock.t += 0.1
        assert stats.rate_hz(clock.t) == pytest.approx(10.0, abs=1.0)

    def test_queues_and_never_published_topics_are_listed(self) -> None:
        clock = FakeMonotonic()
        bus = Bus(now=clock)
        bus.topic("quiet", Sample)
        q = bus.queue("operator_commands", maxsize=1)
        q.put(Sample(1.0, 1))
        q.put(Sample(2.0, 2))
        rows = {r["name"]: r for r in bus.top()}
        assert rows["quiet"]["published"] == 0 and rows["quiet"]["age_s"] is None
        assert rows["quiet"]["rate_hz"] == 0.0
        assert rows["operator_commands"]["dropped"] == 1 and rows["operator_commands"]["published"] == 2
