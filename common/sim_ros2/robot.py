"""The simulated robot as a ROS 2 robot: what its drivers would publish, over rmw_zenoh.

Topics (relative names inside the robot's namespace; ``/tf_static`` is absolute):

- ``scan`` (sensor_msgs/LaserScan) at the LiDAR's rate;
- per camera ``<camera>/detections`` (vision_msgs/Detection2DArray), published the image
  detector's latency after the frame's stamp, and ``<camera>/camera_info``
  (sensor_msgs/CameraInfo, latched) for pinhole and fisheye cameras (a cylindrical
  panorama has no CameraInfo: give the edge a calibration YAML);
- ``/tf_static`` (latched): ``base_footprint -> <lidar frame> -> <camera>_optical``;
- ``odom`` (nav_msgs/Odometry) with every scan;
- with ``truth_robot``, the simulator's ground truth of every scan as ``SimTruthMsg`` on
  ``rt/sim/{truth_robot}/truth``: a rangeteach key, not a ROS topic, so nothing that
  reads the robot's ROS topics (the edge) can carry it; the trainer takes it with
  ``sim_truth`` (the demo).

Every message carries rmw_zenoh's attachment and every endpoint its liveliness token
(``common.wire.rmw_zenoh``), so the edge meets it as it meets a real robot. Stamps are the
simulator's clock (sequence after sequence on one increasing clock), paced ``speed`` times
faster than real time.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import replace

import zenoh

from common.data.frame import CameraBoxes
from common.data.geometry import Transform
from common.data.ros.calibration import camera_info, tf_message
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    ODOMETRY,
    TF_MESSAGE,
    RosDistro,
    RosTypes,
)
from common.data.ros.scans import detections_2d, laser_scan, odometry_msg
from common.data.sensors import FisheyeCamera, PinholeCamera
from common.sim.scenarios import Preset
from common.sim.simulation import (
    NS,
    Record,
    ScanRecord,
    SequenceSimulator,
    record_stamp,
    sequence_durations,
)
from common.wire import bus, keys
from common.wire.messages import SimTruthMsg
from common.wire.rmw_zenoh import RosNode, RosPublisher

GROUND_FRAME = "base_footprint"
ODOM_FRAME = "odom"
DETECTOR_LATENCY_S = 0.06  # the image detector's boxes leave this long after their stamp
NODE_NAME = "rangeteach_sim_robot"
RECENT_STAMPS = 10_000


def optical_frame(camera: str) -> str:
    return f"{camera}_optical"


def detections_topic(camera: str) -> str:
    return f"{camera}/detections"


def camera_info_topic(camera: str) -> str:
    return f"{camera}/camera_info"


def static_transforms(preset: Preset) -> list[tuple[str, str, Transform]]:
    """(parent, child, T_parent_child) of the robot's description."""
    lidar = preset.rig.lidar
    transforms = [(GROUND_FRAME, lidar.frame_id, Transform.from_xyz_rpy(z=lidar.mounting_height))]
    for camera in preset.rig.cameras:
        transforms.append((lidar.frame_id, optical_frame(camera.name), camera.transform.inverse()))
    return transforms


def records_forever(
    preset: Preset, seed: int, sequence_seconds: float, seconds: float | None
) -> Iterator[Record]:
    """Records of one simulated sequence (place and crowd) after another on one clock."""
    played = 0.0
    for sequence, duration in enumerate(sequence_durations(sequence_seconds, seconds)):
        shift = round(played * NS)
        for record in SequenceSimulator(preset, seed, sequence).run(duration):
            yield _shifted(record, shift)
        played += duration


def _shifted(record: Record, shift_ns: int) -> Record:
    if isinstance(record, ScanRecord):
        return ScanRecord(
            scan=replace(record.scan, stamp_ns=record.scan.stamp_ns + shift_ns),
            odometry=replace(record.odometry, stamp_ns=record.odometry.stamp_ns + shift_ns),
            truth=replace(record.truth, stamp_ns=record.truth.stamp_ns + shift_ns),
        )
    return replace(record, stamp_ns=record.stamp_ns + shift_ns)


