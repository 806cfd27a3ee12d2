"""What a robot records per scan: the scan, camera boxes, odometry, and (simulator only) truth.

Arrays are numpy; shapes are in the field comments. These are in-process types: their
on-disk and on-wire encodings live in ``common.data.dataset`` and ``common.wire.messages``.
"""

from __future__ import annotations

from collections.abc import Sequence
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


# A keyframe's history (ScanHistory) holds at most this many scans: a model's num_scans is
# at most 64 (common.perception.weights), the newest scan being the frame's own.
MAX_HISTORY_SCANS = 63
HISTORY_STEP_M = 0.001  # a history range's resolution: a LiDAR's noise is centimetres
_NO_RETURN_CODE = 0
_MAX_CODE = np.iinfo(np.uint16).max


@dataclass(frozen=True)
class ScanHistory:
    """The scans just before a frame's, of the same LiDAR and beam layout, oldest first,
    kept as a keyframe carries them: each range in whole millimetres (``HISTORY_STEP_M``),
    code 0 for a beam without a usable return, returns beyond 65.535 m clipped there.

    A multi-scan model (DR-SPAAM, DROW3 with T > 1) trains and is validated on a frame
    together with these, at the LiDAR's own rate, not on the keyframes before it.
    """

    stamps_ns: np.ndarray  # (H,) int64, increasing, all before the frame's scan
    codes: np.ndarray  # (H, N) uint16, range / HISTORY_STEP_M rounded; 0: no return

    def __post_init__(self) -> None:
        stamps, codes = self.stamps_ns, self.codes
        if stamps.dtype != np.int64 or stamps.ndim != 1:
            raise ValueError(
                f"history stamps must be (H,) int64, got {stamps.dtype} {stamps.shape}"
            )
        if codes.dtype != np.uint16 or codes.shape[:1] != stamps.shape or codes.ndim != 2:
            raise ValueError(
                f"history codes must be (H, N) uint16 for {len(stamps)} stamps, got "
                f"{codes.dtype} {codes.shape}"
            )
        if not 1 <= len(stamps) <= MAX_HISTORY_SCANS:
            raise ValueError(f"a history holds 1 to {MAX_HISTORY_SCANS} scans, got {len(stamps)}")
        if (np.diff(stamps) <= 0).any() or stamps[0] < 0:
            raise ValueError("history stamps must be >= 0 and increasing")

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def beams(self) -> int:
        return int(self.codes.shape[1])

    @classmethod
    def of(cls, scans: Sequence[Scan]) -> ScanHistory:
        """The history of these scans (oldest first)."""
        codes = np.stack([_range_codes(s) for s in scans])  # (H, N)
        return cls(np.array([s.stamp_ns for s in scans], dtype=np.int64), codes)

    def newest(self, count: int) -> ScanHistory:
        """The newest ``count`` >= 1 scans of this history (all of it when it holds fewer)."""
        if count < 1:
            raise ValueError(f"the newest {count} scans of a history: ask for at least 1")
        if count >= len(self):
            return self
        return ScanHistory(self.stamps_ns[-count:], self.codes[-count:])

    def scans(self, like: Scan) -> list[Scan]:
        """The scans, oldest first, with the geometry of ``like`` (the frame's scan) and NaN
        where a beam had no usable return."""
        if self.beams != len(like.ranges):
            raise ValueError(f"a history of {self.beams} beams for a scan of {len(like.ranges)}")
        ranges = np.where(
            self.codes == _NO_RETURN_CODE, np.nan, self.codes.astype(np.float32) * HISTORY_STEP_M
        ).astype(np.float32)  # (H, N)
        return [
            replace(like, stamp_ns=int(stamp), ranges=r)
            for stamp, r in zip(self.stamps_ns, ranges, strict=True)
        ]


def history_before(scan: Scan, recent: Sequence[Scan], count: int) -> ScanHistory | None:
    """The history of ``scan``: the newest ``count`` of ``recent`` (oldest first) before it
    in an unbroken run of its LiDAR's layout (frame, beams, angles); None when there are none
    or ``count`` is 0."""
    run: list[Scan] = []
    for earlier in reversed(recent):
        if len(run) == count or not _same_layout(earlier, scan):
            break
        if earlier.stamp_ns < (run[-1] if run else scan).stamp_ns:
            run.append(earlier)
        else:
            break  # time went back (a replayed source restarting): an older run is another
    return ScanHistory.of(run[::-1]) if run else None


def _same_layout(a: Scan, b: Scan) -> bool:
    return (a.frame_id, len(a.ranges), a.angle_min, a.angle_increment) == (
        b.frame_id,
        len(b.ranges),
        b.angle_min,
        b.angle_increment,
    )


def _range_codes(scan: Scan) -> np.ndarray:
    """(N,) uint16 codes of a scan's ranges (``ScanHistory``)."""
    valid = scan.valid()
    r = np.where(valid, scan.ranges, 0.0).astype(np.float64)
    codes = np.clip(np.rint(r / HISTORY_STEP_M), 1, _MAX_CODE)
    return np.where(valid, codes, _NO_RETURN_CODE).astype(np.uint16)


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
    history: ScanHistory | None = None  # the scans before this one, on a keyframe

    def __post_init__(self) -> None:
        h = self.history
        if h is not None and (
            h.beams != len(self.scan.ranges) or h.stamps_ns[-1] >= self.scan.stamp_ns
        ):
            raise ValueError(
                f"a history of {h.beams} beams up to {int(h.stamps_ns[-1])} ns does not precede "
                f"the scan of {len(self.scan.ranges)} beams at {self.scan.stamp_ns} ns"
            )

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
