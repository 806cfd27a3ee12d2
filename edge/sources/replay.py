"""Replay of a recorded robot: rangeteach's MCAP (the simulator's, an edge's own logs),
rosbag2 and ROS 1 bags (``topics`` map a bag's topics).

Frames come from ``common.data.recording.read_recording``, so they pair exactly as any reader
of the file pairs them, paced by their stamps times ``speed``. Files play in the given order; with
``loop`` they start over, each pass shifted after the previous one on one increasing clock.
"""

from __future__ import annotations

import itertools
from collections.abc import Generator, Sequence
from pathlib import Path

from common.data.recording import open_recording, read_recording
from common.data.ros.topics import TopicMapping
from common.sim.simulation import NS
from edge.sources.base import PacedSource, SourceFrame
from edge.sources.timeline import Timeline


class ReplaySource(PacedSource):
    """Replays ``files`` (checked at construction: DatasetError names a bad one)."""

    def __init__(
        self,
        files: Sequence[Path],
        *,
        speed: float = 1.0,
        loop: bool = False,
        tolerance_s: float = 0.05,
        topics: TopicMapping | None = None,
    ) -> None:
        if not files:
            raise ValueError("replay needs at least one file")
        self._files = tuple(Path(f) for f in files)
        self._topics = topics
        self._rigs = tuple(open_recording(f, topics).rig for f in self._files)
        self._loop = loop
        self._tolerance_s = tolerance_s
        super().__init__(speed, self._rigs[0])

    def _frames(self) -> Generator[SourceFrame, None, None]:
        timeline = Timeline()
        passes = itertools.count() if self._loop else range(1)
        for _ in passes:
            played = 0
            for path, rig in zip(self._files, self._rigs, strict=True):
                gap_ns = round(rig.lidar.period_s * NS)
                reader = read_recording(path, self._topics, tolerance_s=self._tolerance_s)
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
