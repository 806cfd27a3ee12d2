"""The edge's detections and tracks on the robot's ROS 2 graph, beside its own Zenoh messages.

Detections on three topics, all in the scan's ``frame_id`` and stamp so that RViz and a
navigation stack place them with the robot's TF: ``PoseArray`` (dr_spaam_ros's output),
``MarkerArray`` (RViz) and ``Detection3DArray`` (scores and the model version). People
scored below ``min_score`` are left out of all three.

Tracks (when tracking is on) on two more: ``people_msgs/People`` (ids, positions, ground
velocities; what social navigation layers read) and a ``MarkerArray`` with ids and velocity
arrows; confirmed and lost tracks only (tentative ones may be noise), and without the
static ones when ``tracking.suppress_static``.
"""

from __future__ import annotations

import numpy as np

from common.data.ros.detections import detection_3d_array, marker_array, pose_array
from common.data.ros.messages import DETECTION_3D_ARRAY, MARKER_ARRAY, PEOPLE, POSE_ARRAY
from common.data.ros.tracks import people, track_markers
from common.wire.messages import TracksMsg
from common.wire.rmw_zenoh import RosNode
from edge.config import Ros2Outputs
from edge.tracking import reported


class RosOutputs:
    """Publishers of the detection topics, and of the track topics when ``tracks``, on
    ``node`` (declared at construction)."""

    def __init__(self, node: RosNode, config: Ros2Outputs, *, tracks: bool = False) -> None:
        self._types = node.types
        self._min_score = config.min_score
        self._poses = node.publisher(config.poses_topic, POSE_ARRAY)
        self._markers = node.publisher(config.markers_topic, MARKER_ARRAY)
        self._detections = node.publisher(config.detections_topic, DETECTION_3D_ARRAY)
        self._people = node.publisher(config.people_topic, PEOPLE) if tracks else None
        self._track_markers = (
            node.publisher(config.track_markers_topic, MARKER_ARRAY) if tracks else None
        )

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

    def publish_tracks(self, message: TracksMsg, *, suppress_static: bool) -> None:
        """A scan's tracks as People and track markers (nothing if tracks are off)."""
        if self._people is None or self._track_markers is None:
            return
        shown = reported(message, suppress_static=suppress_static)  # (T,)
        states = [s for s, keep in zip(message.states, shown, strict=True) if keep]
        ids, xy, velocity = message.ids[shown], message.xy[shown], message.velocity[shown]
        static, types = message.static[shown], self._types
        stamp, frame = message.stamp_ns, message.frame_id
        self._people.publish(
            people(types, stamp, frame, ids, xy, velocity, message.scores[shown], states, static)
        )
        self._track_markers.publish(
            track_markers(types, stamp, frame, ids, xy, velocity, states, static)
        )
