"""The ROS 2 message definitions of one distribution, and CDR bytes in and out.

rosbags carries the standard interfaces of Humble and Jazzy; vision_msgs (4.1, the same on
both) and people_msgs (the ROS 2 port of wg-perception/people, what social navigation
layers read) are not among them and are registered here from their ``.msg`` text, so their
RIHS01 type hashes are computed from the same definitions a ROS build hashes.
"""

from __future__ import annotations

from typing import Any, Literal

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

RosDistro = Literal["humble", "jazzy"]
HUMBLE_TYPE_HASH = "TypeHashNotSupported"  # Humble's rmw_zenoh keys carry this, not a hash

LASER_SCAN = "sensor_msgs/msg/LaserScan"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DETECTION_2D_ARRAY = "vision_msgs/msg/Detection2DArray"
DETECTION_3D_ARRAY = "vision_msgs/msg/Detection3DArray"
PEOPLE = "people_msgs/msg/People"

_STORES: dict[RosDistro, Stores] = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}

# vision_msgs 4.1 (Humble, Jazzy), in dependency order.
VISION_MSGS: tuple[tuple[str, str], ...] = (
    ("vision_msgs/msg/Point2D", "float64 x\nfloat64 y\n"),
    ("vision_msgs/msg/Pose2D", "vision_msgs/Point2D position\nfloat64 theta\n"),
    (
        "vision_msgs/msg/BoundingBox2D",
        "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    ),
    ("vision_msgs/msg/BoundingBox3D", "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n"),
    ("vision_msgs/msg/ObjectHypothesis", "string class_id\nfloat64 score\n"),
    (
        "vision_msgs/msg/ObjectHypothesisWithPose",
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "vision_msgs/msg/Detection2D",
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nstring id\n",
    ),
    (
        "vision_msgs/msg/Detection2DArray",
        "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    ),
    (
        "vision_msgs/msg/Detection3D",
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n",
    ),
    (
        "vision_msgs/msg/Detection3DArray",
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
    ),
)


# people_msgs (wg-perception/people, ros2 branch; the same on Humble and Jazzy).
PEOPLE_MSGS: tuple[tuple[str, str], ...] = (
    (
        "people_msgs/msg/Person",
        "string name\ngeometry_msgs/Point position\ngeometry_msgs/Point velocity\n"
        "float64 reliability\nstring[] tagnames\nstring[] tags\n",
    ),
    ("people_msgs/msg/People", "std_msgs/Header header\npeople_msgs/Person[] people\n"),
)


class RosMessageError(ValueError):
    """Bytes that are not a valid CDR message of the expected type."""


class RosTypes:
    """The message classes of one ROS 2 distribution; ``encode``/``decode`` CDR bytes.

    Build one per process part that needs it (the first use of a type costs ~15 ms) and
    keep it: it holds no state beyond the definitions.
    """

    def __init__(self, distro: RosDistro = "jazzy") -> None:
        self.distro = distro
        self._store = get_typestore(_STORES[distro])
        for name, text in (*VISION_MSGS, *PEOPLE_MSGS):
            if name not in self._store.types:  # a newer rosbags may ship it
                self._store.register(get_types_from_msg(text, name))

    @property
    def store(self) -> Any:
        """The rosbags typestore itself (bag readers and writers take it)."""
        return self._store

    def cls(self, msgtype: str) -> Any:
        """The dataclass of ``msgtype`` (e.g. ``sensor_msgs/msg/LaserScan``)."""
        return self._store.types[msgtype]

    def encode(self, message: Any, msgtype: str) -> bytes:
        """CDR bytes (little-endian, with the 4-byte encapsulation header)."""
        return bytes(self._store.serialize_cdr(message, msgtype))

    def decode(self, data: bytes, msgtype: str) -> Any:
        """The message in ``data``; RosMessageError when the bytes are not one."""
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise RosMessageError(f"not CDR ({len(data)} bytes, header {data[:4].hex()})")
        try:
            return self._store.deserialize_cdr(data, msgtype)
        except Exception as err:  # rosbags raises struct, index and value errors alike
            raise RosMessageError(f"malformed {msgtype}: {type(err).__name__}: {err}") from err

    def type_hash(self, msgtype: str) -> str:
        """What rmw_zenoh puts in this type's keys: RIHS01_<sha256>, or Humble's placeholder."""
        if self.distro == "humble":
            return HUMBLE_TYPE_HASH
        return str(self._store.hash_rihs01(msgtype))

    def definition(self, msgtype: str) -> str:
        """The full ``ros2msg`` definition text, as a rosbag2 MCAP schema stores it."""
        text, _md5 = self._store.generate_msgdef(msgtype, ros_version=2)
        return str(text)


def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_`` (rmw_zenoh keys)."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ros_time(types: RosTypes, ns: int) -> Any:
    """Nanoseconds -> builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return types.cls("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)


def header(types: RosTypes, ns: int, frame_id: str) -> Any:
    return types.cls("std_msgs/msg/Header")(stamp=ros_time(types, ns), frame_id=frame_id)
