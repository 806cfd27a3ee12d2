"""Keyframes on their way to the trainer: picked at a fixed rate, kept until acknowledged.

``KeyframeDecimator`` picks scans at ``keyframe_hz`` in sensor time. ``Outbox`` keeps
each keyframe until the trainer acknowledges it (which it does only once the keyframe is
on its disk) and resends it after a timeout; the trainer dedupes by ``(robot, boot,
seq)``, so resending is always safe. The outbox is bounded: when the trainer is away for
long, the oldest unacknowledged keyframes make room (counted).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass


class KeyframeDecimator:
    """Picks scans at ``hz`` on average in sensor time, whatever the LiDAR rate.

    Due times advance by one period from the previous due time rather than from the
    picked scan, so a 15 Hz LiDAR gives 2.0 keyframes/s at 2 Hz, not 1.875; after a gap
    (a stall, a new replay segment) the schedule restarts at the next scan.
    """

    def __init__(self, hz: float) -> None:
        if not hz > 0:
            raise ValueError(f"hz must be > 0, got {hz}")
        self._period_ns = round(1e9 / hz)
        self._next_ns: int | None = None

    def due(self, stamp_ns: int) -> bool:
        """Whether the scan at ``stamp_ns`` becomes a keyframe (call once per scan, in order)."""
        scheduled = self._next_ns
        if scheduled is not None and stamp_ns < scheduled:
            return False
        behind = scheduled is None or stamp_ns - scheduled >= self._period_ns
        start = stamp_ns if scheduled is None or behind else scheduled
        self._next_ns = start + self._period_ns
        return True


@dataclass
class _Entry:
    payload: bytes
    sent_at: float | None = None  # monotonic s of the last send; None: never sent
    sends: int = 0


@dataclass(frozen=True)
class Outgoing:
    seq: int
    payload: bytes
    resend: bool


class Outbox:
    """Thread-safe: producers ``add``, the ack subscriber ``ack``s, one sender ``take_due``s."""

    def __init__(
        self,
        capacity: int,
        ack_timeout_s: float,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        self._timeout = ack_timeout_s
        self._clock = clock
        self._cond = threading.Condition()
        self._entries: OrderedDict[int, _Entry] = OrderedDict()  # by seq, oldest first
        self.dropped = 0
        self.acked = 0

    def __len__(self) -> int:
        with self._cond:
            return len(self._entries)

    def add(self, seq: int, payload: bytes) -> int | None:
        """Queue a keyframe to send; the seq it pushed out when full, else None."""
        with self._cond:
            evicted = None
            if len(self._entries) >= self._capacity:
                evicted, _ = self._entries.popitem(last=False)
                self.dropped += 1
            self._entries[seq] = _Entry(payload)
            self._cond.notify()
            return evicted

    def ack(self, seqs: Iterable[int]) -> int:
        """Forget acknowledged keyframes; how many were still waiting (repeats are normal)."""
        with self._cond:
            found = sum(self._entries.pop(seq, None) is not None for seq in seqs)
            self.acked += found
            return found

    def take_due(self) -> list[Outgoing]:
        """Keyframes to send now (new ones, and unacknowledged ones past the timeout)."""
        now = self._clock()
        with self._cond:
            due: list[Outgoing] = []
            for seq, entry in self._entries.items():
                if entry.sent_at is None or now - entry.sent_at >= self._timeout:
                    due.append(Outgoing(seq, entry.payload, resend=entry.sends > 0))
                    entry.sent_at, entry.sends = now, entry.sends + 1
            return due

    def wait(self, timeout: float) -> None:
        """Sleep until a keyframe is added, the oldest resend is due, or ``timeout`` s."""
        with self._cond:
            self._cond.wait(min(timeout, self._next_due_in()))

    def _next_due_in(self) -> float:
        now = self._clock()
        waits = [
            0.0 if e.sent_at is None else e.sent_at + self._timeout - now
            for e in self._entries.values()
        ]
        return max(0.0, min(waits, default=self._timeout))
