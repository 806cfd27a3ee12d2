"""The edge's detections on the robot's ROS 2 graph, beside its own Zenoh messages.

Three topics (``Ros2Outputs``), all in the scan's ``frame_id`` and stamp so that RViz and
a navigation stack place them with the robot's TF: ``PoseArray`` (dr_spaam_ros's output),
``MarkerArray`` (RViz) and ``Detection3DArray`` (scores and the model version). People
scored below ``min_score`` are left out of all three.
"""

from __future__ import annotations

import numpy as np

from common.data.ros.detections import detection_3d_array, marker_array, pose_array
from common.data.ros.messages import DETECTION_3D_ARRAY, MARKER_ARRAY, POSE_ARRAY
from common.wire.rmw_zenoh import RosNode
from edge.config import Ros2Outputs


class RosOutputs:
    """Publishers of the three topics on ``node`` (declared at construction)."""

    def __init__(self, node: RosNode, config: Ros2Outputs) -> None:
        self._types = node.types
        self._min_score = config.min_score
        self._poses = node.publisher(config.poses_topic, POSE_ARRAY)
        self._markers = node.publisher(config.markers_topic, MARKER_ARRAY)
        self._detections = node.publisher(config.detections_topic, DETECTION_3D_ARRAY)

    def publish(
        self,
        stamp_ns: int,
        frame_id: str,
        xy: np.ndarray,
        scores: np.ndarray,
        model_version: int | None,
    ) -> None:
        """People (D, 2) in the scan frame with scores (D,), from the model ``model_version``."""
        keep = np.asarray(scores) >= self._min_score  # (D,)
        xy, scores = np.asarray(xy)[keep], np.asarray(scores)[keep]
        types = self._types
        self._poses.publish(pose_array(types, stamp_ns, frame_id, xy))
        self._markers.publish(marker_array(types, stamp_ns, frame_id, xy, scores))
        self._detections.publish(
            detection_3d_array(types, stamp_ns, frame_id, xy, scores, model_version)
        )
