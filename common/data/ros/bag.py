"""Frames from ROS recordings: rosbag2 (MCAP or sqlite3, with or without ``metadata.yaml``)
and ROS 1 bags, read with rosbags' ``AnyReader`` (no ROS installation).

``open_bag`` reads what a rig needs before any frame: the LaserScan geometry (the first
scans), ``/tf_static``, each camera's first usable CameraInfo, the calibration YAML (which
wins). A camera that cannot be calibrated is left out of the rig with one log line naming
the cause; its boxes are not read, so its frames come without them. ``BagFrames`` streams
the frames, paired by ``common.data.sync.FrameAssembler`` as a rangeteach dataset is.
Messages that do not decode, or decode to something unusable (a scan of another geometry,
a box without area), are skipped, logged once per topic and counted per topic.

Time: a scan's stamp is its ``header.stamp``; the assembler's clock is the recording's log
time less ``max_latency_s``, so boxes that arrive after the scan they belong to (an image
detector takes its time) are still paired.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError
from rosbags.highlevel import AnyReader

from common.data.frame import Frame, Scan
from common.data.mcaplog import DatasetError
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
    RosTypes,
    stamp_ns,
)
from common.data.ros.scans import boxes_from_detections, odometry_from_msg, scan_from_laser_scan
from common.data.ros.topics import CameraTopics, TopicMapping, camera_name_of, topic_as_name
from common.data.sensors import CameraModel, LidarSpec, Rig
from common.data.stream import FrameStream
from common.data.sync import FrameAssembler

_log = logging.getLogger(__name__)

BagFormat = Literal["rosbag2", "ros1"]
DEFAULT_MOUNTING_HEIGHT_M = 0.5
DEFAULT_LIDAR_RATE_HZ = 10.0
DEFAULT_CAMERA_RATE_HZ = 15.0
GROUND_FRAME = "base_footprint"  # REP-105: the robot's footprint on the ground
PROBE_MESSAGES = 16  # first scans (and CameraInfos) read for geometry and rates
NS = 1_000_000_000


@dataclass(frozen=True)
class BagInfo:
    """What a ROS recording holds, as rangeteach reads it."""

    path: Path
    format: BagFormat
    rig: Rig  # only the calibrated cameras
    cameras: tuple[CameraTopics, ...]  # the calibrated cameras' topics, in rig order
    uncalibrated: Mapping[str, str]  # camera -> why its boxes are left out
    message_counts: Mapping[str, int]  # per topic
    mapping: TopicMapping

    @property
    def topics(self) -> frozenset[str]:
        return frozenset(self.message_counts)


@contextmanager
def _opened(path: Path) -> Iterator[Any]:
    """An open AnyReader over ``path``; DatasetError naming it when rosbags cannot open it."""
    try:
        reader = AnyReader([path], default_typestore=RosTypes("jazzy").store)
        reader.open()
    except Exception as err:  # rosbags raises its own, OS, YAML and parse errors alike
        raise DatasetError(f"{path}: not a readable ROS bag: {type(err).__name__}: {err}") from err
    try:
        yield reader
    finally:
        reader.close()


def _connections(reader: Any, topic: str, msgtype: str) -> list[Any]:
    """The connections of ``topic``; ValueError when it carries another type."""
    found = [c for c in reader.connections if c.topic == topic]
    other = {c.msgtype for c in found if c.msgtype != msgtype}
    if other:
        raise ValueError(f"{topic} carries {sorted(other)}, not {msgtype}")
    return found


def _messages(
    reader: Any, connections: Sequence[Any], path: Path, skipped: Counter[str]
) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, decoded message) in log-time order; undecodable ones counted.

    Damaged storage (a torn chunk, a truncated file) ends the stream with a warning: what
    was read before it stays read.
    """
    if not connections:
        return
    stream = reader.messages(connections=list(connections))
    while True:
        try:
            connection, log_time, raw = next(stream)
        except StopIteration:
            return
        except Exception as err:  # the storage layer's parse errors; the data ends here
            _log.warning("%s: stopping at damaged data: %s: %s", path, type(err).__name__, err)
            skipped["<storage>"] += 1
            return
        try:
            message = reader.deserialize(raw, connection.msgtype)
        except Exception as err:  # rosbags raises serde, struct and index errors alike
            _skip(path, skipped, connection.topic, f"does not decode: {err}")
            continue
        yield connection.topic, int(log_time), message


