"""Static false positives: a "person" that never moves and that no camera ever boxes.

Walls, chair and table legs give the detector its most persistent false positives, and
a tracker turns them into long-lived, perfectly still tracks. A real person may stand
still too, but a camera that looks at them boxes them. So a track is flagged when it has
stayed within ``still_radius_m`` of one spot for ``min_still_s`` of sensor time, and in
``min_views`` scans it lay inside the view of a camera whose boxes came with the scan,
yet no box (of score ``box_min_score`` or more, widened by ``box_margin_px``) ever held
it. Once a box held it the track is a person for good; once it moves, its stillness
starts again. Out of every camera's view nothing is known and nothing is flagged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import CameraBoxes, Frame
from common.data.sensors import CameraModel, Rig
from common.perception.tracking.tracker import NS, Tracks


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


@dataclass
class _History:
    """What one track has shown so far."""

    anchor: np.ndarray  # (2,) odometry frame, where its stillness began
    still_since_ns: int
    views: int = 0  # scans in a camera's view (with boxes), never boxed
    boxed: bool = False


class StaticFlagger:
    """Flags the static, never-boxed tracks of one stream; call ``step`` on every scan's
    tracks (the ids it no longer sees are forgotten)."""

    def __init__(self, params: StaticParams | None = None) -> None:
        self.params = StaticParams() if params is None else params
        self._history: dict[int, _History] = {}

    def reset(self) -> None:
        """Forget every track's history (a new sensor stream)."""
        self._history = {}

    def step(self, tracks: Tracks, frame: Frame, rig: Rig) -> np.ndarray:
        """(T,) bool: which of ``tracks`` look like static false positives."""
        params = self.params
        xy_scan = tracks.in_scan_frame()[0]  # (T, 2)
        in_view, boxed = camera_evidence(xy_scan, frame.boxes, rig, params)  # (T,), (T,)
        flags = np.zeros(len(tracks), dtype=bool)
        seen: dict[int, _History] = {}
        for i, track_id in enumerate(tracks.ids.tolist()):
            position = tracks.x[i, :2]
            history = self._history.get(track_id) or _History(position.copy(), tracks.stamp_ns)
            if np.hypot(*(position - history.anchor)) > params.still_radius_m:
                history.anchor, history.still_since_ns = position.copy(), tracks.stamp_ns
            history.boxed |= bool(boxed[i])
            history.views += int(in_view[i] and not boxed[i])
            still_s = (tracks.stamp_ns - history.still_since_ns) / NS
            flags[i] = (
                not history.boxed
                and history.views >= params.min_views
                and still_s >= params.min_still_s
            )
            seen[track_id] = history
        self._history = seen
        return flags


def camera_evidence(
    xy: np.ndarray, boxes: tuple[CameraBoxes, ...], rig: Rig, params: StaticParams
) -> tuple[np.ndarray, np.ndarray]:
    """For scan-plane points (T, 2): (T,) in the view of a camera whose boxes came with the
    scan, and (T,) inside one of its boxes. Boxes of a camera the rig lacks are ignored."""
    points = np.concatenate([np.reshape(xy, (-1, 2)), np.zeros((len(xy), 1))], axis=1)
    in_view = np.zeros(len(points), dtype=bool)
    boxed = np.zeros(len(points), dtype=bool)
    if not len(points):
        return in_view, boxed
    for camera_boxes in boxes:
        camera = _camera(rig, camera_boxes.camera)
        if camera is None:
            continue
        uv, seen = camera.project(points)  # (T, 2), (T,)
        in_view |= seen
        strong = camera_boxes.boxes[camera_boxes.scores >= params.box_min_score]  # (M, 4)
        boxed |= seen & _inside_any(uv, strong, params.box_margin_px)
    return in_view, boxed


def _camera(rig: Rig, name: str) -> CameraModel | None:
    try:
        return rig.camera(name)
    except KeyError:
        return None


def _inside_any(uv: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(T,) whether pixels (T, 2) fall in any box (M, 4) x1 y1 x2 y2 widened by ``margin``."""
    if not len(boxes):
        return np.zeros(len(uv), dtype=bool)
    u, v = uv[:, :1], uv[:, 1:]  # (T, 1)
    x1, y1, x2, y2 = (boxes[None, :, k] for k in range(4))  # (1, M)
    inside = (u >= x1 - margin) & (u <= x2 + margin) & (v >= y1 - margin) & (v <= y2 + margin)
    return np.asarray(inside.any(axis=1), dtype=bool)
