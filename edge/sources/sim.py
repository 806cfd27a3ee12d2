"""The simulator as a live robot: the sequence clock paced by the wall clock.

Records come from ``SequenceSimulator`` and are paired by the same ``FrameAssembler`` as
``simulate_frames``, streamed instead of collected, so a frame leaves as soon as its pairing
is final. With ``seconds=None`` the robot runs forever, one simulated sequence (a new place
and crowd) after another on one increasing clock.
"""

from __future__ import annotations

import heapq
from collections.abc import Generator, Iterable, Iterator

from common.data.frame import Frame
from common.sim.scenarios import Preset
from common.sim.simulation import (
    NS,
    Record,
    SequenceSimulator,
    assemble_frames,
    record_stamp,
    sequence_durations,
)
from edge.sources.base import PacedSource, SourceFrame
from edge.sources.timeline import Timeline

ROUNDING_NS = 2  # camera stamps round (t + offset) and scans round t: they may differ by this


def in_stamp_order(records: Iterable[Record], spread_ns: int) -> Iterator[Record]:
    """Records of one sequence sorted by stamp, with a bounded buffer.

    The simulator yields records in true-time order, but a camera's stamps are shifted by
    its time offset (a fault); ``spread_ns`` (the offset's magnitude) bounds how far any
    stamp lies from its true time, so a record stamped more than that before the newest
    one can no longer be overtaken. Equal stamps keep their order, as in ``sorted``.
    """
    held: list[tuple[int, int, Record]] = []  # heap of (stamp, arrival, record)
    for arrival, record in enumerate(records):
        stamp = record_stamp(record)
        heapq.heappush(held, (stamp, arrival, record))
        watermark = stamp - spread_ns - ROUNDING_NS
        while held and held[0][0] < watermark:
            yield heapq.heappop(held)[2]
    while held:
        yield heapq.heappop(held)[2]


class SimSource(PacedSource):
    """A simulated robot of ``preset``, frames released ``speed`` times faster than real time."""

    def __init__(
        self,
        preset: Preset,
        seed: int,
        *,
        speed: float = 1.0,
        seconds: float | None = None,
        sequence_seconds: float = 60.0,
        first_sequence: int = 0,
        tolerance_s: float = 0.05,
    ) -> None:
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0 or None (run forever), got {seconds}")
        if not sequence_seconds > 0:
            raise ValueError(f"sequence_seconds must be > 0, got {sequence_seconds}")
        self._preset = preset
        self._seed = seed
        self._seconds = seconds
        self._sequence_seconds = sequence_seconds
        self._first_sequence = first_sequence
        self._tolerance_s = tolerance_s
        super().__init__(speed, preset.rig)

    def _frames(self) -> Generator[SourceFrame, None, None]:
        timeline = Timeline()
        gap_ns = round(self._preset.rig.lidar.period_s * NS)
        durations = sequence_durations(self._sequence_seconds, self._seconds)
        for sequence, duration in enumerate(durations, start=self._first_sequence):
            for i, frame in enumerate(self._sequence_frames(sequence, duration)):
                if i == 0:
                    timeline.start_segment(frame.scan.stamp_ns, gap_ns)
                yield SourceFrame(timeline.place(frame), self._preset.rig)

    def _sequence_frames(self, sequence: int, seconds: float) -> Iterator[Frame]:
        simulator = SequenceSimulator(self._preset, self._seed, sequence)
        spread_ns = round(abs(self._preset.faults.time_offset_s) * NS)
        records = in_stamp_order(simulator.run(seconds), spread_ns)
        names = tuple(c.name for c in self._preset.rig.cameras)
        return assemble_frames(records, names, tolerance_s=self._tolerance_s)
