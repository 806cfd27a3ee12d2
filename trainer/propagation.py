"""Track-propagated pseudo-labels: a person a camera confirmed stays a person out of its view.

A robot with one forward camera gets pseudo-labels only in front of it, and a camera frame
that misses a person makes negatives of their legs. Over one recording's keyframes, in
time order, the people tracker (``common.perception.tracking.tracker``, in the odometry
frame) follows the scan's person-sized clusters (``common.perception.clusters``) together
with the camera's pseudo-labels; a track that took at least ``min_confirmations`` camera
labels in its life is *confirmed*, and within ``max_carry_s`` of one of those labels, before
or after it (the whole recording is tracked first, so a person who walks into the view
carries the label back to when the robot first saw them):

- its cluster in a frame becomes a positive where no camera whose boxes came with the
  frame looks (out of view, or a frame with no camera frame at all): a LiDAR location, not
  a prediction, so a track that coasts adds nothing;
- no scan point within ``clear_radius_m`` of it is made a negative, in view or not.

Why clusters and camera labels, not labels alone: labels exist only in view, so a tracker
fed with them would coast out of view on its velocity alone, with nothing to say where the
person went. Clusters are what the LiDAR sees everywhere; a cluster near a label is that
label (the label's location stands for it). Clutter (chair legs, bins) makes clusters and
tracks too, but only tracks a camera confirmed twice count: a single label is as often a
pseudo-label's own mistake or a track that a neighbour's cluster takes over.

Keyframes reach the trainer at a few Hz (the edge's ``keyframe_hz``, 2 by default), not at
the LiDAR's rate: the tracker predicts over the real time between them (its gate grows
with it), and its ``max_miss_s`` here is 1.5 s, three missed keyframes at 2 Hz, instead of
the edge's 1 s at 10-15 Hz. A person walking at 1.3 m/s moves 0.65 m between 2 Hz
keyframes, inside the 1 m ``max_distance_m``; much sparser keyframes need a wider one.
Frames whose stamp does not follow the previous one's start the tracks afresh.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import Frame
from common.data.geometry import polar_to_xy
from common.data.sensors import Rig
from common.perception.clusters import ClusterParams, person_clusters
from common.perception.cutout import sanitize_ranges
from common.perception.pseudo_labels import DEFAULT_PARAMS as DEFAULT_LABEL_PARAMS
from common.perception.pseudo_labels import PseudoLabelParams, PseudoLabels, in_frame_views
from common.perception.tracking.evaluation import distances
from common.perception.tracking.motion import pose_of, to_scan
from common.perception.tracking.tracker import NS, Tracker, TrackerParams, Tracks

CARRIED_CAMERA = -1  # PseudoLabels.camera of a label a track carried: no box made it

# Every cluster and label is tracked (no score), tracks are born confirmed (the camera's
# confirmation is what counts here), and they outlive three missed 2 Hz keyframes.
PROPAGATION_TRACKER = TrackerParams(min_score=0.0, confirm_hits=1, confirm_window=1, max_miss_s=1.5)


class PropagationParams(BaseModel):
    """How tracks carry camera-confirmed people through a recording's keyframes."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_confirmations: int = Field(
        2, ge=1, description="camera labels a track must have taken to carry any"
    )
    max_carry_s: float = Field(
        5.0, gt=0.0, description="carried no further, before or after, from its nearest label"
    )
    label_radius_m: float = Field(
        0.5, gt=0.0, description="a cluster this close to a camera label is that label"
    )
    clear_radius_m: float = Field(
        0.8, ge=0.0, description="no negatives this close to a confirmed track (targets' 0.8)"
    )
    clusters: ClusterParams = ClusterParams()
    tracker: TrackerParams = PROPAGATION_TRACKER


class Carried(NamedTuple):
    """What tracks add to one frame's pseudo-labels."""

    locations: np.ndarray  # (Q, 2) float32, scan frame: positives out of the cameras' views
    track_ids: np.ndarray  # (Q,) int64, the confirmed track of each
    keep_clear: np.ndarray  # (N,) bool, scan points near a confirmed track: never negatives


@dataclass(frozen=True, eq=False)
class TrackedFrame:
    """One frame after the tracker: its detections and the tracks."""

    detections: np.ndarray  # (D, 2) scan frame: the frame's labels, then its other clusters
    from_label: np.ndarray  # (D,) bool, the detection is a camera label
    tracks: Tracks


def detections_of(
    frame: Frame,
    labels: PseudoLabels,
    params: PropagationParams,
    label_params: PseudoLabelParams = DEFAULT_LABEL_PARAMS,
) -> tuple[np.ndarray, np.ndarray]:
    """The frame's detections (D, 2) for the tracker, labels first, and (D,) which are
    labels: the clusters near no label join them."""
    scan = frame.scan
    ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)  # (N,)
    clusters = person_clusters(ranges, scan.angles(), label_params, params.clusters)  # (C, 2)
    located = labels.locations.astype(np.float64).reshape(-1, 2)  # (P, 2)
    if len(located) and len(clusters):
        clusters = clusters[distances(clusters, located).min(axis=1) > params.label_radius_m]
    detections = np.concatenate([located, clusters])  # (D, 2)
    return detections, np.arange(len(detections)) < len(located)


