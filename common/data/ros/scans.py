"""sensor_msgs/LaserScan, vision_msgs/Detection2DArray and nav_msgs/Odometry <-> frames.

Decoding checks what a garbage or foreign message could break downstream (a scan without
beams, a non-finite geometry, boxes without area) and raises ``RosMessageError`` with the
reason; ranges stay as the driver reported them (NaN, inf, 0 mean no return).
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from common.data.frame import CameraBoxes, Odometry, Scan
from common.data.ros.messages import (
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    ODOMETRY,
    RosMessageError,
    RosTypes,
    header,
    stamp_ns,
)

# What an image detector's person class is called: vision_msgs carries class ids as
# strings, detectors trained on COCO send its index 0.
PERSON_CLASSES = ("person", "pedestrian", "0")


def scan_from_laser_scan(msg: Any) -> Scan:
    """A LaserScan as a Scan; a negative angle increment is turned into ascending beams."""
    ranges = np.asarray(msg.ranges, dtype=np.float32)  # (N,)
    increment = float(msg.angle_increment)
    angle_min = float(msg.angle_min)
    limits = (angle_min, increment, float(msg.range_min), float(msg.range_max))
    if len(ranges) == 0:
        raise RosMessageError("LaserScan without ranges")
    if not all(np.isfinite(limits)) or increment == 0.0:
        raise RosMessageError(f"LaserScan geometry not usable: min/increment/range {limits}")
    if increment < 0:
        # A scanner mounted upside down or spinning clockwise: same beams, other order.
        ranges = ranges[::-1].copy()
        angle_min = angle_min + increment * (len(ranges) - 1)
        increment = -increment
    return Scan(
        stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        angle_min=angle_min,
        angle_increment=increment,
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        ranges=ranges,
    )


def laser_scan(types: RosTypes, scan: Scan, scan_time_s: float = 0.0) -> Any:
    """A Scan as a LaserScan (no intensities; ``time_increment`` unknown, so 0)."""
    n = len(scan.ranges)
    return types.cls(LASER_SCAN)(
        header=header(types, scan.stamp_ns, scan.frame_id),
        angle_min=scan.angle_min,
        angle_max=scan.angle_min + (n - 1) * scan.angle_increment,
        angle_increment=scan.angle_increment,
        time_increment=0.0,
        scan_time=scan_time_s,
        range_min=scan.range_min,
        range_max=scan.range_max,
        ranges=np.asarray(scan.ranges, dtype=np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


def boxes_from_detections(
    msg: Any, camera: str, classes: Collection[str] = PERSON_CLASSES
) -> CameraBoxes:
    """The person boxes of a Detection2DArray, each scored by its best person hypothesis.

    A rotated box (``theta`` != 0) becomes its axis-aligned extent; detections with no
    person hypothesis are left out.
    """
    corners: list[tuple[float, float, float, float]] = []
    scores: list[float] = []
    for detection in msg.detections:
        person = [score for class_id, score in _hypotheses(detection) if class_id in classes]
        if not person:
            continue
        box = detection.bbox
        cx, cy = _centre(box.center)
        half_w, half_h = _axis_aligned_half_extent(box.size_x, box.size_y, box.center.theta)
        corners.append((cx - half_w, cy - half_h, cx + half_w, cy + half_h))
        scores.append(max(person))
    boxes = np.array(corners, dtype=np.float32).reshape(-1, 4)  # (M, 4)
    score_array = np.array(scores, dtype=np.float32)  # (M,)
    if not (np.all(np.isfinite(boxes)) and np.all(np.isfinite(score_array))):
        raise RosMessageError(f"camera {camera!r}: non-finite box or score")
    if np.any(boxes[:, 2] <= boxes[:, 0]) or np.any(boxes[:, 3] <= boxes[:, 1]):
        raise RosMessageError(f"camera {camera!r}: a box without area")
    return CameraBoxes(
        stamp_ns=stamp_ns(msg.header.stamp),
        camera=camera,
        boxes=boxes,
        scores=np.clip(score_array, 0.0, 1.0),
    )


def _hypotheses(detection: Any) -> list[tuple[str, float]]:
    """(class id, score) of each result: vision_msgs >= 3 nests them in ``hypothesis``; the
    ROS 1 releases before it carry ``id`` (an integer in the oldest) and ``score`` directly."""
    found = []
    for result in detection.results:
        hypothesis = getattr(result, "hypothesis", result)
        class_id = getattr(hypothesis, "class_id", None)
        if class_id is None:
            class_id = getattr(hypothesis, "id", "")
        found.append((str(class_id), float(hypothesis.score)))
    return found


def _centre(center: Any) -> tuple[float, float]:
    # vision_msgs >= 3: a vision_msgs/Pose2D with a position; before: a geometry_msgs/Pose2D.
    position = getattr(center, "position", center)
    return float(position.x), float(position.y)


def _axis_aligned_half_extent(size_x: float, size_y: float, theta: float) -> tuple[float, float]:
    c, s = abs(np.cos(theta)), abs(np.sin(theta))
    return 0.5 * float(size_x * c + size_y * s), 0.5 * float(size_x * s + size_y * c)


def detections_2d(types: RosTypes, boxes: CameraBoxes, frame_id: str) -> Any:
    """CameraBoxes as a Detection2DArray of class ``person`` in the camera's frame."""
    cls = types.cls
    detections = []
    for i, (box, score) in enumerate(zip(boxes.boxes, boxes.scores, strict=True)):
        x1, y1, x2, y2 = (float(v) for v in box)
        hypothesis = cls("vision_msgs/msg/ObjectHypothesisWithPose")(
            hypothesis=cls("vision_msgs/msg/ObjectHypothesis")(
                class_id="person", score=float(score)
            ),
            pose=_identity_pose_with_covariance(types),
        )
        bbox = cls("vision_msgs/msg/BoundingBox2D")(
            center=cls("vision_msgs/msg/Pose2D")(
                position=cls("vision_msgs/msg/Point2D")(x=0.5 * (x1 + x2), y=0.5 * (y1 + y2)),
                theta=0.0,
            ),
            size_x=x2 - x1,
            size_y=y2 - y1,
        )
        detections.append(
            cls("vision_msgs/msg/Detection2D")(
                header=header(types, boxes.stamp_ns, frame_id),
                results=[hypothesis],
                bbox=bbox,
                id=str(i),
            )
        )
    return cls(DETECTION_2D_ARRAY)(
        header=header(types, boxes.stamp_ns, frame_id), detections=detections
    )


