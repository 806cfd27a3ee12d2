"""Keyframes on their way to the trainer: picked at a fixed rate, kept until acknowledged.

``KeyframeDecimator`` picks scans at ``keyframe_hz`` in sensor time. ``Outbox`` keeps
each keyframe until the trainer acknowledges it (which it does only once the keyframe is
on its disk) and resends it after a timeout that doubles with each resend up to a limit,
so that a trainer away for long is not sent the whole outbox every few seconds; a trainer
that appears (``resend_now``) gets every waiting keyframe at once. The trainer dedupes by
``(robot, boot, seq)``, so resending is always safe. The outbox is bounded: when the
trainer is away for long, the oldest unacknowledged keyframes make room (counted).

``OutboxStore`` keeps the outbox on disk, so that a restarted edge sends what its earlier
boots had not got acknowledged, under their own boot and seq (the trainer may hold some
already and drops those as resends). A keyframe is written there before it is first sent
and deleted once acknowledged or pushed out; the uplink thread does both, so the source
thread never waits on the disk. The store holds at most the outbox's capacity. A disk that
fails (full, failing) leaves the outbox in memory only (counted) and is tried again after a
backoff (0.5 s, doubling to 30 s), not for every keyframe on every turn of the uplink.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from common.atomicfile import replace_file
from common.backoff import doubling_wait
from common.wire.messages import Keyframe, MessageError, RigCache

FrameId = tuple[str, int]  # (boot, seq)
STORE_RETRY_BASE_S = 0.5
STORE_RETRY_MAX_S = 30.0
_STORED = re.compile(r"([0-9]{12})\.rtkf")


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


class StoredKeyframe(NamedTuple):
    """A keyframe an earlier boot left in the outbox."""

    order: int  # its place in the outbox: older ones first
    boot: str
    seq: int
    payload: bytes


class OutboxStore:
    """The outbox on disk: one file per keyframe, ``DIR/NNNNNNNNNNNN.rtkf`` (its place in
    the outbox) holding its wire bytes, each written whole (``replace_file``)."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    def load(self, robot: str) -> tuple[list[StoredKeyframe], list[str]]:
        """The keyframes of ``robot`` waiting here, oldest first, and what was not one
        (each such file removed: it could never be acknowledged)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        found, problems = [], []
        for path in sorted(self.directory.iterdir()):
            match = _STORED.fullmatch(path.name)
            if match is None:
                path.unlink()  # a write a crash cut short (replace_file's temporary), or junk
                continue
            try:
                payload = path.read_bytes()
                keyframe = Keyframe.decode(payload, rigs=RigCache())
            except (OSError, MessageError) as err:
                problems.append(f"{path}: {err}")
                path.unlink(missing_ok=True)
                continue
            if keyframe.robot != robot:
                problems.append(f"{path}: a keyframe of {keyframe.robot}, not of {robot}")
                path.unlink()
                continue
            found.append(StoredKeyframe(int(match.group(1)), keyframe.boot, keyframe.seq, payload))
        return found, problems

    def write(self, order: int, payload: bytes) -> None:
        replace_file(self._path(order), payload)

    def remove(self, order: int) -> None:
        self._path(order).unlink(missing_ok=True)

    def _path(self, order: int) -> Path:
        return self.directory / f"{order:012d}.rtkf"


@dataclass
class _Entry:
    payload: bytes
    order: int  # in the store, across restarts
    stored: bool = False
    sent_at: float | None = None  # monotonic s of the last send; None: due now
    sends: int = 0
    unanswered: int = 0  # sends since it was last made due at once: its backoff


@dataclass(frozen=True)
class Outgoing:
    boot: str
    seq: int
    payload: bytes
    resend: bool


class Outbox:
    """Thread-safe: producers ``add``, the ack subscriber ``ack``s, one sender ``persist``s
    and ``take_due``s. With a ``store``, ``stored`` are the keyframes it held at start."""

    def __init__(
        self,
        capacity: int,
        ack_timeout_s: float,
        *,
        resend_max_s: float | None = None,
        store: OutboxStore | None = None,
        stored: Iterable[StoredKeyframe] = (),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        self._timeout = ack_timeout_s
        self._resend_max = (
            ack_timeout_s if resend_max_s is None else max(resend_max_s, ack_timeout_s)
        )
        self._store = store
        self._clock = clock
        self._cond = threading.Condition()
        self._entries: OrderedDict[FrameId, _Entry] = OrderedDict()  # oldest first
        self._unstore: list[int] = []  # stored entries acked or pushed out: files to delete
        self._store_failures = 0  # failed persists in a row (the sender's only)
        self._store_retry_at = -math.inf
        self.dropped = 0
        self.acked = 0
        for kept in sorted(stored):
            self._entries[(kept.boot, kept.seq)] = _Entry(kept.payload, kept.order, stored=True)
            self._make_room(self._capacity)
        self._next_order = max((e.order for e in self._entries.values()), default=-1) + 1

    def __len__(self) -> int:
        with self._cond:
            return len(self._entries)

    def add(self, boot: str, seq: int, payload: bytes) -> FrameId | None:
        """Queue a keyframe to send; the one it pushed out when full, else None."""
        with self._cond:
            evicted = self._make_room(self._capacity - 1)
            self._entries[(boot, seq)] = _Entry(payload, self._next_order)
            self._next_order += 1
            self._cond.notify()
            return evicted

    def ack(self, boot: str, seqs: Iterable[int]) -> int:
        """Forget acknowledged keyframes; how many were still waiting (repeats are normal)."""
        with self._cond:
            found = 0
            for seq in seqs:
                entry = self._entries.pop((boot, seq), None)
                if entry is not None:
                    found += 1
                    self._forget(entry)
            self.acked += found
            return found

    def holds_boot(self, boot: str) -> bool:
        """Whether keyframes of ``boot`` wait here (an earlier boot's, after a restart)."""
        with self._cond:
            return any(b == boot for b, _ in self._entries)

    def persist(self, *, now_or_never: bool = False) -> list[str]:
        """Write the new keyframes to the store and delete those acknowledged or pushed out;
        what failed. A keyframe that failed stays in memory; the writes stop at the first
        failure and wait out a backoff (``now_or_never``: try anyway, the edge is stopping)."""
        store = self._store
        if store is None:
            return []
        writing = now_or_never or self._clock() >= self._store_retry_at
        with self._cond:
            items = self._entries.items() if writing else ()
            new = [(k, e.order, e.payload) for k, e in items if not e.stored]
            unstore, self._unstore = self._unstore, []
        problems = []
        for order in unstore:
            try:
                store.remove(order)
            except OSError as err:
                problems.append(f"removing keyframe file {order}: {err}")
        written = []
        for key, order, payload in new:
            try:
                store.write(order, payload)
            except OSError as err:
                retry_s = self._back_off_store()
                problems.append(f"keyframe {key[0]}/{key[1]}: {err}; next try in {retry_s:g} s")
                break
            written.append((key, order))
        if written and len(written) == len(new):
            self._store_failures = 0
        with self._cond:
            for key, order in written:
                entry = self._entries.get(key)
                if entry is not None and entry.order == order:
                    entry.stored = True
                else:
                    self._unstore.append(order)  # acked or pushed out while it was written
        return problems

    def _back_off_store(self) -> float:
        self._store_failures += 1
        retry_s = doubling_wait(STORE_RETRY_BASE_S, self._store_failures, STORE_RETRY_MAX_S)
        self._store_retry_at = self._clock() + retry_s
        return retry_s

    def take_due(self) -> list[Outgoing]:
        """Keyframes to send now (new ones, and unacknowledged ones past the timeout)."""
        now = self._clock()
        with self._cond:
            due: list[Outgoing] = []
            for (boot, seq), entry in self._entries.items():
                if entry.sent_at is None or now - entry.sent_at >= self._wait_s(entry):
                    due.append(Outgoing(boot, seq, entry.payload, resend=entry.sends > 0))
                    entry.sent_at, entry.sends = now, entry.sends + 1
                    entry.unanswered += 1
            return due

    def resend_now(self) -> None:
        """Make every waiting keyframe due, its backoff restarted (a trainer appeared)."""
        with self._cond:
            for entry in self._entries.values():
                entry.sent_at, entry.unanswered = None, 0
            self._cond.notify()

    def _wait_s(self, entry: _Entry) -> float:
        """How long after its last send ``entry`` is resent: the timeout, doubled per send."""
        return doubling_wait(self._timeout, max(entry.unanswered, 1), self._resend_max)

    def wait(self, timeout: float) -> None:
        """Sleep until a keyframe is added, the oldest resend is due, or ``timeout`` s."""
        with self._cond:
            self._cond.wait(min(timeout, self._next_due_in()))

    def _make_room(self, size: int) -> FrameId | None:
        """Push out the oldest keyframes until at most ``size`` wait; the last pushed out."""
        evicted = None
        while len(self._entries) > size:
            evicted, entry = self._entries.popitem(last=False)
            self._forget(entry)
            self.dropped += 1
        return evicted

    def _forget(self, entry: _Entry) -> None:
        if entry.stored:
            self._unstore.append(entry.order)

    def _next_due_in(self) -> float:
        now = self._clock()
        waits = [
            0.0 if e.sent_at is None else e.sent_at + self._wait_s(e) - now
            for e in self._entries.values()
        ]
        return max(0.0, min(waits, default=self._timeout))