def _skip(path: Path, skipped: Counter[str], topic: str, why: str) -> None:
    if not skipped[topic]:
        _log.warning("%s: skipping a message on %s: %s", path, topic, why)
    skipped[topic] += 1


# ---------------------------------------------------------------- opening


def open_bag(path: str | os.PathLike[str], mapping: TopicMapping | None = None) -> BagInfo:
    """The rig and topics of a ROS recording; DatasetError naming the file when unusable."""
    path = Path(path)
    mapping = mapping or TopicMapping()
    calibration = _calibration_file(mapping.calibration, path)
    skipped: Counter[str] = Counter()
    with _opened(path) as reader:
        try:
            scan_connections = _connections(reader, mapping.scan_topic, LASER_SCAN)
            tf_connections = _connections(reader, mapping.tf_static_topic, TF_MESSAGE)
        except ValueError as err:
            raise DatasetError(f"{path}: {err}") from err
        if not scan_connections:
            scans = sorted({c.topic for c in reader.connections if c.msgtype == LASER_SCAN})
            raise DatasetError(
                f"{path} has no LaserScan topic {mapping.scan_topic} (LaserScan topics: "
                f"{scans}; pick one with --scan-topic)"
            )
        tf = _static_transforms(reader, tf_connections, path, skipped)
        lidar = _lidar_spec(reader, scan_connections, mapping, tf, path, skipped)
        cameras = mapping.cameras or _discovered_cameras(reader)
        calibrated, uncalibrated = _calibrate_cameras(
            reader, cameras, lidar, tf, calibration, mapping, path, skipped
        )
        counts = Counter[str]()
        for connection in reader.connections:
            counts[connection.topic] += int(connection.msgcount)
        format_: BagFormat = "rosbag2" if reader.is2 else "ros1"
    for name, why in uncalibrated.items():
        _log.warning("%s: camera %s left out (its frames come without boxes): %s", path, name, why)
    rig = Rig(lidar=lidar, cameras=tuple(model for _, model in calibrated))
    return BagInfo(
        path=path,
        format=format_,
        rig=rig,
        cameras=tuple(topics for topics, _ in calibrated),
        uncalibrated=uncalibrated,
        message_counts=dict(counts),
        mapping=mapping,
    )


def _calibration_file(path: Path | None, bag: Path) -> CalibrationFile:
    if path is None:
        return CalibrationFile()
    try:
        return load_calibration(path)
    except CalibrationError as err:
        raise DatasetError(f"{bag}: {err}") from err


def _static_transforms(
    reader: Any, connections: Sequence[Any], path: Path, skipped: Counter[str]
) -> TfTree:
    tree = TfTree()
    for topic, _, message in _messages(reader, connections, path, skipped):
        try:
            tree.add_message(message)
        except (CalibrationError, AttributeError) as err:
            _skip(path, skipped, topic, str(err))
    return tree


def _first_scans(
    reader: Any, connections: Sequence[Any], path: Path, skipped: Counter[str]
) -> list[tuple[Scan, float]]:
    """Up to PROBE_MESSAGES usable scans with their ``scan_time`` (s, 0 if unknown)."""
    found: list[tuple[Scan, float]] = []
    for topic, _, message in _messages(reader, connections, path, skipped):
        try:
            found.append((scan_from_laser_scan(message), float(message.scan_time)))
        except (RosMessageError, AttributeError) as err:
            _skip(path, skipped, topic, str(err))
            continue
        if len(found) >= PROBE_MESSAGES:
            break
    return found


def _median_rate(stamps: Sequence[int]) -> float | None:
    periods = np.diff(np.asarray(stamps, dtype=np.int64))  # (K - 1,)
    periods = periods[periods > 0]
    return None if len(periods) == 0 else NS / float(np.median(periods.astype(np.float64)))


