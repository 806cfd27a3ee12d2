"""The one small interface every sensor source implements.

A source is what the robot's drivers would be: it yields assembled frames (a scan with the
camera boxes paired to it) in stamp order, at the pace the sensors produce them, together
with the calibration (``Rig``) they were taken with. Use it as a context manager.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Generator
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from common.data.frame import Frame
from common.data.sensors import Rig
from edge.sources.timeline import Pacer


class SourceError(RuntimeError):
    """A source that cannot start (e.g. no robot heard), with what to check."""


@dataclass(frozen=True)
class SourceFrame:
    """One assembled frame and the calibration it was recorded with.

    ``uplink_problem``: why the frame must not become a keyframe (an incomplete
    calibration); it is still detected on.
    """

    frame: Frame
    rig: Rig
    uplink_problem: str | None = None


class Source(ABC):
    """Frames in stamp order, paced like the sensors; ``read`` returns None on a timeout."""

    @property
    @abstractmethod
    def rig(self) -> Rig:
        """The calibration of the frames read now (known before the first frame)."""

    @property
    @abstractmethod
    def exhausted(self) -> bool:
        """True once the source has nothing more to give (a finite run or a replay's end)."""

    @abstractmethod
    def read(self, timeout: float | None = None) -> SourceFrame | None:
        """The next frame once it is due; None if none is due within ``timeout`` s or at the end."""

    @abstractmethod
    def close(self) -> None:
        """Release what the source holds; ``read`` returns None afterwards."""

    def counts(self) -> dict[str, int]:
        """Inputs the source dropped, by reason (malformed messages, a full inbox)."""
        return {}

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class PacedSource(Source):
    """A source that releases frames of a generator when their stamps fall due.

    Subclasses give ``_frames()`` (frames on one increasing clock, with their rig) and the
    rig known before the first frame; pacing, the end and closing are the same for all.
    """

    def __init__(self, speed: float, rig: Rig) -> None:
        self._stop = threading.Event()
        self._pacer = Pacer(speed, self._stop)
        self._rig = rig
        self._pending: SourceFrame | None = None
        self._exhausted = False
        self._generator = self._frames()

    @abstractmethod
    def _frames(self) -> Generator[SourceFrame, None, None]:
        """Every frame of the source in stamp order."""

    @property
    def rig(self) -> Rig:
        return self._rig

    @property
    def exhausted(self) -> bool:
        return self._exhausted

    def read(self, timeout: float | None = None) -> SourceFrame | None:
        if self._stop.is_set():
            return None
        if self._pending is None:
            self._pending = next(self._generator, None)
            if self._pending is None:
                self._exhausted = True
                return None
        if not self._pacer.wait(self._pending.frame.scan.stamp_ns, timeout):
            return None
        item, self._pending = self._pending, None
        self._rig = item.rig
        return item

    def close(self) -> None:
        self._stop.set()
        self._generator.close()
