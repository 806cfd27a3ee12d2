"""Static false positives: a "person" that never moves and that no camera ever boxes.

Walls, chair and table legs give the detector its most persistent false positives, and
a tracker turns them into long-lived, perfectly still tracks. A real person may stand
still too, but a camera that looks at them boxes them. So a track is flagged when it has
stayed within ``still_radius_m`` of one spot for ``min_still_s`` of sensor time, and in
``min_views`` scans it lay inside the view of a camera whose boxes came with the scan,
yet no box (of score ``box_min_score`` or more, widened by ``box_margin_px``) ever held
it. A box holds a track only when the track projects inside it and the box is about as
tall as a person standing there (within ``box_height_ratio``): a box covers its whole
frustum, and without the depth check a person walking past in front of a chair leg would
confirm the leg. Once a box held it the track is a person for good; once it moves, its
stillness starts again. Out of every camera's view nothing is known and nothing is
flagged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import CameraBoxes, Frame
from common.data.sensors import CameraModel, Rig
from common.perception.tracking.tracker import NS, Tracks

PERSON_HEIGHT_M = 1.7  # how tall a box should be: the simulator's people are 1.5-1.9 m


class StaticParams(BaseModel):
    """Every setting of the static false-positive flag and its default."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    still_radius_m: float = Field(
        default=0.3, gt=0.0, description="a still track stays within this of one spot"
    )
    min_still_s: float = Field(default=8.0, gt=0.0, description="...for this long")
    min_views: int = Field(
        default=15, ge=1, description="scans it lay in a camera's view with that camera's boxes"
    )
    box_min_score: float = Field(default=0.5, ge=0.0, le=1.0, description="boxes that count")
    box_margin_px: float = Field(default=10.0, ge=0.0, description="boxes widened by this")
    box_height_ratio: float = Field(
        default=2.0,
        ge=1.0,
        description="a box holds a track only if its height is within this factor of a "
        "person's there: a box covers its whole frustum, a chair leg behind a person too",
    )


@dataclass(frozen=True, eq=False)
class TrackHistory:
    """What each track seen at the last scan has shown so far, by ascending id."""

    ids: np.ndarray  # (K,) int64, ascending
    anchor: np.ndarray  # (K, 2) odometry frame, where its stillness began
    still_since_ns: np.ndarray  # (K,) int64
    views: np.ndarray  # (K,) int64, scans in a camera's view (with boxes), never boxed
    boxed: np.ndarray  # (K,) bool, a box ever held it

    @classmethod
    def empty(cls) -> TrackHistory:
        return cls(
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros(0, bool),
        )

    def of(self, ids: np.ndarray, xy: np.ndarray, stamp_ns: int) -> TrackHistory:
        """The histories of tracks ids (T,) (ascending) at xy (T, 2); new tracks start now,
        where they are."""
        if not len(self.ids):
            none = np.zeros(len(ids), np.int64)
            return TrackHistory(ids, xy.copy(), none + stamp_ns, none, none.astype(bool))
        at = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)  # (T,)
        known = self.ids[at] == ids  # (T,)
        return TrackHistory(
            ids=ids,
            anchor=np.where(known[:, None], self.anchor[at], xy),
            still_since_ns=np.where(known, self.still_since_ns[at], stamp_ns),
            views=np.where(known, self.views[at], 0),
            boxed=known & self.boxed[at],
        )


