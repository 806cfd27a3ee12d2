"""What the demo's operator hears: the edge's model events and the trainer's round progress.

Zenoh callbacks only record under a lock; the operator's loop reads.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from common.wire.control import unsigned_body
from common.wire.messages import MessageError, ModelEvent, RoundProgress

log = logging.getLogger("rangeteach.demo")


@dataclass
class Activation:
    version: int
    seen_at: float  # time.monotonic() when the edge reported it


class EdgeEvents:
    """The edge's ModelEvents as they arrive (a callback that only records)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._activations: list[Activation] = []
        self._held_back: set[int] = set()  # refused on probation or rolled back by the edge
        self.garbage = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            event = ModelEvent.decode(unsigned_body(sample.payload.to_bytes()))
        except MessageError:
            self.garbage += 1
            return
        if event.kind in ("activated", "started") and event.version is not None:
            with self._lock:
                self._activations.append(Activation(event.version, time.monotonic()))
        if event.kind in ("probation_refused", "rolled_back_collapse") and event.version:
            with self._lock:
                self._held_back.add(event.version)
        if event.kind in ("refused", "fetch_failed", "probation_refused", "rolled_back_collapse"):
            log.warning(
                "edge %s %s version %s: %s", event.robot, event.kind, event.version, event.reason
            )
        elif event.kind in ("probation_started", "probation_passed"):
            log.info(
                "edge %s %s version %s: %s", event.robot, event.kind, event.version, event.reason
            )

    def running(self) -> int | None:
        with self._lock:
            return self._activations[-1].version if self._activations else None

    def held_back(self, version: int) -> bool:
        """Whether the edge refused ``version`` on probation or rolled it back: it keeps
        running the previous one until an operator chooses that version."""
        with self._lock:
            return version in self._held_back

    def activated_since(self, version: int, since: float) -> float | None:
        """Seconds from ``since`` to the edge activating ``version`` (None: not yet)."""
        with self._lock:
            for a in self._activations:
                if a.version == version and a.seen_at >= since:
                    return a.seen_at - since
        return None


@dataclass
class RoundRecord:
    """One round as the operator saw it on the progress key."""

    round: int
    parent: int
    started: float  # time.monotonic() of its first message
    steps: int = 0
    ended: float | None = None
    outcome: str | None = None
    version: int | None = None
    reason: str = ""

    @property
    def seconds(self) -> float | None:
        """From its first message to its outcome; None while it runs."""
        return None if self.ended is None else self.ended - self.started

    def as_json(self) -> dict[str, object]:
        seconds = None if self.seconds is None else round(self.seconds, 1)
        return {
            "round": self.round,
            "parent": self.parent,
            "updates": self.steps,
            "outcome": self.outcome,
            "version": self.version,
            "seconds": seconds,
            "reason": self.reason,
        }


class RoundWatch:
    """The trainer's RoundProgress as it arrives: each round's record, and what of it is
    news for the console."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: RoundProgress | None = None
        self._rounds: dict[int, RoundRecord] = {}
        self._shown: tuple[int, str, int] | None = None
        self._shown_at = 0.0
        self.garbage = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            progress = RoundProgress.decode(sample.payload.to_bytes())
        except MessageError:
            self.garbage += 1
            return
        self.record(progress)

    def record(self, progress: RoundProgress) -> None:
        now = time.monotonic()
        with self._lock:
            self._latest = progress
            record = self._rounds.setdefault(
                progress.round, RoundRecord(progress.round, progress.parent, now)
            )
            if progress.phase == "training":
                record.steps = progress.steps
            if progress.finished and record.outcome is None:
                record.ended, record.outcome = now, progress.phase
                record.version, record.reason = progress.version, progress.reason

    def finished(self) -> list[RoundRecord]:
        """The rounds that ended (any outcome), in order."""
        with self._lock:
            return [r for _, r in sorted(self._rounds.items()) if r.outcome is not None]

    def describe(self) -> str:
        with self._lock:
            latest = self._latest
        return "no round started yet" if latest is None else describe_progress(latest)

    def news(self, every_s: float = 10.0) -> str | None:
        """The latest progress if its phase changed, or every ``every_s`` while training."""
        with self._lock:
            latest = self._latest
        if latest is None:
            return None
        key = (latest.round, latest.phase, latest.step)
        now = time.monotonic()
        changed = self._shown is None or key[:2] != self._shown[:2]
        if key == self._shown or not (changed or now - self._shown_at >= every_s):
            return None
        self._shown, self._shown_at = key, now
        return describe_progress(latest)


def describe_progress(p: RoundProgress) -> str:
    head = f"round {p.round} (from version {p.parent})"
    if p.phase == "training":
        return f"{head}: training, update {p.step}/{p.steps}"
    if p.phase == "validating":
        which = ("candidate", "active version")[p.step % 2]  # both, on each evidence set
        return f"{head}: validating the {which} ({p.step + 1}/{p.steps})"
    outcome = f"published version {p.version}" if p.phase == "published" else p.phase
    return f"{head}: {outcome} ({p.reason})" if p.reason else f"{head}: {outcome}"
