"""What a robot records per scan: the scan, camera boxes, odometry, and (simulator only) truth.

Arrays are numpy; shapes are in the field comments. These are in-process types: their
on-disk and on-wire encodings live in ``common.data.dataset`` and ``common.wire.messages``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

# A person counts as visible to the LiDAR (SPEC section 7) with this many scan points
# within VISIBLE_RADIUS of the centre.
VISIBLE_MIN_POINTS = 5
VISIBLE_RADIUS = 0.5


@dataclass(frozen=True)
class Scan:
    """One 2D scan as the sensor reports it: no-returns are left as reported (0, NaN, inf)."""

    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # (N,) float32

    def angles(self) -> np.ndarray:
        """Bearings (N,) float64 in REP-103."""
        return self.angle_min + np.arange(len(self.ranges)) * self.angle_increment

    def valid(self) -> np.ndarray:
        """(N,) bool: beams that returned a usable range."""
        r = self.ranges
        return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max) & (r > 0)


@dataclass(frozen=True)
class BoxTruth:
    """What the simulator knows about one camera's boxes (never on a real robot)."""

    box_person_ids: (
        np.ndarray
    )  # (M,) int64, source person of each detector box, -1 = false positive
    person_ids: np.ndarray  # (Q,) int64, people the camera could see at least partly
    person_boxes: np.ndarray  # (Q, 4) float32, x1 y1 x2 y2 of their visible extent, no jitter
    visible_fraction: np.ndarray  # (Q,) float32, fraction of the body unoccluded and in the image


@dataclass(frozen=True)
class CameraBoxes:
    """Person boxes from the image detector of one camera frame."""

    stamp_ns: int
    camera: str
    boxes: np.ndarray  # (M, 4) float32, x1 y1 x2 y2 pixels (u right, v down)
    scores: np.ndarray  # (M,) float32 in [0, 1]
    truth: BoxTruth | None = None


@dataclass(frozen=True)
class Odometry:
    """Robot pose in the odometry frame and its body-frame velocity."""

    stamp_ns: int
    x: float
    y: float
    yaw: float
    vx: float
    wz: float


@dataclass(frozen=True)
class GroundTruth:
    """People at the time of one scan, in the LiDAR frame."""

    stamp_ns: int
    ids: np.ndarray  # (P,) int64
    xy: np.ndarray  # (P, 2) float32, person centre in the scan plane
    num_points: np.ndarray  # (P,) int32, scan points within VISIBLE_RADIUS of the centre

    @property
    def visible(self) -> np.ndarray:
        """(P,) bool, SPEC section 7's rule: at least 5 scan points within 0.5 m."""
        return self.num_points >= VISIBLE_MIN_POINTS


@dataclass(frozen=True)
class Frame:
    """One scan with the camera boxes paired to it and, when known, the truth."""

    scan: Scan
    boxes: tuple[CameraBoxes, ...] = ()
    odometry: Odometry | None = None
    truth: GroundTruth | None = None

    @property
    def has_truth(self) -> bool:
        return self.truth is not None or any(b.truth is not None for b in self.boxes)

    def without_truth(self) -> Frame:
        """The frame as a real robot records it: no people truth, no box truth."""
        boxes = tuple(replace(b, truth=None) for b in self.boxes)
        return replace(self, boxes=boxes, truth=None)


def count_points_near(
    centres_xy: np.ndarray, points_xy: np.ndarray, radius: float = VISIBLE_RADIUS
) -> np.ndarray:
    """Number of points (N, 2) within radius of each centre (P, 2) -> (P,) int32."""
    if len(centres_xy) == 0 or len(points_xy) == 0:
        return np.zeros(len(centres_xy), dtype=np.int32)
    d2 = ((centres_xy[:, None, :] - points_xy[None, :, :]) ** 2).sum(-1)  # (P, N)
    return (d2 <= radius * radius).sum(1).astype(np.int32)
