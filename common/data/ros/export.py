"""rangeteach logs as a ROS bag of standard messages (``rangeteach convert``).

In: any of rangeteach's MCAP files (a dataset, an edge run log, a trainer spool segment),
one rig for all of them. Out: a rosbag2 folder (``metadata.yaml`` + ``NAME_0.mcap``,
profile ``ros2``, ``ros2msg`` schemas, ``cdr``; or ``NAME_0.db3``) that ``ros2 bag play``
and Foxglove open, or a ROS 1 ``.bag``. Message for message, in log-time order:

===============================  ============================  ============================
topic                            type                          from
===============================  ============================  ============================
/tf_static                       tf2_msgs/TFMessage            the rig: base_footprint ->
                                                               scan frame (mounting height),
                                                               scan frame -> each camera
/scan                            sensor_msgs/LaserScan         /scan/raw (ranges as recorded)
/camera/NAME/detections          vision_msgs/Detection2DArray  /camera/NAME/boxes, ``person``
/camera/NAME/camera_info         sensor_msgs/CameraInfo        the rig, with every boxes
                                                               message (pinhole, fisheye)
/odom                            nav_msgs/Odometry             /odom
/detections                      geometry_msgs/PoseArray       /detections (an edge log's)
===============================  ============================  ============================

A camera's frame is ``NAME_optical_frame`` (pinhole, fisheye: the optical frame that
``T_camera_lidar`` maps into) or ``NAME_link`` (the cylindrical panorama, which no CameraInfo
can describe). Beside the bag, ``calibration.yaml`` (in the folder; ``NAME.calibration.yaml``
beside a ROS 1 bag) holds the whole rig as a calibration YAML for ``--calibration``.
Truth, events and the Foxglove views have no standard message: they are left out (counted).
A message that repeats one already converted (run-log segments share boxes) is written once.
"""

from __future__ import annotations

import dataclasses
import heapq
import logging
import os
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson
import yaml
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from common.data.dataset import (
    TOPIC_ODOM,
    TOPIC_SCAN_RAW,
    PayloadError,
    boxes_topic,
    decode_boxes,
    decode_odometry,
    decode_scan_raw,
    open_dataset,
)
from common.data.geometry import Transform
from common.data.mcaplog import LoggedMessage, McapLog
from common.data.ros.calibration import (
    CalibrationError,
    CalibrationFile,
    camera_info,
    tf_message,
)
from common.data.ros.detections import pose_array
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    ODOMETRY,
    POSE_ARRAY,
    TF_MESSAGE,
    VISION_MSGS,
    RosTypes,
)
from common.data.ros.scans import detections_2d, laser_scan, odometry_msg
from common.data.sensors import CameraModel, CylindricalCamera, Rig

_log = logging.getLogger(__name__)

BagStorage = Literal["mcap", "sqlite3", "ros1"]
BAG_STORAGES: tuple[BagStorage, ...] = ("mcap", "sqlite3", "ros1")
GROUND_FRAME = "base_footprint"
TOPIC_SCAN = "/scan"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_DETECTIONS = "/detections"
CALIBRATION_NAME = "calibration.yaml"
_RUNLOG_DETECTIONS = "/detections"  # common.data.runlog's foxglove.SceneUpdate channel
# What tf2's static broadcaster offers, so `ros2 bag play` republishes /tf_static latched:
# a node that starts after the first message still gets the rig.
_DEFAULT_TIME = QosTime(0, 0)
LATCHED_QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=1,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.TRANSIENT_LOCAL,
    deadline=_DEFAULT_TIME,
    lifespan=_DEFAULT_TIME,
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=_DEFAULT_TIME,
    avoid_ros_namespace_conventions=False,
)


def detections_topic(camera: str) -> str:
    return f"/camera/{camera}/detections"


def camera_info_topic(camera: str) -> str:
    return f"/camera/{camera}/camera_info"


def camera_frame(camera: CameraModel) -> str:
    """The TF frame of a camera: its optical frame, or its body frame for the panorama."""
    return (
        f"{camera.name}_link"
        if isinstance(camera, CylindricalCamera)
        else (f"{camera.name}_optical_frame")
    )


@dataclass(frozen=True)
class ExportSummary:
    path: Path  # the bag (a folder for rosbag2, a file for ROS 1)
    calibration: Path  # the rig as a calibration YAML
    written: Counter[str]  # messages per output topic
    left_out: Counter[str]  # input messages per topic that have no standard message
    skipped: Counter[str]  # input messages per topic that did not decode


# ---------------------------------------------------------------- sinks


class _Ros2Sink:
    """rosbag2 through rosbags' writer; renamed to ``NAME_0.*`` as ``ros2 bag record`` does."""

    def __init__(self, path: Path, storage: Literal["mcap", "sqlite3"]) -> None:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.path = path
        self.types = RosTypes("jazzy")
        self._writer = Ros2Writer(path, version=9, storage_plugin=plugin)
        self._writer.open()

    def connection(self, topic: str, msgtype: str) -> Any:
        qos = [LATCHED_QOS] if topic == TOPIC_TF_STATIC else []
        return self._writer.add_connection(
            topic, msgtype, typestore=self.types.store, offered_qos_profiles=qos
        )

    def write(self, connection: Any, log_time_ns: int, message: Any) -> None:
        self._writer.write(connection, log_time_ns, self.types.encode(message, connection.msgtype))

    def close(self) -> None:
        self._writer.close()
        _number_first_file(self.path)


