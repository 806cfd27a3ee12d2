"""A ROS 2 robot emulated with plain Zenoh and rosbags CDR, as rmw_zenoh puts it on the wire.

It publishes what a real robot's drivers publish: ``/scan`` (LaserScan), per camera a
Detection2DArray (after the image detector's latency) and a latched CameraInfo, and a
latched ``/tf_static`` with ``base_footprint -> laser -> <camera>_optical``; every message
with rmw_zenoh's attachment, every endpoint with its liveliness token (``RosNode``).
The sensor data is the simulator's (``SequenceSimulator`` records, in stamp order).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import zenoh

from common.data.frame import CameraBoxes, Scan
from common.data.geometry import Transform
from common.data.ros.calibration import camera_info, tf_message
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    TF_MESSAGE,
    RosDistro,
    RosTypes,
)
from common.data.ros.scans import detections_2d, laser_scan
from common.data.sensors import FisheyeCamera, PinholeCamera
from common.sim.scenarios import Preset
from common.sim.simulation import NS, Record, ScanRecord, SequenceSimulator, record_stamp
from common.wire.rmw_zenoh import RosNode, RosPublisher
from edge.config import Ros2Camera

GROUND_FRAME = "base_footprint"
DETECTOR_LATENCY_S = 0.06  # the image detector's boxes leave this long after their stamp


def optical_frame(camera: str) -> str:
    return f"{camera}_optical"


def ros2_cameras(preset: Preset, *, with_info: bool = True) -> tuple[Ros2Camera, ...]:
    """The edge's camera settings that match this robot's topics."""
    return tuple(
        Ros2Camera(
            name=c.name,
            detections_topic=f"{c.name}/detections",
            camera_info_topic=f"{c.name}/camera_info" if with_info else None,
        )
        for c in preset.rig.cameras
    )


@dataclass
class EmulatedRobot:
    """The robot's node on ``session``; ``start`` plays a simulated sequence in a thread."""

    session: zenoh.Session
    preset: Preset
    distro: RosDistro = "jazzy"
    namespace: str = ""
    domain_id: int = 0
    publish_tf: bool = True
    speed: float = 1.0
    scans_published: list[Scan] = field(default_factory=list)
    boxes_published: list[CameraBoxes] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.types = RosTypes(self.distro)
        self.node = RosNode(
            self.session,
            self.types,
            domain_id=self.domain_id,
            namespace=self.namespace,
            name="robot_drivers",
        )
        self._scan = self.node.publisher("scan", LASER_SCAN)
        self._boxes: dict[str, RosPublisher] = {}
        self._raw: dict[tuple[str, str], RosPublisher] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        for camera in self.preset.rig.cameras:
            self._boxes[camera.name] = self.node.publisher(
                f"{camera.name}/detections", DETECTION_2D_ARRAY
            )
            if isinstance(camera, PinholeCamera | FisheyeCamera):
                info = self.node.publisher(f"{camera.name}/camera_info", CAMERA_INFO, latched=True)
                info.publish(camera_info(self.types, camera, 0, optical_frame(camera.name)))
        if self.publish_tf:
            tf = self.node.publisher("/tf_static", TF_MESSAGE, latched=True)
            tf.publish(tf_message(self.types, 0, self.static_transforms()))

    def static_transforms(self) -> list[tuple[str, str, Transform]]:
        """(parent, child, T_parent_child) of the robot's description."""
        lidar = self.preset.rig.lidar
        transforms = [
            (GROUND_FRAME, lidar.frame_id, Transform.from_xyz_rpy(z=lidar.mounting_height))
        ]
        for camera in self.preset.rig.cameras:
            T_laser_optical = camera.transform.inverse()
            transforms.append((lidar.frame_id, optical_frame(camera.name), T_laser_optical))
        return transforms

    def start(self, seconds: float, seed: int = 1) -> None:
        records = SequenceSimulator(self.preset, seed).run(seconds)
        self._thread = threading.Thread(target=self._play, args=(records,), daemon=True)
        self._thread.start()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def close(self) -> None:
        self._stop.set()
        self.join()
        self.node.close()

    def put_raw(self, topic: str, msgtype: str, payload: bytes) -> None:
        """Garbage (or anything) on one of the robot's topics, with a valid attachment."""
        publisher = self._raw.get((topic, msgtype))
        if publisher is None:
            publisher = self._raw[topic, msgtype] = self.node.publisher(topic, msgtype)
        publisher.put(payload)

    def _play(self, records: Iterable[Record]) -> None:
        held: list[CameraBoxes] = []  # boxes waiting out the detector's latency
        started, first = time.monotonic(), None
        for record in records:
            stamp = record_stamp(record)
            first = stamp if first is None else first
            due = started + (stamp - first) / NS / self.speed
            while held and held[0].stamp_ns + DETECTOR_LATENCY_S * NS <= stamp:
                self._publish_boxes(held.pop(0))
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            if isinstance(record, ScanRecord):
                scan_time = 1.0 / self.preset.rig.lidar.rate_hz
                self._scan.publish(laser_scan(self.types, record.scan, scan_time))
                self.scans_published.append(record.scan)
            else:
                held.append(record)
        for boxes in held:
            self._publish_boxes(boxes)

    def _publish_boxes(self, boxes: CameraBoxes) -> None:
        message = detections_2d(self.types, boxes, optical_frame(boxes.camera))
        self._boxes[boxes.camera].publish(message)
        self.boxes_published.append(boxes)