def _lidar_spec(
    reader: Any,
    connections: Sequence[Any],
    mapping: TopicMapping,
    tf: TfTree,
    path: Path,
    skipped: Counter[str],
) -> LidarSpec:
    """The scans' geometry from the first scan; its rate from ``scan_time`` or the stamps."""
    probe = _first_scans(reader, connections, path, skipped)
    if not probe:
        raise DatasetError(f"{path}: no usable LaserScan on {mapping.scan_topic}")
    first, scan_time = probe[0]
    rate = 1.0 / scan_time if scan_time > 0 else _median_rate([s.stamp_ns for s, _ in probe])
    if rate is None or not 0 < rate <= 200:
        _log.warning("%s: scan rate unknown: assuming %g Hz", path, DEFAULT_LIDAR_RATE_HZ)
        rate = DEFAULT_LIDAR_RATE_HZ
    try:
        return LidarSpec(
            frame_id=first.frame_id,
            beams=len(first.ranges),
            angle_min=first.angle_min,
            angle_increment=first.angle_increment,
            range_min=first.range_min,
            range_max=first.range_max,
            mounting_height=_mounting_height(mapping, tf, first.frame_id, path),
            rate_hz=rate,
        )
    except ValidationError as err:
        raise DatasetError(
            f"{path}: the scans on {mapping.scan_topic} are not usable: {err}"
        ) from err


def _mounting_height(mapping: TopicMapping, tf: TfTree, scan_frame: str, path: Path) -> float:
    """The flag, else the scan frame's height above ``base_footprint``, else the default."""
    if mapping.mounting_height is not None:
        return mapping.mounting_height
    try:
        height = float(tf.lookup(GROUND_FRAME, scan_frame).translation[2])
    except CalibrationError:
        height = 0.0
    if 0.0 < height <= 3.0:
        return height
    _log.warning(
        "%s: no height of %s above %s in /tf_static: assuming %g m (give --mounting-height)",
        path,
        scan_frame,
        GROUND_FRAME,
        DEFAULT_MOUNTING_HEIGHT_M,
    )
    return DEFAULT_MOUNTING_HEIGHT_M


def _discovered_cameras(reader: Any) -> tuple[CameraTopics, ...]:
    """Every Detection2DArray topic, named by its namespace (the topic where names clash)."""
    topics = sorted({c.topic for c in reader.connections if c.msgtype == DETECTION_2D_ARRAY})
    names = [camera_name_of(t) for t in topics]
    unique = [
        n if names.count(n) == 1 else topic_as_name(t) for n, t in zip(names, topics, strict=True)
    ]
    return tuple(CameraTopics(name=n, detections=t) for n, t in zip(unique, topics, strict=True))


def _first_intrinsics(
    reader: Any, topic: str, path: Path, skipped: Counter[str]
) -> tuple[Intrinsics | None, float | None, str]:
    """The first usable CameraInfo of ``topic``, the rate its stamps show, or why none."""
    try:
        connections = _connections(reader, topic, CAMERA_INFO)
    except ValueError as err:
        return None, None, str(err)
    if not connections:
        return None, None, f"no CameraInfo on {topic} and no camera in the calibration YAML"
    found: Intrinsics | None = None
    stamps: list[int] = []
    why = f"no usable CameraInfo on {topic}"
    for _, _, message in _messages(reader, connections, path, skipped):
        try:
            stamps.append(stamp_ns(message.header.stamp))
            found = found or intrinsics_from_camera_info(message)
        except (CalibrationError, AttributeError) as err:
            why = f"{topic}: {err}"
        if len(stamps) >= PROBE_MESSAGES:
            break
    return found, _median_rate(stamps), why


def _calibrate_cameras(
    reader: Any,
    cameras: Sequence[CameraTopics],
    lidar: LidarSpec,
    tf: TfTree,
    calibration: CalibrationFile,
    mapping: TopicMapping,
    path: Path,
    skipped: Counter[str],
) -> tuple[list[tuple[CameraTopics, CameraModel]], dict[str, str]]:
    """Each camera's model (YAML camera > CameraInfo with YAML or tf extrinsics), or why not."""
    calibrated: list[tuple[CameraTopics, CameraModel]] = []
    uncalibrated: dict[str, str] = {}
    for topics in cameras:
        try:
            if _connections(reader, topics.detections, DETECTION_2D_ARRAY) == []:
                uncalibrated[topics.name] = f"no messages on {topics.detections}"
                continue
            model = _camera(reader, topics, lidar, tf, calibration, mapping, path, skipped)
            Rig(lidar=lidar, cameras=(model,))  # it must see the scan plane
        except (ValueError, CalibrationError) as err:
            uncalibrated[topics.name] = str(err).splitlines()[0]
            continue
        calibrated.append((topics, model))
    return calibrated, uncalibrated


