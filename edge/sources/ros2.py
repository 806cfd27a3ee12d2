"""A ROS 2 robot as the source: its LaserScan, camera detections, CameraInfo and /tf_static.

Zenoh callbacks only queue the raw samples (bounded: the oldest is dropped and counted);
``read`` decodes them on the agent's source thread. A scan waits for the boxes of its time
(each camera's boxes arrive in stamp order, so once a camera delivered a box stamped at or
after the scan, nothing closer can come), at most ``box_wait_s``, and not for a camera
silent for a second; then every camera's
nearest box within the tolerance is paired with it, the offline pairing rule
(``common.data.sync.pair_by_time``, non-causal), and the frame leaves.

Calibration is rebuilt when the robot's CameraInfo or /tf_static change: a camera's
intrinsics from its CameraInfo (or the calibration YAML), its extrinsics from the chain of
static transforms between the scan's frame and the CameraInfo's optical frame (or the YAML,
which wins). A frame whose calibration is incomplete is still detected on, but marked so
the agent never uplinks it as a keyframe; each cause is logged once, when it lasted two
seconds (latched messages may arrive just after the first scan).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import zenoh
from pydantic import ValidationError

from common.data.frame import CameraBoxes, Frame, Odometry, Scan
from common.data.geometry import Transform
from common.data.ros.calibration import (
    CalibrationError,
    CalibrationFile,
    Intrinsics,
    TfTree,
    camera_model,
    intrinsics_from_camera_info,
    load_calibration,
)
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    ODOMETRY,
    TF_MESSAGE,
    RosMessageError,
)
from common.data.ros.scans import boxes_from_detections, odometry_from_msg, scan_from_laser_scan
from common.data.sensors import CameraModel, LidarSpec, Rig
from common.data.sync import pair_by_time
from common.wire.inbox import BoundedQueue, DropCounter
from common.wire.rmw_zenoh import RosNode
from edge.config import Ros2Config
from edge.sources.base import Source, SourceError, SourceFrame

_log = logging.getLogger("rangeteach.edge.ros2")

NS = 1_000_000_000
BOX_HISTORY_S = 2.0  # camera boxes kept for pairing, behind the newest scan
MAX_PENDING_SCANS = 32  # scans waiting for boxes; more means the cameras stopped
CAMERA_SILENT_S = 1.0  # a camera without boxes this long is not waited for
PROBLEM_GRACE_S = 2.0  # a calibration problem lasting this long is logged (once)


@dataclass(frozen=True)
class _Sample:
    kind: str  # "scan", "boxes", "info", "tf", "odom"
    camera: str
    payload: bytes


class Ros2Source(Source):
    """Frames of a ROS 2 robot heard through ``node``; waits for the first LaserScan."""

    def __init__(self, node: RosNode, config: Ros2Config, *, tolerance_s: float = 0.05) -> None:
        self._node = node
        self._config = config
        self._tolerance_ns = round(tolerance_s * NS)
        self._wait_s = config.box_wait_s
        self._calibration: CalibrationFile | None = (
            None if config.calibration is None else load_calibration(config.calibration)
        )
        self._inbox: BoundedQueue[_Sample] = BoundedQueue(config.queue_size)
        self.drops = DropCounter("ros2 source")
        self._pending: deque[tuple[Scan, float]] = deque()  # (scan, monotonic s when heard)
        self._boxes: dict[str, deque[CameraBoxes]] = {c.name: deque() for c in config.cameras}
        self._boxes_heard: dict[str, float] = {}  # camera -> monotonic s of its last message
        self._intrinsics: dict[str, Intrinsics] = {}
        self._tf = TfTree()
        self._odometry: Odometry | None = None
        self._lidar_key: tuple[object, ...] | None = None
        self._calibration_changed = True
        self._rig: Rig | None = None
        self._problems: tuple[str, ...] = ()  # why frames are not uplinked now
        self._problems_since: dict[str, float] = {}  # monotonic s each was first seen
        self._problems_logged: set[str] = set()
        self._last_stamp_ns = -1
        self._closed = False
        self._scan_key = self._subscribe()
        self._wait_for_first_scan(config.startup_timeout_s)

    # ------------------------------------------------------------ Source

    @property
    def rig(self) -> Rig:
        assert self._rig is not None  # the constructor waited for the first scan
        return self._rig

    @property
    def exhausted(self) -> bool:
        return False  # a live robot never ends; stop the agent instead

    def read(self, timeout: float | None = None) -> SourceFrame | None:
        deadline = time.monotonic() + (timeout if timeout is not None else 1e9)
        while not self._closed:
            for sample in self._inbox.drain():
                self._take(sample)
            item = self._release(time.monotonic())
            if item is not None:
                return item
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            arrived = self._inbox.get(timeout=min(left, self._next_wakeup()))
            if arrived is not None:
                self._take(arrived)
        return None

    def close(self) -> None:
        self._closed = True

    def counts(self) -> dict[str, int]:
        counts = self.drops.counts()
        if self._inbox.dropped:
            counts["inbox_full"] = self._inbox.dropped
        return counts

    # ------------------------------------------------------------ subscriptions

    def _subscribe(self) -> str:
        config, node = self._config, self._node
        scan_key = node.subscribe(config.scan_topic, LASER_SCAN, self._enqueue("scan", ""))
        for camera in config.cameras:
            node.subscribe(
                camera.detections_topic, DETECTION_2D_ARRAY, self._enqueue("boxes", camera.name)
            )
            if camera.camera_info_topic is not None:
                node.subscribe(
                    camera.camera_info_topic,
                    CAMERA_INFO,
                    self._enqueue("info", camera.name),
                    latched=True,
                )
        node.subscribe(config.tf_static_topic, TF_MESSAGE, self._enqueue("tf", ""), latched=True)
        if config.odometry_topic is not None:
            node.subscribe(config.odometry_topic, ODOMETRY, self._enqueue("odom", ""))
        return scan_key

    def _enqueue(self, kind: str, camera: str) -> Callable[[zenoh.Sample], None]:
        inbox = self._inbox

        def put(sample: zenoh.Sample) -> None:
            inbox.put(_Sample(kind, camera, sample.payload.to_bytes()))

        return put

    def _wait_for_first_scan(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self._rig is None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SourceError(
                    f"no usable LaserScan on {self._scan_key} within {timeout_s:g} s: is the "
                    f"robot's router reachable (--connect tcp/HOST:7447) and ROS_DOMAIN_ID "
                    f"{self._config.domain_id}?"
                )
            sample = self._inbox.get(timeout=min(left, 0.5))
            if sample is not None:
                self._take(sample)

    # ------------------------------------------------------------ decoding

    def _take(self, sample: _Sample) -> None:
        types = self._node.types
        try:
            match sample.kind:
                case "scan":
                    msg = types.decode(sample.payload, LASER_SCAN)
                    self._take_scan(scan_from_laser_scan(msg), float(msg.scan_time))
                case "boxes":
                    msg = types.decode(sample.payload, DETECTION_2D_ARRAY)
                    boxes = boxes_from_detections(msg, sample.camera, self._config.person_classes)
                    self._take_boxes(boxes)
                case "info":
                    intrinsics = intrinsics_from_camera_info(
                        types.decode(sample.payload, CAMERA_INFO)
                    )
                    if self._intrinsics.get(sample.camera) != intrinsics_key(intrinsics):
                        self._intrinsics[sample.camera] = intrinsics_key(intrinsics)
                        self._calibration_changed = True
                case "tf":
                    if self._tf.add_message(types.decode(sample.payload, TF_MESSAGE)):
                        self._calibration_changed = True
                case "odom":
                    self._odometry = odometry_from_msg(types.decode(sample.payload, ODOMETRY))
        except (RosMessageError, CalibrationError) as err:
            self.drops.drop(f"{sample.kind}_invalid", str(err))

    def _take_scan(self, scan: Scan, scan_time_s: float) -> None:
        if scan.stamp_ns <= self._last_stamp_ns or (
            self._pending and scan.stamp_ns <= self._pending[-1][0].stamp_ns
        ):
            self.drops.drop("scan_out_of_order", f"stamp {scan.stamp_ns} not after the last")
            return
        rate_hz = 1.0 / scan_time_s if scan_time_s > 0 else self._config.scan_rate_hz
        lidar_key = (scan.frame_id, len(scan.ranges), scan.angle_min, scan.angle_increment, rate_hz)
        if lidar_key != self._lidar_key or self._calibration_changed or self._rig is None:
            if not self._rebuild_rig(scan, rate_hz):
                return
            self._lidar_key = lidar_key
            self._calibration_changed = False
        if len(self._pending) >= MAX_PENDING_SCANS:
            self._pending.popleft()
            self.drops.drop("scan_unpaired", "the cameras' boxes stopped coming")
        self._pending.append((scan, time.monotonic()))

    def _take_boxes(self, boxes: CameraBoxes) -> None:
        self._boxes_heard[boxes.camera] = time.monotonic()
        buffer = self._boxes[boxes.camera]
        if buffer and boxes.stamp_ns < buffer[-1].stamp_ns:
            self.drops.drop("boxes_out_of_order", f"camera {boxes.camera!r}")
            return
        buffer.append(boxes)

    # ------------------------------------------------------------ pairing

    def _release(self, now: float) -> SourceFrame | None:
        if not self._pending:
            return None
        scan, heard = self._pending[0]
        newest = {name: buffer[-1].stamp_ns for name, buffer in self._boxes.items() if buffer}
        waiting = boxes_may_come(scan.stamp_ns, newest, self._boxes_heard, now)
        if waiting and now - heard < self._wait_s:
            return None
        self._pending.popleft()
        self._last_stamp_ns = scan.stamp_ns
        rig = self.rig
        calibrated = {c.name for c in rig.cameras}
        boxes = tuple(
            b
            for name, buffer in self._boxes.items()
            if name in calibrated and (b := self._paired(buffer, scan.stamp_ns)) is not None
        )
        self._trim(scan.stamp_ns)
        frame = Frame(scan=scan, boxes=boxes, odometry=self._odometry)
        self._log_lasting_problems(now)
        return SourceFrame(frame, rig, uplink_problem="; ".join(self._problems) or None)

    def _log_lasting_problems(self, now: float) -> None:
        """Log each calibration problem once, when it outlasted PROBLEM_GRACE_S: latched
        CameraInfo and /tf_static may arrive just after the first scan."""
        for problem in self._problems:
            since = self._problems_since.setdefault(problem, now)
            if problem not in self._problems_logged and now - since >= PROBLEM_GRACE_S:
                self._problems_logged.add(problem)
                _log.warning("frames are detected on but not uplinked: %s", problem)

    def _paired(self, buffer: deque[CameraBoxes], stamp_ns: int) -> CameraBoxes | None:
        stamps = np.fromiter((b.stamp_ns for b in buffer), dtype=np.int64, count=len(buffer))
        index = pair_by_time(
            np.array([stamp_ns], dtype=np.int64), stamps, self._tolerance_ns, causal=False
        )  # (1,)
        return None if index[0] < 0 else buffer[int(index[0])]

    def _trim(self, stamp_ns: int) -> None:
        cutoff = stamp_ns - round(BOX_HISTORY_S * NS)
        for buffer in self._boxes.values():
            while buffer and buffer[0].stamp_ns < cutoff:
                buffer.popleft()

    def _next_wakeup(self) -> float:
        """Seconds until the oldest waiting scan must leave, however its boxes stand."""
        if not self._pending:
            return 0.5
        return max(0.001, self._pending[0][1] + self._wait_s - time.monotonic())

    # ------------------------------------------------------------ calibration

    def _rebuild_rig(self, scan: Scan, rate_hz: float) -> bool:
        """A new rig for this scan's LiDAR and the cameras calibrated now; False: scan unusable."""
        problems: list[str] = []
        height = self._mounting_height(scan.frame_id, problems)
        try:
            lidar = LidarSpec(
                frame_id=scan.frame_id,
                beams=len(scan.ranges),
                angle_min=scan.angle_min,
                angle_increment=scan.angle_increment,
                range_min=scan.range_min,
                range_max=scan.range_max,
                mounting_height=height if height is not None else 1.0,
                rate_hz=rate_hz,
            )
        except ValidationError as err:
            self.drops.drop("scan_invalid", f"LaserScan geometry: {err.errors()[0]['msg']}")
            return False
        cameras = []
        for camera in self._config.cameras:
            model = self._camera(camera.name, camera.rectified, lidar, problems)
            if model is not None:
                cameras.append(model)
        self._rig = Rig(lidar=lidar, cameras=tuple(cameras))
        self._problems = tuple(problems)
        if not problems:
            _log.info(
                "calibrated: scan %s (%d beams), cameras %s",
                lidar.frame_id,
                lidar.beams,
                [c.name for c in cameras],
            )
        return True

    def _mounting_height(self, scan_frame: str, problems: list[str]) -> float | None:
        if self._config.mounting_height is not None:
            return self._config.mounting_height
        ground = self._config.ground_frame
        try:
            height = float(self._tf.lookup(ground, scan_frame).translation[2])
        except CalibrationError as err:
            problems.append(f"mounting height unknown (set ros2.mounting_height): {err}")
            return None
        if not 0.0 < height <= 3.0:
            problems.append(f"/tf_static puts {scan_frame!r} {height:.2f} m above {ground!r}")
            return None
        return height

    def _camera(
        self, name: str, rectified: bool, lidar: LidarSpec, problems: list[str]
    ) -> CameraModel | None:
        try:
            model = self._camera_model(name, rectified, lidar.frame_id)
            Rig(lidar=lidar, cameras=(model,))  # the rig's own checks, one camera at a time
        except CalibrationError as err:
            problems.append(f"camera {name!r}: {err}")
            return None
        except ValidationError as err:
            problems.append(f"camera {name!r}: {err.errors()[0]['msg']}")
            return None
        return model

    def _camera_model(self, name: str, rectified: bool, scan_frame: str) -> CameraModel:
        if self._calibration is not None and (whole := self._calibration.camera(name)):
            return whole
        intrinsics = self._intrinsics.get(name)
        if intrinsics is None:
            raise CalibrationError("no CameraInfo yet and none in the calibration YAML")
        extrinsic: Transform | None = None
        if self._calibration is not None:
            extrinsic = self._calibration.extrinsic(name)
        if extrinsic is None:
            extrinsic = self._tf.lookup(intrinsics.frame_id, scan_frame)
        return camera_model(name, intrinsics, extrinsic, rectified=rectified)


def intrinsics_key(intrinsics: Intrinsics) -> Intrinsics:
    """The intrinsics without the stamp: a CameraInfo repeated at 15 Hz changes nothing."""
    return replace(intrinsics, stamp_ns=0)


def boxes_may_come(
    scan_stamp_ns: int, newest: dict[str, int], heard: dict[str, float], now: float
) -> bool:
    """Whether a camera may still send boxes closer to the scan than those it sent.

    Each camera's boxes come in stamp order: once its newest box is stamped at or after the
    scan, nothing closer can follow. A camera silent for ``CAMERA_SILENT_S`` (its detector
    down) is not waited for, so its silence costs the scans no latency.
    """
    return any(
        newest.get(camera, -1) < scan_stamp_ns
        for camera, last in heard.items()
        if now - last < CAMERA_SILENT_S
    )
