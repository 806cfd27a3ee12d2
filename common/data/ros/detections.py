"""People found in a scan as the messages ROS 2 navigation and RViz read.

- ``geometry_msgs/PoseArray``: what dr_spaam_ros publishes (position only, identity
  orientation), so its users switch by changing one topic name;
- ``visualization_msgs/MarkerArray``: a cylinder per person (alpha from the score) plus a
  DELETEALL first, so people who left do not linger in RViz;
- ``vision_msgs/Detection3DArray``: class ``person``, the score, and the model version in
  each detection's ``id`` (``v12``).

All in the scan's ``frame_id`` and stamp, on the ground at the scan plane's height 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.data.ros.markers import ADD, CYLINDER, DELETEALL, marker
from common.data.ros.messages import (
    DETECTION_3D_ARRAY,
    MARKER_ARRAY,
    POSE_ARRAY,
    RosTypes,
    header,
)
from common.data.ros.scans import identity_pose

PERSON_RADIUS_M = 0.25  # the marker's and the 3D box's footprint
PERSON_HEIGHT_M = 1.7
MARKER_NAMESPACE = "rangeteach_people"


def pose_array(types: RosTypes, stamp_ns: int, frame_id: str, xy: np.ndarray) -> Any:
    """People (D, 2) in the scan frame as a PoseArray."""
    poses = [identity_pose(types, x, y) for x, y in np.asarray(xy, dtype=float).reshape(-1, 2)]
    return types.cls(POSE_ARRAY)(header=header(types, stamp_ns, frame_id), poses=poses)


def marker_array(
    types: RosTypes, stamp_ns: int, frame_id: str, xy: np.ndarray, scores: np.ndarray
) -> Any:
    """People (D, 2) with scores (D,) as cylinders; the first marker clears the previous scan's."""
    cls = types.cls
    hdr = header(types, stamp_ns, frame_id)
    markers = [_marker(types, hdr, 0, DELETEALL, identity_pose(types), 0.0)]
    for i, ((x, y), score) in enumerate(zip(np.reshape(xy, (-1, 2)), scores, strict=True)):
        pose = identity_pose(types, float(x), float(y), PERSON_HEIGHT_M / 2.0)
        markers.append(_marker(types, hdr, i + 1, ADD, pose, float(score)))
    return cls(MARKER_ARRAY)(markers=markers)


def _marker(types: RosTypes, hdr: Any, marker_id: int, action: int, pose: Any, alpha: float) -> Any:
    return marker(
        types,
        hdr,
        namespace=MARKER_NAMESPACE,
        marker_id=marker_id,
        kind=CYLINDER,
        action=action,
        pose=pose,
        scale=(2 * PERSON_RADIUS_M, 2 * PERSON_RADIUS_M, PERSON_HEIGHT_M),
        color=(1.0, 0.4, 0.0, max(alpha, 0.1)),
    )


def detection_3d_array(
    types: RosTypes,
    stamp_ns: int,
    frame_id: str,
    xy: np.ndarray,
    scores: np.ndarray,
    model_version: int | None,
) -> Any:
    """People (D, 2) with scores (D,) as Detection3Ds of class ``person``."""
    cls = types.cls
    hdr = header(types, stamp_ns, frame_id)
    version = "" if model_version is None else f"v{model_version}"
    detections = []
    for (x, y), score in zip(np.reshape(xy, (-1, 2)), scores, strict=True):
        pose = identity_pose(types, float(x), float(y), PERSON_HEIGHT_M / 2.0)
        hypothesis = cls("vision_msgs/msg/ObjectHypothesisWithPose")(
            hypothesis=cls("vision_msgs/msg/ObjectHypothesis")(
                class_id="person", score=float(score)
            ),
            pose=cls("geometry_msgs/msg/PoseWithCovariance")(
                pose=pose, covariance=np.zeros(36, dtype=np.float64)
            ),
        )
        bbox = cls("vision_msgs/msg/BoundingBox3D")(
            center=pose,
            size=cls("geometry_msgs/msg/Vector3")(
                x=2 * PERSON_RADIUS_M, y=2 * PERSON_RADIUS_M, z=PERSON_HEIGHT_M
            ),
        )
        detections.append(
            cls("vision_msgs/msg/Detection3D")(
                header=hdr, results=[hypothesis], bbox=bbox, id=version
            )
        )
    return cls(DETECTION_3D_ARRAY)(header=hdr, detections=detections)
