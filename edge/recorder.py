"""The agent's MCAP run log, written on its own thread.

Writing a segment means encoding JSON views and, every flush interval, an fsync that can
take tens of milliseconds on a busy disk: neither the sensor thread nor the scan loop may
wait for that. They enqueue what to log; the recorder writes it in order. If the disk falls
so far behind that the queue fills, the oldest entries are dropped and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.data.retention import RetentionConfig, prune_segments
from common.data.runlog import RunLog
from common.data.sensors import Rig
from common.shutdown import Workers
from common.wire.inbox import BoundedQueue, DropCounter
from edge.sources.base import SourceFrame

_log = logging.getLogger("rangeteach.edge.recorder")

QUEUE_SIZE = 2048
POLL_S = 0.1
PRUNE_INTERVAL_S = 60.0  # old segments go at most this late


@dataclass(frozen=True)
class _Detections:
    stamp_ns: int
    xy: np.ndarray  # (D, 2) float32
    scores: np.ndarray  # (D,) float32
    model_version: int | None


@dataclass(frozen=True)
class _Tracks:
    stamp_ns: int
    ids: np.ndarray  # (T,) int64
    xy: np.ndarray  # (T, 2) float32, scan frame
    velocity: np.ndarray  # (T, 2) float32
    labels: tuple[str, ...]  # (T,)


@dataclass(frozen=True)
class _Event:
    stamp_ns: int
    kind: str
    payload: Mapping[str, Any]


_Entry = SourceFrame | _Detections | _Tracks | _Event


class Recorder:
    """Queues log entries from any thread; one thread writes them to a ``RunLog``."""

    def __init__(
        self,
        log: RunLog,
        drops: DropCounter,
        workers: Workers,
        retention: RetentionConfig | None = None,
    ) -> None:
        self._log = log
        self._retention = retention
        self._drops = drops
        self._queue: BoundedQueue[_Entry] = BoundedQueue(QUEUE_SIZE)
        self._stop = threading.Event()
        self._rig: Rig | None = log.rig
        self._thread = workers.thread(self._write_loop, "edge-recorder")
        self._thread.start()

    @property
    def segments(self) -> list[Path]:
        """Finished MCAP segments, oldest first (all of them once closed)."""
        return self._log.segments

    def frame(self, item: SourceFrame) -> None:
        self._enqueue(item)

    def detections(
        self, stamp_ns: int, xy: np.ndarray, scores: np.ndarray, model_version: int | None
    ) -> None:
        self._enqueue(_Detections(stamp_ns, xy, scores, model_version))

    def tracks(
        self,
        stamp_ns: int,
        ids: np.ndarray,
        xy: np.ndarray,
        velocity: np.ndarray,
        labels: tuple[str, ...],
    ) -> None:
        self._enqueue(_Tracks(stamp_ns, ids, xy, velocity, labels))

    def event(self, stamp_ns: int, kind: str, payload: Mapping[str, Any]) -> None:
        self._enqueue(_Event(stamp_ns, kind, payload))

    def close(self) -> None:
        """Write what is queued, then finish the open segment."""
        self._stop.set()
        self._thread.join()
        self._log.close()

    def _enqueue(self, entry: _Entry) -> None:
        if not self._queue.put(entry):
            self._drops.drop("log_queue_full", "the disk cannot keep up")

    def _write_loop(self) -> None:
        next_prune = time.monotonic()
        while not self._stop.is_set():
            entry = self._queue.get(timeout=POLL_S)
            if entry is not None:
                self._write(entry)
            if self._retention is not None and time.monotonic() >= next_prune:
                next_prune = time.monotonic() + PRUNE_INTERVAL_S
                self._prune(self._retention)
        for entry in self._queue.drain():
            self._write(entry)

    def _prune(self, retention: RetentionConfig) -> None:
        """Old segments of this and earlier runs go, never the one being written."""
        prune_segments(self._log.directory, self._log.current_path, retention, "edge logs")

    def _write(self, entry: _Entry) -> None:
        try:
            match entry:
                case SourceFrame(frame, rig):
                    if rig is not self._rig:
                        self._rig = rig
                        self._log.set_rig(rig)
                    self._log.write_frame(frame)
                case _Detections(stamp_ns, xy, scores, version):
                    self._log.write_detections(stamp_ns, xy, scores, version)
                case _Tracks(stamp_ns, ids, xy, velocity, labels):
                    self._log.write_tracks(stamp_ns, ids, xy, velocity, labels)
                case _Event(stamp_ns, kind, payload):
                    self._log.write_event(stamp_ns, kind, payload)
        except (OSError, ValueError) as err:  # a full disk must not stop the robot
            self._drops.drop("log_write_failed", str(err))