def _identity_pose_with_covariance(types: RosTypes) -> Any:
    cls = types.cls
    return cls("geometry_msgs/msg/PoseWithCovariance")(
        pose=identity_pose(types), covariance=np.zeros(36, dtype=np.float64)
    )


def identity_pose(
    types: RosTypes, x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0
) -> Any:
    """A geometry_msgs/Pose at (x, y, z) turned by ``yaw`` about z."""
    cls = types.cls
    return cls("geometry_msgs/msg/Pose")(
        position=cls("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=float(z)),
        orientation=cls("geometry_msgs/msg/Quaternion")(
            x=0.0, y=0.0, z=float(np.sin(yaw / 2.0)), w=float(np.cos(yaw / 2.0))
        ),
    )


def odometry_from_msg(msg: Any) -> Odometry:
    """nav_msgs/Odometry (pose in ``odom``, twist in the child frame) as planar odometry."""
    q = msg.pose.pose.orientation
    yaw = float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))
    odometry = Odometry(
        stamp_ns=stamp_ns(msg.header.stamp),
        x=float(msg.pose.pose.position.x),
        y=float(msg.pose.pose.position.y),
        yaw=yaw,
        vx=float(msg.twist.twist.linear.x),
        wz=float(msg.twist.twist.angular.z),
    )
    if not np.all(np.isfinite([odometry.x, odometry.y, odometry.yaw, odometry.vx, odometry.wz])):
        raise RosMessageError("Odometry with non-finite pose or twist")
    return odometry


def odometry_msg(
    types: RosTypes, odometry: Odometry, frame_id: str = "odom", child: str = "base_link"
) -> Any:
    cls = types.cls
    twist = cls("geometry_msgs/msg/Twist")(
        linear=cls("geometry_msgs/msg/Vector3")(x=odometry.vx, y=0.0, z=0.0),
        angular=cls("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=odometry.wz),
    )
    return cls(ODOMETRY)(
        header=header(types, odometry.stamp_ns, frame_id),
        child_frame_id=child,
        pose=cls("geometry_msgs/msg/PoseWithCovariance")(
            pose=identity_pose(types, odometry.x, odometry.y, 0.0, odometry.yaw),
            covariance=np.zeros(36, dtype=np.float64),
        ),
        twist=cls("geometry_msgs/msg/TwistWithCovariance")(
            twist=twist, covariance=np.zeros(36, dtype=np.float64)
        ),
    )
