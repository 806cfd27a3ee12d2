"""Sensor time for live sources: pacing by the wall clock and one increasing timeline.

``Pacer`` releases frames when their stamps say they happen, scaled by a speed factor
(2.0 plays twice as fast). ``Timeline`` chains segments (simulated sequences, replayed
files, loop passes) whose stamps restart into one increasing sensor clock, as a robot's
clock would be, so that decimation and logs downstream never see time run backwards.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

from common.data.frame import Frame

_log = logging.getLogger("rangeteach.edge.source")

NS = 1_000_000_000
# A consumer that stopped reading for longer than this gets the clock re-anchored instead
# of a burst of stale frames: a live sensor does not replay what nobody read.
MAX_LAG_S = 1.0


class Pacer:
    """Wall-clock release times of stamped frames: ``t0 + (stamp - stamp0) / speed``."""

    def __init__(self, speed: float, stop: threading.Event) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self._speed = speed
        self._stop = stop
        self._anchor: tuple[float, int] | None = None  # (wall s, stamp ns)

    def wait(self, stamp_ns: int, timeout: float | None) -> bool:
        """Sleep until ``stamp_ns`` is due: True once due, False on timeout or stop."""
        now = time.monotonic()
        if self._anchor is None:
            self._anchor = (now, stamp_ns)
        delay = self._due(stamp_ns) - now
        if delay < -MAX_LAG_S:
            _log.warning("source fell %.1f s behind its sensor clock: re-anchored", -delay)
            self._anchor = (now, stamp_ns)
            delay = 0.0
        if delay <= 0.0:
            return not self._stop.is_set()
        if timeout is not None and delay > timeout:
            self._stop.wait(timeout)
            return False
        return not self._stop.wait(delay)

    def _due(self, stamp_ns: int) -> float:
        assert self._anchor is not None
        wall0, stamp0 = self._anchor
        return wall0 + (stamp_ns - stamp0) / NS / self._speed


class Timeline:
    """Shifts each new segment so that it starts after everything already given out."""

    def __init__(self) -> None:
        self._last_ns: int | None = None
        self._offset_ns = 0

    def start_segment(self, first_stamp_ns: int, gap_ns: int) -> None:
        """The next frames begin a segment whose first stamp is ``first_stamp_ns``.

        A segment already later than the last frame keeps its stamps (consecutive files of
        one recording replay unchanged); an earlier one starts ``gap_ns`` after it.
        """
        if self._last_ns is None or first_stamp_ns > self._last_ns:
            self._offset_ns = 0
        else:
            self._offset_ns = self._last_ns + gap_ns - first_stamp_ns

    def place(self, frame: Frame) -> Frame:
        """``frame`` on the chained timeline."""
        placed = shift_frame(frame, self._offset_ns)
        self._last_ns = placed.scan.stamp_ns
        return placed


def shift_frame(frame: Frame, offset_ns: int) -> Frame:
    """The same frame with every stamp moved by ``offset_ns``."""
    if offset_ns == 0:
        return frame
    return Frame(
        scan=replace(frame.scan, stamp_ns=frame.scan.stamp_ns + offset_ns),
        boxes=tuple(replace(b, stamp_ns=b.stamp_ns + offset_ns) for b in frame.boxes),
        odometry=(
            None
            if frame.odometry is None
            else replace(frame.odometry, stamp_ns=frame.odometry.stamp_ns + offset_ns)
        ),
        truth=(
            None
            if frame.truth is None
            else replace(frame.truth, stamp_ns=frame.truth.stamp_ns + offset_ns)
        ),
    )
