"""Which topics of a ROS recording are the scan, the cameras and the odometry.

``TopicMapping`` holds every default; ``add_topic_arguments`` adds its command-line flags to
a parser and ``topic_overrides`` / ``mapping_from_args`` read them back, so every entry
point that reads a bag (``edge-agent``, ``trainer-service``, ``rangeteach train|eval``)
spells them the same way:

- ``--scan-topic /scan``: the LaserScan topic;
- ``--camera NAME=DETECTIONS_TOPIC[:CAMERA_INFO_TOPIC]`` (repeatable): a camera, its
  Detection2DArray topic and its CameraInfo topic (default: ``camera_info`` beside the
  detections topic). None given: every Detection2DArray topic of the recording is a camera,
  named after the namespace it sits in (``/camera/front/detections`` -> ``front``);
- ``--odom-topic /odom``; ``--calibration YAML`` (wins over CameraInfo and ``/tf_static``);
- ``--mounting-height M`` (default: the scan frame's height above ``base_footprint`` in
  ``/tf_static``, else 0.5 m, logged); ``--person-class ...`` (default ``person pedestrian
  0``); ``--boxes-rectified`` (boxes are in the rectified image's pixels);
- ``--max-latency S`` (default 1 s): how long after its stamp a message may be recorded
  (an image detector's boxes arrive late); frames are final only that long after.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.data.ros.scans import PERSON_CLASSES

_FROZEN = ConfigDict(frozen=True, extra="forbid")
CAMERA_INFO_NAME = "camera_info"
_UNNAMEABLE = re.compile(r"[^A-Za-z0-9_\-]")


def absolute_topic(topic: str) -> str:
    """A bag records fully qualified names: ``scan`` (as a ROS 2 node's setting says it) is
    ``/scan`` there."""
    return "/" + topic.strip().lstrip("/")


class CameraTopics(BaseModel):
    """One camera of a recording: its name in the rig and where its messages are."""

    model_config = _FROZEN

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    detections: str = Field(min_length=1, description="vision_msgs/Detection2DArray topic")
    camera_info: str | None = Field(
        default=None, description="sensor_msgs/CameraInfo topic; None: camera_info beside it"
    )

    @field_validator("detections", "camera_info")
    @classmethod
    def _absolute(cls, topic: str | None) -> str | None:
        return None if topic is None else absolute_topic(topic)

    def info_topic(self) -> str:
        return self.camera_info or sibling_topic(self.detections, CAMERA_INFO_NAME)


class TopicMapping(BaseModel):
    """How a ROS recording's topics become rangeteach frames; every default is here."""

    model_config = _FROZEN

    scan_topic: str = "/scan"
    cameras: tuple[CameraTopics, ...] = Field(
        default=(), description="(): every Detection2DArray topic, named by its namespace"
    )
    odom_topic: str = "/odom"
    tf_static_topic: str = "/tf_static"
    calibration: Path | None = Field(default=None, description="YAML; wins over the bag's")
    mounting_height: float | None = Field(
        default=None, gt=0.0, le=3.0, description="m; None: from /tf_static, else 0.5"
    )
    person_classes: tuple[str, ...] = Field(default=PERSON_CLASSES, min_length=1)
    boxes_rectified: bool = False
    max_latency_s: float = Field(default=1.0, ge=0.0, le=60.0)

    @field_validator("scan_topic", "odom_topic", "tf_static_topic")
    @classmethod
    def _absolute(cls, topic: str) -> str:
        return absolute_topic(topic)

    @model_validator(mode="after")
    def _unique_cameras(self) -> Self:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        return self


def sibling_topic(topic: str, name: str) -> str:
    """``/camera/front/detections`` -> ``/camera/front/NAME``."""
    parent = topic.rstrip("/").rsplit("/", 1)[0]
    return f"{parent}/{name}"


def camera_name_of(topic: str) -> str:
    """The camera a detections topic belongs to: the namespace it sits in, or the topic."""
    parts = [p for p in topic.split("/") if p]
    name = parts[-2] if len(parts) >= 2 else (parts[-1] if parts else "camera")
    return _UNNAMEABLE.sub("_", name)


def topic_as_name(topic: str) -> str:
    """A whole topic as a camera name: ``/a/front/detections`` -> ``a_front_detections``."""
    return _UNNAMEABLE.sub("_", topic.strip("/")) or "camera"


def parse_camera(text: str) -> CameraTopics:
    """``NAME=DETECTIONS_TOPIC[:CAMERA_INFO_TOPIC]`` (ValueError says what is wrong)."""
    name, sep, topics = text.partition("=")
    if not sep or not name or not topics:
        raise ValueError(f"--camera {text!r}: expected NAME=DETECTIONS_TOPIC[:CAMERA_INFO_TOPIC]")
    detections, _, info = topics.partition(":")
    return CameraTopics(name=name, detections=detections, camera_info=info or None)


def _camera_argument(text: str) -> CameraTopics:
    try:
        return parse_camera(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def add_topic_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of a ``TopicMapping`` (for ROS recordings; rangeteach's MCAP ignores them)."""
    group = parser.add_argument_group("ROS recordings (rosbag2, ROS 1 bags)")
    group.add_argument("--scan-topic", help="sensor_msgs/LaserScan topic (default /scan)")
    group.add_argument(
        "--camera",
        type=_camera_argument,
        action="append",
        metavar="NAME=DETECTIONS[:CAMERA_INFO]",
        help="a camera's Detection2DArray (and CameraInfo) topic; repeatable "
        "(default: every Detection2DArray topic, named by its namespace)",
    )
    group.add_argument("--odom-topic", help="nav_msgs/Odometry topic (default /odom)")
    group.add_argument("--calibration", type=Path, help="calibration YAML (wins over the bag's)")
    group.add_argument(
        "--mounting-height",
        type=float,
        help="scan plane above ground, m (default: the scan frame above base_footprint in "
        "/tf_static, else 0.5)",
    )
    group.add_argument(
        "--person-class", nargs="+", help="class ids that are people (default person pedestrian 0)"
    )
    group.add_argument(
        "--boxes-rectified",
        action="store_true",
        default=None,
        help="boxes are in the rectified image (CameraInfo P), not the raw one",
    )
    group.add_argument(
        "--max-latency",
        type=float,
        help="s a message may be recorded after its stamp (default 1.0; boxes arrive late)",
    )


def topic_overrides(args: argparse.Namespace, prefix: str = "") -> dict[str, Any]:
    """The flags given, as dotted ``TopicMapping`` fields under ``prefix`` (None: not given)."""
    cameras = None if args.camera is None else [c.model_dump() for c in args.camera]
    given: dict[str, Any] = {
        "scan_topic": args.scan_topic,
        "cameras": cameras,
        "odom_topic": args.odom_topic,
        "calibration": args.calibration,
        "mounting_height": args.mounting_height,
        "person_classes": args.person_class,
        "boxes_rectified": args.boxes_rectified,
        "max_latency_s": args.max_latency,
    }
    return {f"{prefix}{key}": value for key, value in given.items()}


def mapping_from_args(args: argparse.Namespace) -> TopicMapping:
    """A ``TopicMapping`` of the defaults and the flags given (ValidationError if invalid)."""
    given = {k: v for k, v in topic_overrides(args).items() if v is not None}
    return TopicMapping.model_validate(given)
