"""Tracks over a whole recorded (or simulated) sensor stream: detect, track, flag statics.

What ``rangeteach eval-tracks`` and the benches run, scan by scan as the edge does: a fresh
detector and tracker per stream, the scan's odometry as the LiDAR's pose, the camera boxes
that came with the scan for the static flag.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from common.data.frame import Frame
from common.data.sensors import Rig
from common.perception.detector import Detector, LoadedModel
from common.perception.tracking.evaluation import FrameTracks
from common.perception.tracking.motion import pose_of
from common.perception.tracking.static import StaticFlagger, StaticParams, TrackHistory
from common.perception.tracking.tracker import Tracker, TrackerParams, Tracks


@dataclass(frozen=True, eq=False)
class TrackedScan:
    """One scan of a stream: its frame, its detections, the tracks after it."""

    frame: Frame
    xy: np.ndarray  # (D, 2) detections in the scan frame
    scores: np.ndarray  # (D,)
    tracks: Tracks
    static: np.ndarray  # (T,) bool, flagged as static false positives
    history: TrackHistory  # what the flag has seen of each track so far


def track_stream(
    model: LoadedModel,
    frames: Iterable[Frame],
    rig: Rig,
    params: TrackerParams | None = None,
    static: StaticParams | None = None,
) -> Iterator[TrackedScan]:
    """Every frame of one stream detected and tracked, in order."""
    detector = Detector(model)
    tracker = Tracker(params)
    flagger = StaticFlagger(static)
    for frame in frames:
        found = detector.detect_frame(frame)
        tracks = tracker.step(frame.scan.stamp_ns, found.xy, found.scores, pose_of(frame.odometry))
        flags = flagger.step(tracks, frame, rig)
        yield TrackedScan(frame, found.xy, found.scores, tracks, flags, flagger.history)


def frame_tracks(scan: TrackedScan) -> FrameTracks | None:
    """The reported tracks of a scan beside its truth (None: the frame has no truth)."""
    truth = scan.frame.truth
    if truth is None:
        return None
    tracks = scan.tracks
    reported = tracks.reported  # (T,)
    xy = tracks.in_scan_frame()[0][reported]  # (T', 2)
    return FrameTracks(
        truth_ids=truth.ids,
        truth_xy=truth.xy.astype(np.float64),
        truth_visible=truth.visible,
        track_ids=tracks.ids[reported],
        track_xy=xy,
    )


def suppressed(scan: TrackedScan) -> tuple[np.ndarray, np.ndarray]:
    """The scan's detections (D', 2), (D',) without those that went to a flagged track."""
    flagged_ids = scan.tracks.ids[scan.static]  # (F,)
    keep = ~np.isin(scan.tracks.detection_track, flagged_ids)  # (D,)
    return scan.xy[keep], scan.scores[keep]
