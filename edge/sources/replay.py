"""MCAP replay: a recorded robot (dataset files, e.g. the simulator's or an edge's own logs).

Frames come from ``common.dataset.read_frames``, so they pair exactly as any reader of the
file pairs them, paced by their stamps times ``speed``. Files play in the given order; with
``loop`` they start over, each pass shifted after the previous one on one increasing clock.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Generator, Sequence
from pathlib import Path

from common.dataset import open_dataset, read_frames
from common.sensors import Rig
from common.sim.simulation import NS
from edge.sources.base import Source, SourceFrame
from edge.sources.timeline import Pacer, Timeline


class ReplaySource(Source):
    """Replays ``files`` (checked at construction: DatasetError names a bad one)."""

    def __init__(
        self,
        files: Sequence[Path],
        *,
        speed: float = 1.0,
        loop: bool = False,
        tolerance_s: float = 0.05,
    ) -> None:
        if not files:
            raise ValueError("replay needs at least one file")
        self._files = tuple(Path(f) for f in files)
        self._rigs = tuple(open_dataset(f).rig for f in self._files)
        self._loop = loop
        self._tolerance_s = tolerance_s
        self._stop = threading.Event()
        self._pacer = Pacer(speed, self._stop)
        self._rig = self._rigs[0]
        self._frames = self._chained_frames()
        self._pending: SourceFrame | None = None
        self._exhausted = False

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
            self._pending = next(self._frames, None)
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
        self._frames.close()

    def _chained_frames(self) -> Generator[SourceFrame, None, None]:
        timeline = Timeline()
        passes = itertools.count() if self._loop else range(1)
        for _ in passes:
            played = 0
            for path, rig in zip(self._files, self._rigs, strict=True):
                gap_ns = round(rig.lidar.period_s * NS)
                reader = read_frames(path, tolerance_s=self._tolerance_s)
                try:
                    for i, frame in enumerate(reader):
                        if i == 0:
                            timeline.start_segment(frame.scan.stamp_ns, gap_ns)
                        played += 1
                        yield SourceFrame(timeline.place(frame), rig)
                finally:
                    reader.close()
            if not played:
                return  # files without scans: looping over them would spin forever