def track_frames(
    frames: Sequence[Frame],
    labels: Sequence[PseudoLabels],
    params: PropagationParams,
    label_params: PseudoLabelParams = DEFAULT_LABEL_PARAMS,
) -> list[TrackedFrame]:
    """Every frame (in time order) through one tracker, with the frame's odometry as the
    LiDAR's pose; a stamp that does not follow the previous one starts the tracks afresh."""
    tracker = Tracker(params.tracker)
    tracked = []
    for frame, frame_labels in zip(frames, labels, strict=True):
        stamp = frame.scan.stamp_ns
        last = tracker.last_stamp_ns
        if last is not None and stamp <= last:
            tracker.reset()
        xy, from_label = detections_of(frame, frame_labels, params, label_params)
        tracks = tracker.step(stamp, xy, np.ones(len(xy)), pose_of(frame.odometry))
        tracked.append(TrackedFrame(xy, from_label, tracks))
    return tracked


def confirmations(tracked: Sequence[TrackedFrame]) -> dict[int, np.ndarray]:
    """Per track id, the stamps (K,) int64 of the frames where it took a camera label."""
    stamps: dict[int, list[int]] = {}
    for frame in tracked:
        for track_id in frame.tracks.detection_track[frame.from_label].tolist():
            if track_id >= 0:
                stamps.setdefault(track_id, []).append(frame.tracks.stamp_ns)
    return {k: np.asarray(v, dtype=np.int64) for k, v in stamps.items()}


def carrying(
    track_ids: np.ndarray,
    stamp_ns: int,
    confirmed: dict[int, np.ndarray],
    params: PropagationParams,
) -> np.ndarray:
    """(T,) whether each track carries its labels to ``stamp_ns``: confirmed often enough,
    and one of its labels within ``max_carry_s``."""
    limit_ns = round(params.max_carry_s * NS)
    empty = np.zeros(0, dtype=np.int64)
    out = np.zeros(len(track_ids), dtype=bool)
    for i, track_id in enumerate(track_ids.tolist()):
        stamps = confirmed.get(track_id, empty)
        out[i] = len(stamps) >= params.min_confirmations and bool(
            np.abs(stamps - stamp_ns).min() <= limit_ns
        )
    return out


def carried_in_frame(
    frame: Frame,
    rig: Rig,
    tracked: TrackedFrame,
    confirmed: dict[int, np.ndarray],
    params: PropagationParams,
) -> Carried:
    """What the confirmed tracks add to one frame."""
    tracks = tracked.tracks
    carries = carrying(tracks.ids, tracks.stamp_ns, confirmed, params)  # (T,)
    carried_ids = tracks.ids[carries]  # (T',)
    # Clusters (not labels) that went to a carrying track, where no camera of the frame looks.
    took = np.isin(tracks.detection_track, carried_ids) & ~tracked.from_label  # (D,)
    took &= ~in_frame_views(frame, rig, tracked.detections)
    scan = frame.scan
    ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)  # (N,)
    points = polar_to_xy(ranges, scan.angles())  # (N, 2)
    at = to_scan(tracks.x[carries, :2], tracks.pose)  # (T', 2) scan frame
    keep_clear = np.zeros(len(ranges), dtype=bool)
    if len(at):
        keep_clear = distances(points, at).min(axis=1) <= params.clear_radius_m
    return Carried(
        locations=tracked.detections[took].astype(np.float32),
        track_ids=tracks.detection_track[took],
        keep_clear=keep_clear,
    )


def propagate(
    frames: Sequence[Frame],
    labels: Sequence[PseudoLabels],
    rig: Rig,
    params: PropagationParams | None = None,
    label_params: PseudoLabelParams = DEFAULT_LABEL_PARAMS,
) -> list[Carried]:
    """What tracks add to each frame's pseudo-labels, for one recording's frames in time
    order and their pseudo-labels (``pseudo_labels_for_frame`` with ``label_params``)."""
    params = params or PropagationParams()
    tracked = track_frames(frames, labels, params, label_params)
    confirmed = confirmations(tracked)
    return [
        carried_in_frame(f, rig, t, confirmed, params) for f, t in zip(frames, tracked, strict=True)
    ]


def with_carried(labels: PseudoLabels, carried: Carried) -> PseudoLabels:
    """The frame's pseudo-labels with the carried positives (no box: NaN boxes and scores,
    camera ``CARRIED_CAMERA``) and no negatives where a confirmed track is."""
    q = len(carried.locations)
    return PseudoLabels(
        locations=np.concatenate([labels.locations, carried.locations]).astype(np.float32),
        boxes=np.concatenate([labels.boxes, np.full((q, 4), np.nan, np.float32)]),
        negative=labels.negative & ~carried.keep_clear,
        scores=np.concatenate([labels.scores, np.full(q, np.nan, np.float32)]),
        camera=np.concatenate([labels.camera, np.full(q, CARRIED_CAMERA, np.int64)]),
    )