class StaticFlagger:
    """Flags the static, never-boxed tracks of one stream; call ``step`` on every scan's
    tracks (the ids it no longer sees are forgotten)."""

    def __init__(self, params: StaticParams | None = None) -> None:
        self.params = StaticParams() if params is None else params
        self._history = TrackHistory.empty()

    def reset(self) -> None:
        """Forget every track's history (a new sensor stream)."""
        self._history = TrackHistory.empty()

    @property
    def history(self) -> TrackHistory:
        """What the tracks of the last scan have shown so far (to see why one is flagged,
        or not)."""
        return self._history

    def step(self, tracks: Tracks, frame: Frame, rig: Rig) -> np.ndarray:
        """(T,) bool: which of ``tracks`` look like static false positives."""
        params = self.params
        xy = tracks.x[:, :2]  # (T, 2) odometry frame
        in_view, boxed = camera_evidence(tracks.in_scan_frame()[0], frame.boxes, rig, params)
        order = np.argsort(tracks.ids, kind="stable")  # (T,) ids ascending, for the lookup
        history = self._history.of(tracks.ids[order], xy[order], tracks.stamp_ns)
        moved = np.hypot(*(xy[order] - history.anchor).T) > params.still_radius_m  # (T,)
        self._history = history = TrackHistory(
            ids=history.ids,
            anchor=np.where(moved[:, None], xy[order], history.anchor),
            still_since_ns=np.where(moved, tracks.stamp_ns, history.still_since_ns),
            views=history.views + (in_view[order] & ~boxed[order]),
            boxed=history.boxed | boxed[order],
        )
        still_s = (tracks.stamp_ns - history.still_since_ns) / NS  # (T,)
        flagged = (
            ~history.boxed & (history.views >= params.min_views) & (still_s >= params.min_still_s)
        )
        flags = np.zeros(len(tracks), dtype=bool)
        flags[order] = flagged
        return flags


def camera_evidence(
    xy: np.ndarray, boxes: tuple[CameraBoxes, ...], rig: Rig, params: StaticParams
) -> tuple[np.ndarray, np.ndarray]:
    """For scan-plane points (T, 2): (T,) in the view of a camera whose boxes came with the
    scan, and (T,) inside one of its boxes. Boxes of a camera the rig lacks are ignored."""
    xy = np.reshape(xy, (-1, 2))
    n = len(xy)
    in_view, boxed = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    if not n:
        return in_view, boxed
    floor = -rig.lidar.mounting_height  # z of the ground in the LiDAR frame
    plane, feet, heads = (
        np.concatenate([xy, np.full((n, 1), z)], axis=1)
        for z in (0.0, floor, floor + PERSON_HEIGHT_M)
    )  # (T, 3) each
    for camera_boxes in boxes:
        camera = _camera(rig, camera_boxes.camera)
        if camera is None:
            continue
        uv, seen = camera.project(plane)  # (T, 2), (T,)
        person_px = np.abs(camera.project(feet)[0][:, 1] - camera.project(heads)[0][:, 1])  # (T,)
        in_view |= seen
        strong = camera_boxes.boxes[camera_boxes.scores >= params.box_min_score]  # (M, 4)
        boxed |= seen & _held_by_any(uv, person_px, strong, params)
    return in_view, boxed


def _camera(rig: Rig, name: str) -> CameraModel | None:
    try:
        return rig.camera(name)
    except KeyError:
        return None


def _held_by_any(
    uv: np.ndarray, person_px: np.ndarray, boxes: np.ndarray, params: StaticParams
) -> np.ndarray:
    """(T,) whether pixels (T, 2), of people person_px (T,) tall in the image, fall in any
    box (M, 4) x1 y1 x2 y2 widened by the margin and about as tall as such a person."""
    if not len(boxes):
        return np.zeros(len(uv), dtype=bool)
    margin, ratio = params.box_margin_px, params.box_height_ratio
    u, v, tall = uv[:, :1], uv[:, 1:], person_px[:, None]  # (T, 1)
    x1, y1, x2, y2 = (boxes[None, :, k] for k in range(4))  # (1, M)
    inside = (u >= x1 - margin) & (u <= x2 + margin) & (v >= y1 - margin) & (v <= y2 + margin)
    height = y2 - y1  # (1, M)
    sized = (height * ratio >= tall) & (height <= ratio * tall)  # (T, M)
    return np.asarray((inside & sized).any(axis=1), dtype=bool)
