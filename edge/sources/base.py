"""The one small interface every sensor source implements.

A source is what the robot's drivers would be: it yields assembled frames (a scan with the
camera boxes paired to it) in stamp order, at the pace the sensors produce them, together
with the calibration (``Rig``) they were taken with. Use it as a context manager.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from common.frame import Frame
from common.sensors import Rig


@dataclass(frozen=True)
class SourceFrame:
    """One assembled frame and the calibration it was recorded with."""

    frame: Frame
    rig: Rig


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

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
