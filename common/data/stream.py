"""The shape every frame reader shares: frames from a generator, and what it dropped."""

from __future__ import annotations

from collections import Counter
from collections.abc import Generator, Iterator
from typing import Self

from common.data.frame import Frame


class FrameStream(Iterator[Frame]):
    """Frames in order from ``frames`` (a reader's own generator, which runs only as they
    are taken); ``skipped`` counts what the reader dropped, by topic or reason; ``close``
    releases the file the generator holds."""

    def __init__(self, frames: Generator[Frame, None, None]) -> None:
        self.skipped: Counter[str] = Counter()
        self._frames = frames

    def __iter__(self) -> Self:
        return self

    def __next__(self) -> Frame:
        return next(self._frames)

    def close(self) -> None:
        self._frames.close()
