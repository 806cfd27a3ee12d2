"""Pairing scans with camera boxes, odometry and truth by time stamp.

Live, a robot can only pair a scan with camera boxes that have already arrived, so the
default pairing is *causal*: a scan at t takes the latest box stamped in [t - tol, t] and
never a box stamped after it. Offline, ``causal=False`` takes the nearest box in
[t - tol, t + tol] (ties go to the earlier box).
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from common.data.frame import BoxTruth, CameraBoxes, Frame, GroundTruth, Odometry, Scan


def pair_by_time(
    scan_stamps: np.ndarray,
    box_stamps: np.ndarray,
    tolerance_ns: int,
    causal: bool = True,
) -> np.ndarray:
    """Index (S,) int64 into ``box_stamps`` of each scan's box, -1 where none is in tolerance.

    ``scan_stamps`` (S,) and ``box_stamps`` (B,) ascending are int64 nanoseconds. Causal
    pairing takes the latest box at or before the scan and never a future box; otherwise
    the nearest box either side. Among equal box stamps the last one wins.
    """
    if tolerance_ns < 0:
        raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
    scans = np.asarray(scan_stamps, dtype=np.int64)  # (S,)
    boxes = np.asarray(box_stamps, dtype=np.int64)  # (B,)
    if boxes.ndim != 1 or scans.ndim != 1:
        raise ValueError("scan_stamps and box_stamps must be 1-D")
    if np.any(np.diff(boxes) < 0):
        raise ValueError("box_stamps must be sorted ascending")
    if len(boxes) == 0:
        return np.full(len(scans), -1, dtype=np.int64)

    before = np.searchsorted(boxes, scans, side="right") - 1  # (S,) latest box <= scan
    has_before = before >= 0
    gap_before = np.where(has_before, scans - boxes[np.maximum(before, 0)], tolerance_ns + 1)
    chosen, gap = before, gap_before
    if not causal:
        first_after = np.minimum(before + 1, len(boxes) - 1)  # (S,) first box > scan
        has_after = before + 1 < len(boxes)
        after_stamps = boxes[first_after]  # (S,)
        after = np.searchsorted(boxes, after_stamps, side="right") - 1  # last of equal stamps
        gap_after = np.where(has_after, after_stamps - scans, tolerance_ns + 1)
        take_after = gap_after < gap_before
        chosen = np.where(take_after, after, before)
        gap = np.where(take_after, gap_after, gap_before)
    return np.where(gap <= tolerance_ns, chosen, -1).astype(np.int64)


class FrameAssembler:
    """Builds Frames from messages that arrive in stamp order, with bounded buffers.

    Call ``advance(now_ns)`` with the stamp of each message *before* adding it: every scan
    whose pairing can no longer change (nothing at or before ``stamp + horizon`` is still to
    come) comes out as a Frame, and buffers are trimmed to what pending and future scans
    can still use. ``drain()`` flushes the rest at the end of the stream.
    """

    def __init__(self, cameras: Sequence[str], tolerance_ns: int, causal: bool = True) -> None:
        if tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        self._cameras = tuple(cameras)
        self._tolerance_ns = tolerance_ns
        self._causal = causal
        # A scan is final once the stream has passed the last stamp it could pair with.
        self._horizon_ns = 0 if causal else tolerance_ns
        self._scans: deque[Scan] = deque()
        self._boxes: dict[str, list[CameraBoxes]] = {c: [] for c in self._cameras}
        self._box_truth: dict[str, dict[int, BoxTruth]] = {c: {} for c in self._cameras}
        self._odometry: deque[Odometry] = deque()
        self._truth: dict[int, GroundTruth] = {}

    def add_scan(self, scan: Scan) -> None:
        self._scans.append(scan)

    def add_boxes(self, boxes: CameraBoxes) -> None:
        bisect.insort(self._boxes[boxes.camera], boxes, key=_stamp)

    def add_box_truth(self, camera: str, stamp_ns: int, truth: BoxTruth) -> None:
        self._box_truth[camera][stamp_ns] = truth

    def add_odometry(self, odometry: Odometry) -> None:
        self._odometry.append(odometry)

    def add_truth(self, truth: GroundTruth) -> None:
        self._truth[truth.stamp_ns] = truth

    def advance(self, now_ns: int) -> list[Frame]:
        """Frames of the scans that ``now_ns`` makes final, in stamp order."""
        ready: list[Scan] = []
        while self._scans and self._scans[0].stamp_ns + self._horizon_ns < now_ns:
            ready.append(self._scans.popleft())
        frames = self._assemble(ready)
        oldest = self._scans[0].stamp_ns if self._scans else now_ns
        self._trim(min(oldest, now_ns) - self._tolerance_ns)
        return frames

    def drain(self) -> list[Frame]:
        """Frames of all scans still pending (end of stream)."""
        ready = list(self._scans)
        self._scans.clear()
        return self._assemble(ready)

    def _assemble(self, scans: list[Scan]) -> list[Frame]:
        if not scans:
            return []
        stamps = np.array([s.stamp_ns for s in scans], dtype=np.int64)  # (S,)
        per_camera = [self._paired_boxes(camera, stamps) for camera in self._cameras]  # (C, S)
        return [
            Frame(
                scan=scan,
                boxes=tuple(b for b in (boxes[i] for boxes in per_camera) if b is not None),
                odometry=self._odometry_at(scan.stamp_ns),
                truth=self._truth.get(scan.stamp_ns),
            )
            for i, scan in enumerate(scans)
        ]

    def _paired_boxes(self, camera: str, scan_stamps: np.ndarray) -> list[CameraBoxes | None]:
        buffer = self._boxes[camera]
        box_stamps = np.array([b.stamp_ns for b in buffer], dtype=np.int64)  # (B,)
        index = pair_by_time(scan_stamps, box_stamps, self._tolerance_ns, self._causal)  # (S,)
        truths = self._box_truth[camera]
        return [None if i < 0 else _with_truth(buffer[i], truths) for i in index]

    def _odometry_at(self, stamp_ns: int) -> Odometry | None:
        for odometry in reversed(self._odometry):
            if odometry.stamp_ns <= stamp_ns:
                return odometry
        return None

    def _trim(self, cutoff_ns: int) -> None:
        """Drop what no scan stamped at or after ``cutoff_ns + tolerance`` can use."""
        for camera in self._cameras:
            buffer = self._boxes[camera]
            del buffer[: bisect.bisect_left(buffer, cutoff_ns, key=_stamp)]
            truths = self._box_truth[camera]
            for stamp in [s for s in truths if s < cutoff_ns]:
                del truths[stamp]
        # Keep the newest odometry before the cutoff: it is "the latest at or before" later scans.
        while len(self._odometry) > 1 and self._odometry[1].stamp_ns <= cutoff_ns:
            self._odometry.popleft()
        for stamp in [s for s in self._truth if s < cutoff_ns]:
            del self._truth[stamp]


def _stamp(boxes: CameraBoxes) -> int:
    return boxes.stamp_ns


def _with_truth(boxes: CameraBoxes, truths: dict[int, BoxTruth]) -> CameraBoxes:
    truth = truths.get(boxes.stamp_ns)
    return boxes if truth is None else replace(boxes, truth=truth)
