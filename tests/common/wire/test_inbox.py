"""Hand-offs out of callbacks: newest-only slots, bounded queues, counted drops."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from common.wire.inbox import BoundedQueue, DropCounter, LatestSlot


def test_latest_slot_keeps_the_newest_and_counts_overwrites() -> None:
    slot: LatestSlot[int] = LatestSlot()
    assert slot.take(timeout=0.0) is None
    for i in range(5):
        slot.put(i)
    assert slot.take(timeout=0.0) == 4
    assert slot.overwritten == 4
    assert slot.take(timeout=0.01) is None
    slot.put(7)
    assert slot.take() == 7
    assert slot.overwritten == 4


def test_latest_slot_wakes_a_waiting_taker() -> None:
    slot: LatestSlot[str] = LatestSlot()
    threading.Timer(0.05, slot.put, args=("scan",)).start()
    start = time.monotonic()
    assert slot.take(timeout=5.0) == "scan"
    assert time.monotonic() - start < 2.0


def test_bounded_queue_is_fifo_and_drops_the_oldest() -> None:
    queue: BoundedQueue[int] = BoundedQueue(3)
    assert [queue.put(i) for i in range(5)] == [True, True, True, False, False]
    assert queue.dropped == 2 and len(queue) == 3
    assert queue.get(timeout=0.0) == 2
    assert queue.drain() == [3, 4]
    assert queue.get(timeout=0.01) is None
    with pytest.raises(ValueError):
        BoundedQueue(0)


def test_bounded_queue_under_concurrent_producers() -> None:
    queue: BoundedQueue[int] = BoundedQueue(1000)
    threads = [
        threading.Thread(target=lambda k=k: [queue.put(k * 1000 + i) for i in range(500)])
        for k in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    items = queue.drain()
    assert len(items) == 1000 and queue.dropped == 1000
    assert len(set(items)) == 1000


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_drop_counter_counts_by_reason_and_rate_limits_its_log(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = Clock()
    drops = DropCounter("edge.scan", clock=clock)
    with caplog.at_level(logging.WARNING, logger="common.wire.inbox"):
        for _ in range(50):
            drops.drop("garbage", "MessageError: bad magic")
        drops.drop("stale")
        clock.now += 10.0
        drops.drop("garbage")
    assert drops.counts() == {"garbage": 51, "stale": 1}
    assert drops.total() == 52
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [
        "edge.scan: dropped (garbage), 1 so far: MessageError: bad magic",
        "edge.scan: dropped (stale), 1 so far",
        "edge.scan: dropped (garbage), 51 so far",
    ]