class SimRos2Robot:
    """The simulated robot ``preset`` as a ROS 2 node on ``session``.

    Latched CameraInfo and ``/tf_static`` are published at construction; ``start`` plays the
    sensors in a thread (``seconds=None``: until ``close``). The session's config needs
    timestamping enabled (rmw_zenoh's has it; ``rmw_zenoh.with_timestamping``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        preset: Preset,
        *,
        distro: RosDistro = "jazzy",
        domain_id: int = 0,
        namespace: str = "",
        speed: float = 1.0,
        publish_tf: bool = True,
        truth_robot: str | None = None,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.preset = preset
        self.speed = speed
        self.types = RosTypes(distro)
        self.node = RosNode(
            session, self.types, domain_id=domain_id, namespace=namespace, name=NODE_NAME
        )
        self.scans_published = 0
        self.boxes_published = 0
        self.recent_stamps: deque[int] = deque(maxlen=RECENT_STAMPS)  # of published scans
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = session
        self._truth_key = None if truth_robot is None else keys.sim_truth(truth_robot)
        self._truth_robot = truth_robot
        self._scan = self.node.publisher("scan", LASER_SCAN)
        self._odometry = self.node.publisher("odom", ODOMETRY)
        self._boxes: dict[str, RosPublisher] = {}
        self._raw: dict[tuple[str, str], RosPublisher] = {}
        for camera in preset.rig.cameras:
            self._boxes[camera.name] = self.node.publisher(
                detections_topic(camera.name), DETECTION_2D_ARRAY
            )
            if isinstance(camera, PinholeCamera | FisheyeCamera):
                info = self.node.publisher(
                    camera_info_topic(camera.name), CAMERA_INFO, latched=True
                )
                info.publish(camera_info(self.types, camera, 0, optical_frame(camera.name)))
        if publish_tf:
            tf = self.node.publisher("/tf_static", TF_MESSAGE, latched=True)
            tf.publish(tf_message(self.types, 0, static_transforms(preset)))

    def start(
        self, *, seed: int = 0, seconds: float | None = None, sequence_seconds: float = 60.0
    ) -> None:
        records = records_forever(self.preset, seed, sequence_seconds, seconds)
        self._thread = threading.Thread(
            target=self._play, args=(records,), name="sim-robot", daemon=True
        )
        self._thread.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a finite run has played out (True) or ``timeout`` passes."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()
        self.wait()
        self.node.close()

    def put_raw(self, topic: str, msgtype: str, payload: bytes) -> None:
        """Any bytes on one of the robot's topics, with a valid attachment (tests: garbage)."""
        publisher = self._raw.get((topic, msgtype))
        if publisher is None:
            publisher = self._raw[topic, msgtype] = self.node.publisher(topic, msgtype)
        publisher.put(payload)

    def _play(self, records: Iterator[Record]) -> None:
        held: deque[CameraBoxes] = deque()  # boxes waiting out the detector's latency
        started, first = time.monotonic(), None
        latency_ns = round(DETECTOR_LATENCY_S * NS)
        scan_time = 1.0 / self.preset.rig.lidar.rate_hz
        for record in records:
            stamp = record_stamp(record)
            first = stamp if first is None else first
            while held and held[0].stamp_ns + latency_ns <= stamp:
                self._publish_boxes(held.popleft())
            due = started + (stamp - first) / NS / self.speed
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            if isinstance(record, ScanRecord):
                self._scan.publish(laser_scan(self.types, record.scan, scan_time))
                self._odometry.publish(
                    odometry_msg(self.types, record.odometry, ODOM_FRAME, GROUND_FRAME)
                )
                self.scans_published += 1
                self.recent_stamps.append(record.scan.stamp_ns)
                self._publish_truth(record)
            else:
                held.append(record)
        while held:
            self._publish_boxes(held.popleft())

    def _publish_truth(self, record: ScanRecord) -> None:
        if self._truth_key is None or self._truth_robot is None:
            return
        message = SimTruthMsg(self._truth_robot, record.truth)
        # BLOCK: a lost truth would leave its keyframe out of the gate's ground truth.
        bus.put(self._session, self._truth_key, message.encode(), message.ENCODING, bulk=True)

    def _publish_boxes(self, boxes: CameraBoxes) -> None:
        message = detections_2d(self.types, boxes, optical_frame(boxes.camera))
        self._boxes[boxes.camera].publish(message)
        self.boxes_published += 1
