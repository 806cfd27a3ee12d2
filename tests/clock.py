"""A clock that tests move by hand, for code that takes one (``clock=``): time passes only
when the test says so, so nothing depends on how fast the machine is."""

from __future__ import annotations

import threading


class ManualClock:
    """Monotonic seconds, from ``start``, advanced only by ``advance``; thread-safe."""

    def __init__(self, start: float = 1000.0) -> None:
        self._now = start
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += seconds