def _number_first_file(folder: Path) -> None:
    """``NAME.mcap`` -> ``NAME_0.mcap`` (and in metadata.yaml): the name rosbag2 gives."""
    metadata_path = folder / "metadata.yaml"
    metadata = yaml.safe_load(metadata_path.read_text())
    info = metadata["rosbag2_bagfile_information"]
    renamed = {}
    for name in info["relative_file_paths"]:
        stem, suffix = os.path.splitext(name)
        renamed[name] = f"{stem}_0{suffix}"
        os.replace(folder / name, folder / renamed[name])
    info["relative_file_paths"] = [renamed[n] for n in info["relative_file_paths"]]
    for entry in info.get("files") or []:
        entry["path"] = renamed.get(entry["path"], entry["path"])
    metadata_path.write_text(yaml.safe_dump(metadata, sort_keys=False))


# What rosbags' Noetic store lacks, in ROS 1 .msg syntax.
ROS1_EXTRA_MSGS: tuple[tuple[str, str], ...] = (
    ("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n"),
    *VISION_MSGS,
)


def ros1_store() -> Any:
    """ROS 1 Noetic's definitions plus tf2_msgs and vision_msgs (the layout of ROS 2's 4.1)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in ROS1_EXTRA_MSGS:
        store.register(get_types_from_msg(text, name))
    return store


def as_ros1(value: Any, store: Any) -> Any:
    """A ROS 2 message as the same message of ``store``'s ROS 1 classes.

    Fields match by name (ROS 1's CameraInfo spells D, K, R, P in capitals); a ROS 1
    Header's ``seq`` is 0.
    """
    msgtype = getattr(value, "__msgtype__", None)
    if msgtype is None:
        return [as_ros1(v, store) for v in value] if isinstance(value, list) else value
    cls = store.types[msgtype]
    fields = {}
    for f in dataclasses.fields(cls):
        if hasattr(value, f.name):
            fields[f.name] = as_ros1(getattr(value, f.name), store)
        elif hasattr(value, f.name.lower()):
            fields[f.name] = as_ros1(getattr(value, f.name.lower()), store)
        elif f.name == "seq":
            fields[f.name] = 0
        else:
            raise ValueError(f"{msgtype}: ROS 1 field {f.name!r} has no ROS 2 counterpart")
    return cls(**fields)


class _Ros1Sink:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.types = RosTypes("jazzy")
        self._store = ros1_store()
        self._writer = Ros1Writer(path)
        self._writer.open()

    def connection(self, topic: str, msgtype: str) -> Any:
        latching = 1 if topic == TOPIC_TF_STATIC else None
        return self._writer.add_connection(topic, msgtype, typestore=self._store, latching=latching)

    def write(self, connection: Any, log_time_ns: int, message: Any) -> None:
        ros1 = as_ros1(message, self._store)
        data = bytes(self._store.serialize_ros1(ros1, connection.msgtype))
        self._writer.write(connection, log_time_ns, data)

    def close(self) -> None:
        self._writer.close()


_Sink = _Ros2Sink | _Ros1Sink


# ---------------------------------------------------------------- export


def _common_rig(inputs: Sequence[Path]) -> Rig:
    rigs = [open_dataset(p).rig for p in inputs]
    for path, rig in zip(inputs, rigs, strict=True):
        if rig != rigs[0]:
            raise ValueError(
                f"{path} was recorded with another rig than {inputs[0]}: a bag has one "
                "calibration, convert them separately"
            )
    return rigs[0]


def _rig_transforms(rig: Rig) -> list[tuple[str, str, Transform]]:
    """(parent, child, T_parent_child) of the rig: the ground, then every camera."""
    lidar = rig.lidar
    ground = Transform(np.eye(3), np.array([0.0, 0.0, lidar.mounting_height]))
    edges = [(GROUND_FRAME, lidar.frame_id, ground)]
    for camera in rig.cameras:
        edges.append((lidar.frame_id, camera_frame(camera), camera.transform.inverse()))
    return edges


def _describable(types: RosTypes, camera: CameraModel) -> bool:
    """Whether a CameraInfo can describe ``camera`` (the panorama and 12/14-term models not)."""
    if isinstance(camera, CylindricalCamera):
        return False
    try:
        camera_info(types, camera, 0, camera_frame(camera))
    except CalibrationError:
        return False
    return True


def _merged(logs: Sequence[McapLog]) -> Iterator[LoggedMessage]:
    """The messages of all files in one log-time order."""
    return heapq.merge(*(log.messages() for log in logs), key=lambda m: m.log_time_ns)


def _scene_positions(data: bytes) -> np.ndarray:
    """People (D, 2) of a run log's foxglove.SceneUpdate; ValueError if it is not one."""
    update = orjson.loads(data)
    try:
        centres = [
            (float(c["pose"]["position"]["x"]), float(c["pose"]["position"]["y"]))
            for entity in update["entities"]
            for c in entity["cylinders"][:1]
        ]
    except (KeyError, TypeError, IndexError) as err:
        raise ValueError(f"not a foxglove.SceneUpdate of people: {err!r}") from err
    return np.array(centres, dtype=np.float64).reshape(-1, 2)


class _Exporter:
    """Converts dataset messages into one sink, connections registered on first use."""

    def __init__(self, sink: _Sink, rig: Rig) -> None:
        self.sink = sink
        self.rig = rig
        self.written: Counter[str] = Counter()
        self.left_out: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self._connections: dict[str, Any] = {}
        self._seen: set[tuple[str, int]] = set()
        types = sink.types
        self._cameras = {camera.name: camera for camera in rig.cameras}
        self._described = {c.name for c in rig.cameras if _describable(types, c)}
        self._scan_time = 1.0 / rig.lidar.rate_hz
        self._wrote_tf = False

    def _write(self, topic: str, msgtype: str, log_time_ns: int, message: Any) -> None:
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._connections[topic] = self.sink.connection(topic, msgtype)
        self.sink.write(connection, log_time_ns, message)
        self.written[topic] += 1

    def add(self, message: LoggedMessage) -> None:
        if not self._wrote_tf:
            tf = tf_message(self.sink.types, message.log_time_ns, _rig_transforms(self.rig))
            self._write(TOPIC_TF_STATIC, TF_MESSAGE, message.log_time_ns, tf)
            self._wrote_tf = True
        key = (message.topic, message.log_time_ns)
        if key in self._seen:
            return
        self._seen.add(key)
        try:
            self._convert(message)
        except (PayloadError, ValueError) as err:
            if not self.skipped[message.topic]:
                _log.warning("skipping a message on %s: %s", message.topic, err)
            self.skipped[message.topic] += 1

    def _convert(self, message: LoggedMessage) -> None:
        types, rig, t = self.sink.types, self.rig, message.log_time_ns
        if message.topic == TOPIC_SCAN_RAW:
            scan = decode_scan_raw(message.data, rig.lidar.frame_id)
            self._write(TOPIC_SCAN, LASER_SCAN, t, laser_scan(types, scan, self._scan_time))
        elif message.topic == TOPIC_ODOM:
            self._write(TOPIC_ODOM, ODOMETRY, t, odometry_msg(types, decode_odometry(message.data)))
        elif message.topic == _RUNLOG_DETECTIONS:
            xy = _scene_positions(message.data)
            self._write(
                TOPIC_DETECTIONS, POSE_ARRAY, t, pose_array(types, t, rig.lidar.frame_id, xy)
            )
        elif (camera := self._camera_of(message.topic)) is not None:
            boxes = decode_boxes(message.data)
            frame = camera_frame(camera)
            detections = detections_2d(types, boxes, frame)
            self._write(detections_topic(camera.name), DETECTION_2D_ARRAY, t, detections)
            if camera.name in self._described:
                assert not isinstance(camera, CylindricalCamera)
                info = camera_info(types, camera, boxes.stamp_ns, frame)
                self._write(camera_info_topic(camera.name), CAMERA_INFO, t, info)
        else:
            self.left_out[message.topic] += 1

    def _camera_of(self, topic: str) -> CameraModel | None:
        return next((c for n, c in self._cameras.items() if topic == boxes_topic(n)), None)


def calibration_path(out: Path, storage: BagStorage) -> Path:
    """Where the rig's calibration YAML goes beside the bag ``out``."""
    if storage == "ros1":
        return out.with_name(out.name.removesuffix(".bag") + ".calibration.yaml")
    return out / CALIBRATION_NAME


def export_bag(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    storage: BagStorage = "mcap",
) -> ExportSummary:
    """Convert rangeteach MCAP files (one rig) into the bag ``out`` (which must not exist)."""
    paths = [Path(p) for p in inputs]
    out = Path(out)
    if not paths:
        raise ValueError("convert needs at least one input file")
    if out.exists():
        raise FileExistsError(f"{out} exists: give a new path")
    if storage == "ros1" and out.suffix != ".bag":
        raise ValueError(f"a ROS 1 bag must be named *.bag, got {out}")
    rig = _common_rig(paths)
    sink: _Sink = _Ros1Sink(out) if storage == "ros1" else _Ros2Sink(out, storage)
    exporter = _Exporter(sink, rig)
    try:
        with ExitStack() as stack:
            logs = [stack.enter_context(McapLog(p)) for p in paths]
            for message in _merged(logs):
                exporter.add(message)
    finally:
        sink.close()
    calibration = calibration_path(out, storage)
    body = CalibrationFile(cameras=rig.cameras).model_dump(mode="json", exclude={"extrinsics"})
    calibration.write_text(yaml.safe_dump(body, sort_keys=False))
    if exporter.left_out:
        _log.info("left out (no standard ROS message): %s", dict(exporter.left_out))
    return ExportSummary(out, calibration, exporter.written, exporter.left_out, exporter.skipped)
