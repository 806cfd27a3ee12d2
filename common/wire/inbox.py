"""Hand-offs out of Zenoh callbacks, which must never block, and drop accounting.

A Zenoh callback runs on the session's thread: a slow one stalls every subscriber of the
session. Callbacks only put into these (no decoding, no Zenoh calls); workers take.
``LatestSlot`` is for sensor streams (only the newest item matters), ``BoundedQueue`` for
work that must be done in order while it fits, ``DropCounter`` for what was thrown away,
``RateLimit`` for how much one sender may hand in.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

_log = logging.getLogger(__name__)
T = TypeVar("T")

LOG_INTERVAL_S = 10.0


class LatestSlot(Generic[T]):
    """Holds the newest item only; an item replaced before it was taken counts as overwritten."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._full = False
        self._overwritten = 0

    @property
    def overwritten(self) -> int:
        with self._cond:
            return self._overwritten

    def put(self, item: T) -> None:
        with self._cond:
            if self._full:
                self._overwritten += 1
            self._item, self._full = item, True
            self._cond.notify()

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item (emptying the slot), or None after ``timeout`` seconds."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._full, timeout):
                return None
            item, self._item, self._full = self._item, None, False
            return item


class BoundedQueue(Generic[T]):
    """FIFO of at most ``maxlen`` items; when full, the oldest is dropped and counted."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self._cond = threading.Condition()
        self._items: deque[T] = deque()
        self._maxlen = maxlen
        self._dropped = 0

    @property
    def dropped(self) -> int:
        with self._cond:
            return self._dropped

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item: T) -> bool:
        """Append ``item``; False when that dropped the oldest."""
        with self._cond:
            dropped = len(self._items) >= self._maxlen
            if dropped:
                self._items.popleft()
                self._dropped += 1
            self._items.append(item)
            self._cond.notify()
            return not dropped

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, or None after ``timeout`` seconds."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items), timeout):
                return None
            return self._items.popleft()

    def drain(self) -> list[T]:
        """Every queued item, oldest first, without waiting."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items


class DropCounter:
    """Counts drops by reason; logs the first of each reason, then at most every 10 s."""

    def __init__(
        self,
        name: str,
        *,
        log_interval_s: float = LOG_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
        logger: logging.Logger = _log,
    ) -> None:
        self.name = name
        self._interval = log_interval_s
        self._clock = clock
        self._logger = logger
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._logged_at: dict[str, float] = {}

    def drop(self, reason: str, detail: str = "") -> int:
        """Count one drop for ``reason`` (a short fixed label); the running count for it."""
        now = self._clock()
        with self._lock:
            count = self._counts.get(reason, 0) + 1
            self._counts[reason] = count
            last = self._logged_at.get(reason)
            due = last is None or now - last >= self._interval
            if due:
                self._logged_at[reason] = now
        if due:
            suffix = f": {detail}" if detail else ""
            self._logger.warning("%s: dropped (%s), %d so far%s", self.name, reason, count, suffix)
        return count

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class RateLimit:
    """A token bucket per sender: ``rate`` items per second on average, ``burst`` at once
    (an edge resending its outbox after an outage sends that many together). Not thread-safe:
    one worker asks."""

    def __init__(
        self, rate: float, burst: int, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._rate = rate
        self._burst = float(burst)
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # sender -> (tokens, at)

    def allow(self, sender: str) -> bool:
        """Whether ``sender`` may have one more item now (it is counted if so)."""
        now = self._clock()
        tokens, at = self._buckets.get(sender, (self._burst, now))
        tokens = min(self._burst, tokens + (now - at) * self._rate)
        allowed = tokens >= 1.0
        self._buckets[sender] = (tokens - 1.0 if allowed else tokens, now)
        return allowed