def _camera(
    reader: Any,
    topics: CameraTopics,
    lidar: LidarSpec,
    tf: TfTree,
    calibration: CalibrationFile,
    mapping: TopicMapping,
    path: Path,
    skipped: Counter[str],
) -> CameraModel:
    whole = calibration.camera(topics.name)
    if whole is not None:
        return whole
    intrinsics, rate, why = _first_intrinsics(reader, topics.info_topic(), path, skipped)
    if intrinsics is None:
        raise CalibrationError(why)
    extrinsic = calibration.extrinsic(topics.name)
    if extrinsic is None:
        extrinsic = tf.lookup(intrinsics.frame_id, lidar.frame_id)
    return camera_model(
        topics.name,
        intrinsics,
        extrinsic,
        rectified=mapping.boxes_rectified,
        rate_hz=rate if rate is not None and 0 < rate <= 200 else DEFAULT_CAMERA_RATE_HZ,
    )


# ---------------------------------------------------------------- reading


class BagFrames(FrameStream):
    """Time-ordered Frames of a ROS recording (see the module doc); ``skipped`` per topic."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        mapping: TopicMapping | None = None,
        *,
        tolerance_s: float = 0.05,
        causal: bool = True,
        info: BagInfo | None = None,
    ) -> None:
        if not tolerance_s >= 0:
            raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s}")
        self.info = info or open_bag(path, mapping)
        super().__init__(self._stream(round(tolerance_s * NS), causal))

    def _stream(self, tolerance_ns: int, causal: bool) -> Generator[Frame, None, None]:
        info, mapping = self.info, self.info.mapping
        assembler = FrameAssembler([c.name for c in info.cameras], tolerance_ns, causal)
        latency_ns = round(mapping.max_latency_s * NS)
        with _opened(info.path) as reader:
            handlers = self._handlers(reader, assembler)
            connections = [c for c in reader.connections if c.topic in handlers]
            for topic, log_time, message in _messages(reader, connections, info.path, self.skipped):
                yield from assembler.advance(log_time - latency_ns)
                try:
                    handlers[topic](message)
                except (RosMessageError, AttributeError, TypeError, ValueError) as err:
                    _skip(info.path, self.skipped, topic, str(err))
        yield from assembler.drain()
        if self.skipped:
            _log.warning("%s: skipped messages %s", info.path, dict(self.skipped))

    def _handlers(self, reader: Any, assembler: FrameAssembler) -> dict[str, Callable[[Any], None]]:
        info, mapping = self.info, self.info.mapping
        handlers: dict[str, Callable[[Any], None]] = {
            mapping.scan_topic: _ScanIntake(info.rig.lidar, assembler).add,
        }
        if any(c.msgtype == ODOMETRY for c in reader.connections if c.topic == mapping.odom_topic):
            handlers[mapping.odom_topic] = lambda m: assembler.add_odometry(odometry_from_msg(m))
        for topics in info.cameras:
            handlers[topics.detections] = _BoxIntake(
                topics.name, mapping.person_classes, assembler
            ).add
        return handlers


class _ScanIntake:
    """Scans of the rig's geometry, in stamp order, into the assembler."""

    def __init__(self, lidar: LidarSpec, assembler: FrameAssembler) -> None:
        self._lidar = lidar
        self._assembler = assembler
        self._last_ns: int | None = None

    def add(self, message: Any) -> None:
        scan = scan_from_laser_scan(message)
        lidar = self._lidar
        same = (
            len(scan.ranges) == lidar.beams
            and scan.frame_id == lidar.frame_id
            and np.isclose(scan.angle_min, lidar.angle_min, rtol=0, atol=1e-6)
            and np.isclose(scan.angle_increment, lidar.angle_increment, rtol=0, atol=1e-9)
        )
        if not same:
            raise RosMessageError(
                f"scan of {len(scan.ranges)} beams in {scan.frame_id!r} from {scan.angle_min}, "
                f"not the first scan's {lidar.beams} in {lidar.frame_id!r}"
            )
        if self._last_ns is not None and scan.stamp_ns <= self._last_ns:
            raise RosMessageError(f"scan stamped {scan.stamp_ns}, not after {self._last_ns}")
        self._last_ns = scan.stamp_ns
        self._assembler.add_scan(scan)


class _BoxIntake:
    def __init__(self, camera: str, classes: Sequence[str], assembler: FrameAssembler) -> None:
        self._camera = camera
        self._classes = frozenset(classes)
        self._assembler = assembler

    def add(self, message: Any) -> None:
        self._assembler.add_boxes(boxes_from_detections(message, self._camera, self._classes))
