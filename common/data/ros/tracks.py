"""People tracks as the messages ROS 2 navigation and RViz read.

- ``people_msgs/People``: what social navigation layers subscribe to (the ROS 1
  leg_tracker published it): per person the track id as ``name``, position, ground velocity
  (the robot's own motion taken out), the track's score as ``reliability``, and tags
  ``state`` (confirmed, lost) and ``static`` (true: flagged as a static false positive);
- ``visualization_msgs/MarkerArray``: a DELETEALL, then per track a cylinder, a velocity
  arrow (one second of motion) and its id as text, all with marker ids from the track id
  so RViz keeps a person's colour.

All in the scan's ``frame_id`` and stamp, on the ground at the scan plane's height 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from common.data.ros.detections import PERSON_HEIGHT_M, PERSON_RADIUS_M
from common.data.ros.markers import (
    ADD,
    ARROW,
    CYLINDER,
    DELETEALL,
    TEXT_VIEW_FACING,
    Rgba,
    marker,
)
from common.data.ros.messages import MARKER_ARRAY, PEOPLE, RosTypes, header
from common.data.ros.scans import identity_pose

TRACK_NAMESPACE = "rangeteach_tracks"
ARROW_SECONDS = 1.0  # an arrow shows where the person will be this much later
_LOST_ALPHA = 0.3
_STATIC_COLOR: Rgba = (0.5, 0.5, 0.5, 0.6)


def people(
    types: RosTypes,
    stamp_ns: int,
    frame_id: str,
    ids: np.ndarray,
    xy: np.ndarray,
    velocity: np.ndarray,
    scores: np.ndarray,
    states: Sequence[str],
    static: np.ndarray,
) -> Any:
    """Tracks ids (T,), positions (T, 2), ground velocities (T, 2), scores (T,), states (T,)
    and static flags (T,) as a people_msgs/People."""
    cls = types.cls
    point, person = cls("geometry_msgs/msg/Point"), cls("people_msgs/msg/Person")
    persons = [
        person(
            name=str(track_id),
            position=point(x=float(x), y=float(y), z=0.0),
            velocity=point(x=float(vx), y=float(vy), z=0.0),
            reliability=float(score),
            tagnames=["state", "static"],
            tags=[state, "true" if flagged else "false"],
        )
        for track_id, (x, y), (vx, vy), score, state, flagged in zip(
            np.ravel(ids).tolist(),
            np.reshape(xy, (-1, 2)).tolist(),
            np.reshape(velocity, (-1, 2)).tolist(),
            np.ravel(scores).tolist(),
            states,
            np.ravel(static).tolist(),
            strict=True,
        )
    ]
    return cls(PEOPLE)(header=header(types, stamp_ns, frame_id), people=persons)


def track_markers(
    types: RosTypes,
    stamp_ns: int,
    frame_id: str,
    ids: np.ndarray,
    xy: np.ndarray,
    velocity: np.ndarray,
    states: Sequence[str],
    static: np.ndarray,
) -> Any:
    """A DELETEALL, then per track (T,) a cylinder (id 3k), a velocity arrow (3k + 1) and
    its id as text (3k + 2), k the track id."""
    hdr = header(types, stamp_ns, frame_id)
    markers = [
        marker(
            types,
            hdr,
            namespace=TRACK_NAMESPACE,
            marker_id=0,
            kind=CYLINDER,
            action=DELETEALL,
            pose=identity_pose(types),
            scale=(0.0, 0.0, 0.0),
            color=(0.0, 0.0, 0.0, 0.0),
        )
    ]
    for track_id, (x, y), (vx, vy), state, flagged in zip(
        np.ravel(ids).tolist(),
        np.reshape(xy, (-1, 2)).tolist(),
        np.reshape(velocity, (-1, 2)).tolist(),
        states,
        np.ravel(static).tolist(),
        strict=True,
    ):
        color = _STATIC_COLOR if flagged else track_color(track_id, lost=state == "lost")
        markers += _track_markers(types, hdr, track_id, (x, y), (vx, vy), color)
    return types.cls(MARKER_ARRAY)(markers=markers)


def track_color(track_id: int, *, lost: bool = False) -> Rgba:
    """A colour per track id (golden-ratio hues: neighbours' ids look apart)."""
    hue = (track_id * 0.618033988749895) % 1.0
    r, g, b = (float(np.clip(abs(hue * 6.0 - k) - 1.0, 0.0, 1.0)) for k in (3.0, 2.0, 4.0))
    return (r, 1.0 - g, 1.0 - b, _LOST_ALPHA if lost else 0.9)


def _track_markers(
    types: RosTypes,
    hdr: Any,
    track_id: int,
    xy: tuple[float, float],
    velocity: tuple[float, float],
    color: Rgba,
) -> list[Any]:
    x, y = xy
    vx, vy = velocity
    mid = PERSON_HEIGHT_M / 2.0
    return [
        marker(
            types,
            hdr,
            marker_id=3 * track_id,
            kind=CYLINDER,
            pose=identity_pose(types, x, y, mid),
            scale=(2 * PERSON_RADIUS_M, 2 * PERSON_RADIUS_M, PERSON_HEIGHT_M),
            namespace=TRACK_NAMESPACE,
            action=ADD,
            color=color,
        ),
        marker(
            types,
            hdr,
            marker_id=3 * track_id + 1,
            kind=ARROW,
            pose=identity_pose(types),
            scale=(0.05, 0.1, 0.1),  # shaft diameter, head diameter, head length
            points=[(x, y, mid), (x + ARROW_SECONDS * vx, y + ARROW_SECONDS * vy, mid)],
            namespace=TRACK_NAMESPACE,
            action=ADD,
            color=color,
        ),
        marker(
            types,
            hdr,
            marker_id=3 * track_id + 2,
            kind=TEXT_VIEW_FACING,
            pose=identity_pose(types, x, y, PERSON_HEIGHT_M + 0.2),
            scale=(0.0, 0.0, 0.3),  # text height
            text=str(track_id),
            namespace=TRACK_NAMESPACE,
            action=ADD,
            color=color,
        ),
    ]
