"""The messages rangeteach sends over Zenoh: versioned, with explicit encodings; no Zenoh here.

Each message class has ``ENCODING`` (the Zenoh encoding string to send it with),
``encode() -> bytes`` and ``decode(data) -> message``. Decoders raise ``MessageError`` with
the reason on any bad input, never another exception: a garbage payload is a counted drop
for the receiver, not a crash.

Binary messages (``Keyframe``, ``WeightsBundle``) start with a 4-byte magic, a u16 version
and a u32 length of the part after it (little-endian); a later part of more than one is
preceded by its own u32 length, and a decoder reads every version up to its own, as the
JSON ones do. ``ScanMsg`` is the dataset's
``/scan/raw`` payload byte for byte (it carries its own u16 version), so a received scan
can be logged without re-encoding. JSON messages are objects with ``"v"``, the message's
version (1 unless its class says otherwise, and its ``ENCODING`` names it too); decoders
read every version up to their own, each with the fields it had (fields added later take
their defaults), and reject newer versions and unknown fields. Nested dataset payloads
(boxes, odometry, truth) are embedded verbatim as the dataset writes them
(``common.data.dataset``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar
from urllib.parse import quote, unquote

import numpy as np
import orjson
from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    FiniteFloat,
    JsonValue,
    StringConstraints,
    ValidationError,
    model_validator,
)
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic_core import SchemaSerializer, SchemaValidator

from common.data.dataset import (
    decode_box_truth,
    decode_boxes,
    decode_odometry,
    decode_people_truth,
    decode_scan_history,
    decode_scan_raw,
    encode_box_truth,
    encode_boxes,
    encode_odometry,
    encode_people_truth,
    encode_scan_history,
    encode_scan_raw,
)
from common.data.frame import CameraBoxes, Frame, GroundTruth, Scan
from common.data.sensors import Rig
from common.names import check_name

WIRE_VERSION = 1

_BINARY = "application/octet-stream"
_JSON = "application/json"
# magic, version, length of the first part (header or manifest) that follows
_FRAMING = struct.Struct("<4sHI")
_LENGTH = struct.Struct("<I")  # of a later part, where a message has more than two
_KEYFRAME_MAGIC = b"RTKF"
_BUNDLE_MAGIC = b"RTWB"
_SIGNED_MAGIC = b"RTSG"
_KEYFRAME_FIELDS = frozenset({"robot", "boot", "seq", "rig", "boxes", "odometry", "truth"})
_JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_STAMP_DIGITS = re.compile(r"[0-9]{1,19}")  # nanoseconds until the year 2262
_T = TypeVar("_T")


class MessageError(ValueError):
    """A payload that is not a valid message (or a message that cannot be encoded)."""


def _encoding(base: str, name: str, version: int = WIRE_VERSION) -> str:
    return f"{base};rangeteach.{name}/{version}"


# ---------------------------------------------------------------- shared decoding


@contextmanager
def _decoding(what: str) -> Iterator[None]:
    """Turn whatever malformed input raises into MessageError naming the message."""
    try:
        yield
    except MessageError as err:
        if str(err).startswith(f"{what}:"):
            raise
        raise MessageError(f"{what}: {err}") from err
    except ValidationError as err:
        raise MessageError(f"{what}: {_describe(err)}") from err
    except Exception as err:  # bad bytes must never escape as anything but MessageError
        raise MessageError(f"{what}: {type(err).__name__}: {err}") from err


def _describe(err: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(part) for part in e['loc']) or 'value'}: {e['msg']}" for e in err.errors()
    )


def _as_bytes(data: object) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    raise MessageError(f"payload must be bytes, got {type(data).__name__}")


def _load_object(data: object) -> dict[str, Any]:
    """A JSON object of this wire version, without its ``v``."""
    obj, _ = _load_versioned(data, WIRE_VERSION)
    return obj


def _load_versioned(data: object, newest: int) -> tuple[dict[str, Any], int]:
    """A JSON object of a version from 1 to ``newest``, without its ``v``, and that version."""
    obj = orjson.loads(_as_bytes(data))
    if not isinstance(obj, dict):
        raise MessageError(f"expected a JSON object, got {type(obj).__name__}")
    version = obj.pop("v", None)
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= newest:
        known = WIRE_VERSION if newest == WIRE_VERSION else f"1 to {newest}"
        raise MessageError(f"unsupported version {version!r} (this reader knows {known})")
    return obj, version


def _frame_binary(magic: bytes, first: bytes, rest: bytes, version: int = WIRE_VERSION) -> bytes:
    return _FRAMING.pack(magic, version, len(first)) + first + rest


def _unframe_binary(data: object, magic: bytes) -> tuple[bytes, bytes]:
    """(first part, rest) of a framed binary message of this wire version."""
    _, first, rest = _unframe_versioned(data, magic, WIRE_VERSION)
    return first, rest


def _unframe_versioned(data: object, magic: bytes, newest: int) -> tuple[int, bytes, bytes]:
    """(version, first part, rest) of a framed binary message of a version 1 to ``newest``."""
    raw = _as_bytes(data)
    if len(raw) < _FRAMING.size:
        raise MessageError(f"{len(raw)} bytes is shorter than the {_FRAMING.size}-byte framing")
    found, version, first_len = _FRAMING.unpack_from(raw)
    if found != magic:
        raise MessageError(f"magic {found!r} is not {magic!r}")
    if not 1 <= version <= newest:
        known = WIRE_VERSION if newest == WIRE_VERSION else f"1 to {newest}"
        raise MessageError(f"unsupported version {version} (this reader knows {known})")
    end = _FRAMING.size + first_len
    if end > len(raw):
        raise MessageError(f"truncated: header of {first_len} bytes, {len(raw)} bytes in all")
    return version, raw[_FRAMING.size : end], raw[end:]


def _length_prefixed(part: bytes) -> bytes:
    return _LENGTH.pack(len(part)) + part


def _split_length_prefixed(data: bytes, what: str, limit: int) -> tuple[bytes, bytes]:
    """(part, rest) of ``data`` that starts with a u32 length and that many bytes."""
    if len(data) < _LENGTH.size:
        raise MessageError(f"truncated: no length of the {what}")
    (length,) = _LENGTH.unpack_from(data)
    _check_size(what, length, limit)
    end = _LENGTH.size + length
    if end > len(data):
        raise MessageError(f"truncated: {what} of {length} bytes, {len(data) - _LENGTH.size} left")
    return data[_LENGTH.size : end], data[end:]


def _check_size(what: str, size: int, limit: int) -> None:
    if size > limit:
        raise MessageError(f"{what} of {size} bytes exceeds the limit of {limit}")


def _require_int(obj: Mapping[str, Any], key: str, *, minimum: int = 0) -> int:
    value = obj[key]
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise MessageError(f"{key} must be an integer >= {minimum}, got {value!r}")
    return value


def _require_str(obj: Mapping[str, Any], key: str) -> str:
    value = obj[key]
    if not isinstance(value, str):
        raise MessageError(f"{key} must be a string, got {type(value).__name__}")
    return value


def _exact_fields(obj: Mapping[str, Any], expected: frozenset[str]) -> None:
    missing, unknown = expected - obj.keys(), obj.keys() - expected
    if missing or unknown:
        raise MessageError(f"missing fields {sorted(missing)}, unknown fields {sorted(unknown)}")


def _check_scan(scan: Scan) -> None:
    if not (math.isfinite(scan.angle_min) and math.isfinite(scan.angle_increment)):
        raise MessageError("scan angles must be finite")
    if not scan.angle_increment > 0 or len(scan.ranges) == 0:
        raise MessageError("scan needs angle_increment > 0 and at least one beam")
    if not (scan.range_max > scan.range_min >= 0) or math.isnan(scan.range_max):
        raise MessageError(f"scan range limits [{scan.range_min}, {scan.range_max}] are invalid")
    if scan.stamp_ns < 0:
        raise MessageError(f"scan stamp {scan.stamp_ns} is negative")


def _embedded(obj: object, decoder: Callable[[bytes], _T]) -> _T:
    """Decode a dataset payload embedded in a message with the dataset's own decoder."""
    return decoder(orjson.dumps(obj))


# ---------------------------------------------------------------- sensor streams


@dataclasses.dataclass(frozen=True, eq=False)
class ScanMsg:
    """One scan, every scan: exactly the dataset's ``/scan/raw`` bytes."""

    ENCODING: ClassVar[str] = _encoding(_BINARY, "ScanRaw")

    scan: Scan

    def encode(self) -> bytes:
        with _decoding("ScanMsg"):
            _check_scan(self.scan)
            return encode_scan_raw(self.scan)

    @classmethod
    def decode(cls, data: bytes, *, frame_id: str = "laser") -> Self:
        """``frame_id`` is not on the wire: the receiver knows the robot's rig."""
        with _decoding("ScanMsg"):
            scan = decode_scan_raw(_as_bytes(data), frame_id)
            _check_scan(scan)
            return cls(scan)


@dataclasses.dataclass(frozen=True, eq=False)
class BoxesMsg:
    """One camera frame's person boxes: exactly the dataset's CameraBoxes payload."""

    ENCODING: ClassVar[str] = _encoding(_JSON, "CameraBoxes")

    boxes: CameraBoxes

    def encode(self) -> bytes:
        with _decoding("BoxesMsg"):
            return encode_boxes(self.boxes)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding("BoxesMsg"):
            return cls(decode_boxes(_as_bytes(data)))


_DETECTION_FIELDS = frozenset({"robot", "stamp_ns", "model_version", "xy", "scores", "latency_ms"})


@dataclasses.dataclass(frozen=True, eq=False)
class DetectionsMsg:
    """The detector's output for one scan, in the LiDAR frame (REP-103), sorted by score."""

    ENCODING: ClassVar[str] = _encoding(_JSON, "Detections")

    robot: str
    stamp_ns: int
    model_version: int | None
    xy: np.ndarray  # (D, 2) float32, m
    scores: np.ndarray  # (D,) float32, [0, 1]
    latency_ms: float  # scan stamp to detections out

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")
        xy = np.ascontiguousarray(self.xy, dtype=np.float32).reshape(-1, 2)  # (D, 2)
        scores = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)  # (D,)
        if len(xy) != len(scores):
            raise MessageError(f"{len(xy)} positions but {len(scores)} scores")
        if not (np.isfinite(xy).all() and np.isfinite(scores).all()):
            raise MessageError("detections must be finite")
        if not (math.isfinite(self.latency_ms) and self.latency_ms >= 0):
            raise MessageError(f"latency_ms must be finite and >= 0, got {self.latency_ms}")
        if self.stamp_ns < 0 or (self.model_version is not None and self.model_version < 0):
            raise MessageError("stamp_ns and model_version must be >= 0")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "scores", scores)

    def encode(self) -> bytes:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return orjson.dumps({"v": WIRE_VERSION, **fields}, option=_JSON_OPTIONS)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding("DetectionsMsg"):
            obj = _load_object(data)
            _exact_fields(obj, _DETECTION_FIELDS)
            version = obj["model_version"]
            latency = obj["latency_ms"]
            if not isinstance(latency, (int, float)) or isinstance(latency, bool):
                raise MessageError(f"latency_ms must be a number, got {latency!r}")
            xy = np.array(obj["xy"] if obj["xy"] else np.empty((0, 2)), dtype=np.float32)
            if xy.ndim != 2 or xy.shape[1] != 2:
                raise MessageError(f"xy has shape {xy.shape}, expected (D, 2)")
            return cls(
                robot=_require_str(obj, "robot"),
                stamp_ns=_require_int(obj, "stamp_ns"),
                model_version=None if version is None else _require_int(obj, "model_version"),
                xy=xy,
                scores=np.array(obj["scores"], dtype=np.float32),
                latency_ms=float(latency),
            )


@dataclasses.dataclass(frozen=True, eq=False)
class SimTruthMsg:
    """The simulator's ground truth of one scan: who stood where (never from a real robot).

    Published by the simulated ROS 2 robot beside its sensor topics and joined by the
    trainer to the keyframe of the same robot and stamp (``sim_truth``): truth reaches the
    trainer from the simulator, never through the edge's data path. Layout
    ``{v, robot, truth}`` with ``truth`` the dataset's people-truth payload.
    """

    ENCODING: ClassVar[str] = _encoding(_JSON, "SimTruth")

    robot: str
    truth: GroundTruth

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")

    def encode(self) -> bytes:
        with _decoding("SimTruthMsg"):
            return orjson.dumps(
                {
                    "v": WIRE_VERSION,
                    "robot": self.robot,
                    "truth": orjson.Fragment(encode_people_truth(self.truth)),
                }
            )

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding("SimTruthMsg"):
            obj = _load_object(data)
            _exact_fields(obj, frozenset({"robot", "truth"}))
            return cls(_require_str(obj, "robot"), _embedded(obj["truth"], decode_people_truth))


_TRACK_FIELDS = frozenset(
    {
        "robot",
        "stamp_ns",
        "frame_id",
        "model_version",
        "odom_pose",
        "ids",
        "states",
        "scores",
        "static",
        "xy",
        "velocity",
        "covariance",
    }
)
TRACK_STATES = frozenset({"tentative", "confirmed", "lost"})
_FRAME_ID = re.compile(r"[A-Za-z0-9_/.\-]{1,128}")


@dataclasses.dataclass(frozen=True, eq=False)
class TracksMsg:
    """The people tracks after one detected scan, in that scan's frame and stamp.

    Positions, ground velocities (the robot's own motion taken out, in the scan frame's
    axes) and the state covariances of ``[x, y, vx, vy]`` in that frame; ``odom_pose`` is
    the LiDAR's pose ``[x, y, yaw]`` in the odometry frame the tracker works in (None: no
    odometry, the LiDAR frame stood in for it). ``static``: flagged as a static false
    positive (still for long, in a camera's view, never boxed). Every track is here,
    tentative ones included: consumers pick by ``states``.
    """

    ENCODING: ClassVar[str] = _encoding(_JSON, "Tracks")

    robot: str
    stamp_ns: int
    frame_id: str
    model_version: int | None
    odom_pose: tuple[float, float, float] | None
    ids: np.ndarray  # (T,) int64, > 0, unique
    states: tuple[str, ...]  # (T,) tentative | confirmed | lost
    scores: np.ndarray  # (T,) float32, [0, 1]
    static: np.ndarray  # (T,) bool
    xy: np.ndarray  # (T, 2) float32, m
    velocity: np.ndarray  # (T, 2) float32, m/s
    covariance: np.ndarray  # (T, 4, 4) float32

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")
        if not isinstance(self.frame_id, str) or not _FRAME_ID.fullmatch(self.frame_id):
            raise MessageError(f"frame_id {self.frame_id!r} is not a TF frame name")
        ids = np.ascontiguousarray(self.ids, dtype=np.int64).reshape(-1)  # (T,)
        n = len(ids)
        arrays = {
            "scores": np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1),
            "xy": np.ascontiguousarray(self.xy, dtype=np.float32).reshape(-1, 2),
            "velocity": np.ascontiguousarray(self.velocity, dtype=np.float32).reshape(-1, 2),
            "covariance": np.ascontiguousarray(self.covariance, dtype=np.float32).reshape(-1, 4, 4),
        }
        static = np.asarray(self.static)
        if static.dtype != np.bool_:
            raise MessageError(f"static must be booleans, got {static.dtype}")
        static = static.reshape(-1)
        lengths = {name: len(a) for name, a in arrays.items()} | {
            "states": len(self.states),
            "static": len(static),
        }
        if any(length != n for length in lengths.values()):
            raise MessageError(f"{n} ids but {lengths}")
        if not all(np.isfinite(a).all() for a in arrays.values()):
            raise MessageError("tracks must be finite")
        if n and (ids.min() <= 0 or len(np.unique(ids)) != n):
            raise MessageError("track ids must be unique and > 0")
        unknown = set(self.states) - TRACK_STATES
        if unknown:
            raise MessageError(f"unknown track states {sorted(unknown)}")
        pose = self.odom_pose
        if pose is not None and (len(pose) != 3 or not all(math.isfinite(v) for v in pose)):
            raise MessageError(f"odom_pose must be 3 finite numbers, got {pose!r}")
        if self.stamp_ns < 0 or (self.model_version is not None and self.model_version < 0):
            raise MessageError("stamp_ns and model_version must be >= 0")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "static", static)
        object.__setattr__(self, "states", tuple(self.states))
        if pose is not None:
            object.__setattr__(self, "odom_pose", tuple(float(v) for v in pose))
        for name, array in arrays.items():
            object.__setattr__(self, name, array)

    def encode(self) -> bytes:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return orjson.dumps({"v": WIRE_VERSION, **fields}, option=_JSON_OPTIONS)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding("TracksMsg"):
            obj = _load_object(data)
            _exact_fields(obj, _TRACK_FIELDS)
            version, pose = obj["model_version"], obj["odom_pose"]
            states = obj["states"]
            if not isinstance(states, list) or not all(isinstance(s, str) for s in states):
                raise MessageError("states must be a list of strings")
            if pose is not None and not (
                isinstance(pose, list)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pose)
            ):
                raise MessageError(f"odom_pose must be null or numbers, got {pose!r}")
            ids = obj["ids"]
            if not isinstance(ids, list) or not all(
                isinstance(i, int) and not isinstance(i, bool) for i in ids
            ):
                raise MessageError("ids must be a list of integers")
            static = obj["static"]
            if not isinstance(static, list) or not all(isinstance(b, bool) for b in static):
                raise MessageError("static must be a list of booleans")
            return cls(
                robot=_require_str(obj, "robot"),
                stamp_ns=_require_int(obj, "stamp_ns"),
                frame_id=_require_str(obj, "frame_id"),
                model_version=None if version is None else _require_int(obj, "model_version"),
                odom_pose=None if pose is None else tuple(pose),
                ids=np.array(ids, dtype=np.int64),
                states=tuple(states),
                scores=_numbers(obj["scores"], (-1,)),
                static=np.array(static, dtype=bool),
                xy=_numbers(obj["xy"], (-1, 2)),
                velocity=_numbers(obj["velocity"], (-1, 2)),
                covariance=_numbers(obj["covariance"], (-1, 4, 4)),
            )


def _numbers(value: object, shape: tuple[int, ...]) -> np.ndarray:
    """A JSON list of numbers (nested to ``shape``, -1 any length) as float32."""
    if not isinstance(value, list):
        raise MessageError(f"expected a list, got {type(value).__name__}")
    array = np.array(value if value else np.empty((0, *shape[1:])), dtype=np.float32)
    if array.ndim != len(shape) or array.shape[1:] != shape[1:]:
        raise MessageError(f"shape {array.shape}, expected {shape}")
    return array


# ---------------------------------------------------------------- uplink


class RigCache:
    """Validated rigs by their JSON, so a stream of keyframes validates each rig once.

    A pinhole camera's validation costs milliseconds (the fold-back search); the rig of a
    robot rarely changes. Bounded, thread-safe.
    """

    def __init__(self, max_entries: int = 32) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self._max = max_entries
        self._rigs: OrderedDict[bytes, Rig] = OrderedDict()
        self._lock = threading.Lock()

    def rig(self, obj: object) -> Rig:
        """The Rig of a parsed JSON object (pydantic's ValidationError if it is none)."""
        key = orjson.dumps(obj, option=orjson.OPT_SORT_KEYS)
        with self._lock:
            known = self._rigs.get(key)
            if known is not None:
                self._rigs.move_to_end(key)
                return known
        rig = Rig.model_validate(obj)
        with self._lock:
            self._rigs[key] = rig
            while len(self._rigs) > self._max:
                self._rigs.popitem(last=False)
        return rig


@dataclasses.dataclass(frozen=True, eq=False)
class Keyframe:
    """One frame uplinked to the trainer: scan, paired boxes, odometry, calibration.

    ``(robot, boot, seq)`` is unique forever (``boot`` is random per edge start), so the
    trainer dedupes resends by it. ``frame.truth`` is set only by the simulator;
    ``frame.history`` (the scans before this one, for multi-scan models) only where the edge
    sends one.
    Wire layout: b"RTKF", u16 version, u32 header length, JSON header
    ``{robot, boot, seq, rig, boxes: [{boxes, truth}], odometry, truth}``, then in version 1
    the ScanRaw bytes (the rest); version 2 added the history: u32 ScanRaw length, the ScanRaw
    bytes, then the ScanHistory bytes (``common.data.dataset``; the rest, empty when none).
    Version 1 reads as a keyframe without history.
    """

    VERSION: ClassVar[int] = 2
    ENCODING: ClassVar[str] = _encoding(_BINARY, "Keyframe", VERSION)

    robot: str
    boot: str
    seq: int
    rig: Rig
    frame: Frame

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")
        check_name(self.boot, "boot")
        if isinstance(self.seq, bool) or not isinstance(self.seq, int) or self.seq < 0:
            raise MessageError(f"seq must be an integer >= 0, got {self.seq!r}")
        scan, lidar = self.frame.scan, self.rig.lidar
        _check_scan(scan)
        if scan.frame_id != lidar.frame_id or len(scan.ranges) != lidar.beams:
            raise MessageError(
                f"scan ({scan.frame_id!r}, {len(scan.ranges)} beams) does not match the rig's "
                f"LiDAR ({lidar.frame_id!r}, {lidar.beams} beams)"
            )
        cameras = {c.name for c in self.rig.cameras}
        unknown = [b.camera for b in self.frame.boxes if b.camera not in cameras]
        if unknown:
            raise MessageError(f"boxes of cameras {unknown} not in the rig {sorted(cameras)}")

    def encode(self) -> bytes:
        with _decoding("Keyframe"):
            frame = self.frame
            header = {
                "robot": self.robot,
                "boot": self.boot,
                "seq": self.seq,
                "rig": orjson.Fragment(self.rig.model_dump_json()),
                "boxes": [_boxes_entry(b) for b in frame.boxes],
                "odometry": None
                if frame.odometry is None
                else orjson.Fragment(encode_odometry(frame.odometry)),
                "truth": None
                if frame.truth is None
                else orjson.Fragment(encode_people_truth(frame.truth)),
            }
            history = b"" if frame.history is None else encode_scan_history(frame.history)
            rest = _length_prefixed(encode_scan_raw(frame.scan)) + history
            return _frame_binary(_KEYFRAME_MAGIC, orjson.dumps(header), rest, self.VERSION)

    @classmethod
    def decode(cls, data: bytes, *, rigs: RigCache | None = None) -> Self:
        """Pass a ``RigCache`` when decoding a stream (validating a rig can take ms)."""
        with _decoding("Keyframe"):
            version, head, scan_raw = _unframe_versioned(data, _KEYFRAME_MAGIC, cls.VERSION)
            history = b""
            if version >= 2:
                scan_raw, history = _split_length_prefixed(scan_raw, "scan", MAX_SIGNED_BODY_BYTES)
            obj = orjson.loads(head)
            if not isinstance(obj, dict):
                raise MessageError("header is not a JSON object")
            _exact_fields(obj, _KEYFRAME_FIELDS)
            rig = Rig.model_validate(obj["rig"]) if rigs is None else rigs.rig(obj["rig"])
            if not isinstance(obj["boxes"], list):
                raise MessageError("boxes must be a list")
            frame = Frame(
                scan=decode_scan_raw(scan_raw, rig.lidar.frame_id),
                history=decode_scan_history(history, rig.lidar.beams) if history else None,
                boxes=tuple(_boxes_from_entry(entry) for entry in obj["boxes"]),
                odometry=None
                if obj["odometry"] is None
                else _embedded(obj["odometry"], decode_odometry),
                truth=None
                if obj["truth"] is None
                else _embedded(obj["truth"], decode_people_truth),
            )
            return cls(
                robot=_require_str(obj, "robot"),
                boot=_require_str(obj, "boot"),
                seq=_require_int(obj, "seq"),
                rig=rig,
                frame=frame,
            )


def _boxes_entry(boxes: CameraBoxes) -> dict[str, orjson.Fragment | None]:
    truth = boxes.truth
    return {
        "boxes": orjson.Fragment(encode_boxes(boxes)),
        "truth": None
        if truth is None
        else orjson.Fragment(encode_box_truth(boxes.stamp_ns, truth)),
    }


def _boxes_from_entry(entry: object) -> CameraBoxes:
    if not isinstance(entry, dict) or entry.keys() != {"boxes", "truth"}:
        raise MessageError("each boxes entry must be {boxes, truth}")
    boxes = _embedded(entry["boxes"], decode_boxes)
    if entry["truth"] is None:
        return boxes
    stamp_ns, truth = _embedded(entry["truth"], decode_box_truth)
    if stamp_ns != boxes.stamp_ns or len(truth.box_person_ids) != len(boxes.boxes):
        raise MessageError(f"box truth of camera {boxes.camera!r} does not match its boxes")
    return dataclasses.replace(boxes, truth=truth)


# ---------------------------------------------------------------- JSON control messages

_STRICT_JSON = ConfigDict(extra="forbid")


def _name(what: str) -> AfterValidator:
    return AfterValidator(lambda value: check_name(value, what))


RobotName = Annotated[str, _name("robot")]
ChannelName = Annotated[str, _name("channel")]
TrainerName = Annotated[str, _name("trainer")]
BootId = Annotated[str, _name("boot")]
Sha256 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
Version = Annotated[int, Field(ge=0)]
Stamp = Annotated[int, Field(ge=0)]
MAX_TEXT = 2000
# Free text (reasons, errors) is cut, not refused: a long exception text must not turn a
# report of a failure into a second failure.
Text = Annotated[str, AfterValidator(lambda text: text[:MAX_TEXT])]


class _JsonMessage:
    """encode/decode of a pydantic dataclass as a versioned JSON object.

    ``VERSION`` is raised when a message gains fields (``ADDED_IN`` says which version added
    each, and they need defaults), so that a reader of the old version refuses the new one
    instead of misreading it, and a new reader still reads what old senders send.
    """

    ENCODING: ClassVar[str]
    VERSION: ClassVar[int] = WIRE_VERSION
    ADDED_IN: ClassVar[Mapping[str, int]] = {}
    __pydantic_validator__: ClassVar[SchemaValidator]
    __pydantic_serializer__: ClassVar[SchemaSerializer]

    def encode(self) -> bytes:
        fields = self.__pydantic_serializer__.to_python(self, mode="json")
        return orjson.dumps({"v": self.VERSION, **fields})

    @classmethod
    def _check_version(cls, obj: Mapping[str, Any], version: int) -> None:
        """Refuse fields that ``version`` of the message did not have."""
        later = sorted(k for k in obj if cls.ADDED_IN.get(k, WIRE_VERSION) > version)
        if later:
            raise MessageError(f"fields {later} are not in version {version}")

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding(cls.__name__):
            obj, version = _load_versioned(data, cls.VERSION)
            cls._check_version(obj, version)
            message = cls.__pydantic_validator__.validate_python(obj)
            if not isinstance(message, cls):
                raise MessageError(f"decoded {type(message).__name__}, not {cls.__name__}")
            return message


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class FrameAck(_JsonMessage):
    """Trainer -> edge: these keyframes of this boot are on the trainer's disk."""

    ENCODING: ClassVar[str] = _encoding(_JSON, "FrameAck")

    robot: RobotName
    boot: BootId
    seqs: tuple[Annotated[int, Field(ge=0)], ...]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class PinnedVersion:
    version: Version
    sha256: Sha256


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class StagedVersion:
    """A version a round published to the channel's canary robots only (a staged rollout)."""

    version: Version
    sha256: Sha256
    robots: tuple[RobotName, ...]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class Announce(_JsonMessage):
    """A channel's whole state: any one announcement suffices to catch up.

    ``activation`` increases with every activation, rollback, pin change and staged
    rollout's stage, promotion or halt, so an edge can ignore an announcement older than
    the one it acted on.

    Version 2 added ``by_operator``: the active version was chosen by an operator (a
    rollback), not published by a round. An edge puts a round's new version on probation
    but takes an operator's choice, like a pin, at once.

    Version 3 added ``staged`` (a round's version that only the canary robots it names run
    until it is promoted to all) and ``recalled`` (the canaries of a halted rollout: they
    go back to the active version at once, as they ran it before the staged one).

    Version 4 added ``expires_ns``: after it an edge ignores the announcement (a replayed
    old state cannot steer an edge that has none of its own). From version 4 on an
    announcement travels only inside a ``SignedMessage`` of the trainer's key
    (``common.wire.control``).
    """

    VERSION: ClassVar[int] = 4
    ADDED_IN: ClassVar[Mapping[str, int]] = {
        "by_operator": 2,
        "staged": 3,
        "recalled": 3,
        "expires_ns": 4,
    }
    ENCODING: ClassVar[str] = _encoding(_JSON, "Announce", VERSION)

    channel: ChannelName
    active: Version
    sha256: Sha256
    pins: Mapping[RobotName, PinnedVersion]
    activation: Annotated[int, Field(ge=0)]
    stamp_ns: Stamp
    trainer: TrainerName
    by_operator: bool = False
    staged: StagedVersion | None = None
    recalled: tuple[RobotName, ...] = ()
    expires_ns: Stamp | None = None  # None: an announcement of before version 4

    def wanted(self, robot: str) -> tuple[int, str]:
        """(version, sha256) that ``robot`` must run: its pin if any, else the staged version
        if it is one of its canaries, else the active one."""
        pin = self.pins.get(robot)
        if pin is not None:
            return (pin.version, pin.sha256)
        if self.canary(robot):
            assert self.staged is not None
            return (self.staged.version, self.staged.sha256)
        return (self.active, self.sha256)

    def canary(self, robot: str) -> bool:
        """Whether ``robot`` is to run the staged version (it is a canary and has no pin)."""
        return self.staged is not None and robot in self.staged.robots and robot not in self.pins

    def chosen_by_operator(self, robot: str) -> bool:
        """Whether an operator chose what ``robot`` must run (its pin, or a rollback); a
        canary's staged version is a round's, whoever chose the active one."""
        if robot in self.pins:
            return True
        return self.by_operator and not self.canary(robot)

    def without_probation(self, robot: str) -> bool:
        """Whether ``robot`` is to run what it must at once: an operator's choice, or the
        active version a halted rollout recalls it to (it ran that one before)."""
        return self.chosen_by_operator(robot) or (robot in self.recalled and not self.canary(robot))


EventKind = Literal[
    "started",
    "activated",
    "refused",
    "fallback",
    "fetch_failed",
    "probation_started",
    "probation_passed",
    "probation_refused",
    "rolled_back_collapse",
    "running",
]
_EVENT_KINDS_V1 = frozenset({"started", "activated", "refused", "fallback", "fetch_failed"})
_EVENT_KINDS_V2 = _EVENT_KINDS_V1 | {
    "probation_started",
    "probation_passed",
    "probation_refused",
    "rolled_back_collapse",
}
# What a robot reports when it will not run a version (the trainer marks them in the audit
# log, a staged rollout counts them as failures, the edge's metrics count them).
REFUSAL_KINDS: frozenset[EventKind] = frozenset(
    {"probation_refused", "refused", "fallback", "rolled_back_collapse"}
)
MAX_FIGURES = 32
FigureName = Annotated[str, StringConstraints(min_length=1, max_length=64)]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class ModelEvent(_JsonMessage):
    """Edge -> anyone: what the edge runs, and what it refused and why.

    Version 2 added the probation kinds, ``channel`` (whose version it is: the trainer marks
    a refusal in that channel's registry) and ``figures`` (the numbers behind a probation or
    collapse decision, by name). A version-1 event reads as one of no channel, no figures.

    Version 3 added the kind ``running``: what the edge runs, sent when a trainer appears,
    so that a restarted trainer learns which canary robots run a staged version.
    """

    VERSION: ClassVar[int] = 3
    ADDED_IN: ClassVar[Mapping[str, int]] = {"channel": 2, "figures": 2}
    ENCODING: ClassVar[str] = _encoding(_JSON, "ModelEvent", VERSION)

    robot: RobotName
    stamp_ns: Stamp
    kind: EventKind
    version: Version | None
    sha256: Sha256 | None
    reason: Text
    channel: ChannelName | None = None
    figures: Annotated[Mapping[FigureName, FiniteFloat], Field(max_length=MAX_FIGURES)] = (
        dataclasses.field(default_factory=dict)
    )

    @classmethod
    def _check_version(cls, obj: Mapping[str, Any], version: int) -> None:
        super()._check_version(obj, version)
        kinds = {1: _EVENT_KINDS_V1, 2: _EVENT_KINDS_V2}.get(version)
        if kinds is not None and obj.get("kind") not in kinds:
            raise MessageError(f"kind {obj.get('kind')!r} is not in version {version}")


RoundPhase = Literal["training", "validating", "published", "rejected", "superseded", "failed"]
ROUND_OUTCOMES: frozenset[str] = frozenset({"published", "rejected", "superseded", "failed"})


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class RoundProgress(_JsonMessage):
    """Trainer -> anyone: where a channel's fine-tuning round is.

    Put when a round starts, every ``progress_interval_s`` while it trains (``step`` of
    ``steps`` updates), when it validates (``step`` of ``steps`` versions: candidate, then
    active) and when it ends (``phase`` is the outcome, ``version`` the stored candidate,
    ``reason`` the gate's verdict or the failure). ``round`` counts this trainer's rounds
    of the channel since it started.
    """

    ENCODING: ClassVar[str] = _encoding(_JSON, "RoundProgress")

    channel: ChannelName
    trainer: TrainerName
    round: Annotated[int, Field(ge=1)]
    parent: Version
    phase: RoundPhase
    step: Annotated[int, Field(ge=0)]
    steps: Annotated[int, Field(ge=0)]
    version: Version | None
    stamp_ns: Stamp
    reason: Text = ""

    @property
    def finished(self) -> bool:
        return self.phase in ROUND_OUTCOMES


# ---------------------------------------------------------------- status

ServiceRole = Literal["edge", "trainer"]
MAX_STATUS_BYTES = 64 * 1024
MAX_STATUS_CHANNELS = 64
MAX_STATUS_COUNTERS = 64
MAX_STATUS_PROBLEMS = 8
ServiceName = Annotated[str, _name("service")]
StatusText = Annotated[str, AfterValidator(lambda text: text[:200])]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class ServiceStatus(_JsonMessage):
    """A service -> whoever asks ``rt/status/...`` (``rangeteach status``): what it runs,
    its health and a few counters.

    Unauthenticated and for display only: no receiver acts on it. ``versions``: the edge's
    channel and the version it runs (None: none yet), a trainer's channels and their active
    versions. ``counters`` by name (``edge.metrics.edge_status``' and
    ``trainer.metrics.trainer_status``' names: most are counters of the stats, ``drops``
    and ``refusals`` their sums), since the service started ``uptime_s`` ago. Every part
    is bounded, and so is the whole (``MAX_STATUS_BYTES``), so a reply can neither flood
    the asker nor its terminal.
    """

    ENCODING: ClassVar[str] = _encoding(_JSON, "ServiceStatus")

    role: ServiceRole
    name: ServiceName
    stamp_ns: Stamp
    uptime_s: Annotated[FiniteFloat, Field(ge=0.0)]
    healthy: bool
    problems: Annotated[tuple[StatusText, ...], Field(max_length=MAX_STATUS_PROBLEMS)] = ()
    versions: Annotated[
        Mapping[ChannelName, Version | None], Field(max_length=MAX_STATUS_CHANNELS)
    ] = dataclasses.field(default_factory=dict)
    counters: Annotated[Mapping[FigureName, FiniteFloat], Field(max_length=MAX_STATUS_COUNTERS)] = (
        dataclasses.field(default_factory=dict)
    )

    def encode(self) -> bytes:
        data = super().encode()
        _check_size("ServiceStatus", len(data), MAX_STATUS_BYTES)
        return data

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding(cls.__name__):
            _check_size("ServiceStatus", len(_as_bytes(data)), MAX_STATUS_BYTES)
        return super().decode(data)


# ---------------------------------------------------------------- weights


MIB = 1 << 20
# A manifest is a few kB; DROW3's weights and its ONNX file are about 6 MB each. The three
# together stay under zenoh's default rx/max_message_size (1 GiB), beyond which a message
# is dropped silently.
MAX_MANIFEST_BYTES = 1 * MIB
MAX_WEIGHTS_BYTES = 256 * MIB
MAX_ONNX_BYTES = 256 * MIB


@dataclasses.dataclass(frozen=True)
class WeightsBundle:
    """A model as it travels: manifest.json bytes (signed), model.safetensors bytes and,
    where the version has one, its model.onnx bytes (the manifest names their sha256).

    Layout: b"RTWB", u16 version, u32 manifest length, the manifest, then in version 1 the
    weights (the rest); version 2 added the ONNX file: u32 weights length, the weights,
    then the ONNX file (the rest, empty when there is none). Version 1 reads as a bundle
    without an ONNX file. Decoding checks only the framing and the sizes
    (``MAX_*_BYTES``); ``common.wire.signing`` and ``common.perception.weights`` verify.
    """

    VERSION: ClassVar[int] = 2
    ENCODING: ClassVar[str] = _encoding(_BINARY, "WeightsBundle", VERSION)

    manifest: bytes
    weights: bytes
    onnx: bytes | None = None

    def encode(self) -> bytes:
        with _decoding("WeightsBundle"):
            if not self.manifest or not self.weights or self.onnx == b"":
                raise MessageError("manifest, weights and an ONNX file must be non-empty")
            self._check_sizes()
            rest = _length_prefixed(self.weights) + (self.onnx or b"")
            return _frame_binary(_BUNDLE_MAGIC, self.manifest, rest, self.VERSION)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        with _decoding("WeightsBundle"):
            version, manifest, rest = _unframe_versioned(data, _BUNDLE_MAGIC, cls.VERSION)
            onnx = None
            if version == 1:
                weights = rest
            else:
                weights, rest = _split_length_prefixed(rest, "weights", MAX_WEIGHTS_BYTES)
                onnx = rest or None
            if not manifest or not weights:
                raise MessageError("manifest and weights must be non-empty")
            bundle = cls(manifest, weights, onnx)
            bundle._check_sizes()
            return bundle

    def _check_sizes(self) -> None:
        _check_size("manifest", len(self.manifest), MAX_MANIFEST_BYTES)
        _check_size("weights", len(self.weights), MAX_WEIGHTS_BYTES)
        _check_size("ONNX file", len(self.onnx or b""), MAX_ONNX_BYTES)


# ---------------------------------------------------------------- signed messages

MAX_SIGNED_BODY_BYTES = 4 * MIB  # a keyframe with its truth is tens of kB; an announcement less
MAX_SIGNATURE_TEXT = 128
MAX_CHAIN_LINKS = 8
MAX_LINK_BYTES = 1024


@dataclasses.dataclass(frozen=True)
class SignedMessage:
    """A message's exact bytes with an Ed25519 signature over them and, optionally, the
    chain of key rotations that leads from a key the receiver trusts to the signer.

    Layout: b"RTSG", u16 version, u32 length of the signature (ASCII
    ``ed25519:<key id>:<base64>``), the signature, then the body (u32 length and bytes),
    then each link of the chain (u32 length and bytes: an encoded ``SignedMessage`` whose
    body is a ``KeyRotation``). Decoding checks only the framing and the sizes: the
    receiver verifies the signature before it decodes the body (``common.wire.control``).
    """

    ENCODING: ClassVar[str] = _encoding(_BINARY, "SignedMessage")

    body: bytes
    signature: str
    chain: tuple[bytes, ...] = ()

    def encode(self) -> bytes:
        with _decoding("SignedMessage"):
            signature = self.signature.encode("ascii")
            self._check(len(signature))
            rest = _length_prefixed(self.body) + b"".join(map(_length_prefixed, self.chain))
            return _frame_binary(_SIGNED_MAGIC, signature, rest)

    @classmethod
    def decode(cls, data: object) -> Self:
        with _decoding("SignedMessage"):
            signature, rest = _unframe_binary(data, _SIGNED_MAGIC)
            _check_size("signature", len(signature), MAX_SIGNATURE_TEXT)
            body, rest = _split_length_prefixed(rest, "body", MAX_SIGNED_BODY_BYTES)
            chain: list[bytes] = []
            while rest:
                if len(chain) == MAX_CHAIN_LINKS:
                    raise MessageError(f"more than {MAX_CHAIN_LINKS} key rotations")
                link, rest = _split_length_prefixed(rest, "key rotation", MAX_LINK_BYTES)
                chain.append(link)
            try:
                text = signature.decode("ascii")
            except UnicodeDecodeError:
                raise MessageError("the signature is not ASCII") from None
            message = cls(body, text, tuple(chain))
            message._check(len(signature))
            return message

    def _check(self, signature_bytes: int) -> None:
        _check_size("signature", signature_bytes, MAX_SIGNATURE_TEXT)
        _check_size("body", len(self.body), MAX_SIGNED_BODY_BYTES)
        if len(self.chain) > MAX_CHAIN_LINKS:
            raise MessageError(f"more than {MAX_CHAIN_LINKS} key rotations")
        for link in self.chain:
            _check_size("key rotation", len(link), MAX_LINK_BYTES)


KeyId = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{16}$")]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class KeyRotation(_JsonMessage):
    """The trainer's signing key ``old_key`` hands over to ``new_key`` (the raw 32-byte
    Ed25519 public key, base64): the body of a ``SignedMessage`` signed by the old key. An
    edge that trusts the old key trusts the new one from then on, and the old one no more.
    """

    ENCODING: ClassVar[str] = _encoding(_JSON, "KeyRotation")

    old_key: KeyId
    new_key: Annotated[str, StringConstraints(min_length=44, max_length=44)]
    stamp_ns: Stamp
    reason: Text = ""


# ---------------------------------------------------------------- registry queries

RegistryOp = Literal["list", "show", "rollback", "pin", "unpin", "promote", "halt"]
# ``refused``: a robot reported that it refused a version (on probation, its weights, on its
# first scan) or rolled it back; a mark for the operator, never a change of what runs.
# ``stage``, ``promote``, ``halt``: a staged rollout's version goes to its canary robots,
# then to every robot, or back to none.
AuditAction = Literal["activate", "rollback", "pin", "unpin", "refused", "stage", "promote", "halt"]
_AUDIT_ACTIONS_V2 = frozenset({"activate", "rollback", "pin", "unpin", "refused"})
_NEEDS_VERSION = frozenset({"show", "rollback", "pin"})
_NEEDS_ROBOT = frozenset({"pin", "unpin"})
MUTATIONS: frozenset[str] = frozenset({"rollback", "pin", "unpin", "promote", "halt"})
_SIGNED_FIELDS = ("op", "version", "robot", "reason", "nonce", "stamp_ns")


class RegistryRequest(BaseModel):
    """An operator's query on ``rt/models/{channel}/registry``, as zenoh query parameters.

    ``promote`` and ``halt`` act on the channel's staged rollout; with ``version``, only if
    that is the staged version (so that an operator never promotes one staged after they
    looked).

    A mutation (``MUTATIONS``) carries ``nonce``, ``stamp_ns`` and the operator's
    ``signature`` over ``signed_payload(channel)``; the trainer checks them and writes the
    key that signed as the audit entry's ``by`` (``common.wire.control``). ``list`` and
    ``show`` need none.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    op: RegistryOp
    version: Version | None = None
    robot: RobotName | None = None
    reason: Annotated[str, StringConstraints(max_length=500)] = ""
    nonce: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{32}$")] | None = None
    stamp_ns: Stamp | None = None
    signature: Annotated[str, StringConstraints(max_length=MAX_SIGNATURE_TEXT)] | None = None

    @property
    def mutates(self) -> bool:
        return self.op in MUTATIONS

    def signed_payload(self, channel: str) -> bytes:
        """What the operator signs: the channel and every field but the signature, as
        canonical JSON (so that a request cannot be moved to another channel)."""
        fields = {k: getattr(self, k) for k in _SIGNED_FIELDS}
        return orjson.dumps({"channel": channel, **fields}, option=orjson.OPT_SORT_KEYS)

    @model_validator(mode="after")
    def _arguments_of_op(self) -> Self:
        if self.op in _NEEDS_VERSION and self.version is None:
            raise ValueError(f"op={self.op} needs version=<int>")
        if self.op in _NEEDS_ROBOT and self.robot is None:
            raise ValueError(f"op={self.op} needs robot=<name>")
        return self

    @classmethod
    def from_parameters(cls, params: Mapping[str, str] | Iterable[tuple[str, str]]) -> Self:
        """Parse query parameters as pairs, values still percent-encoded as zenoh gives them."""
        with _decoding("RegistryRequest"):
            pairs = params.items() if isinstance(params, Mapping) else params
            raw = {str(k): unquote(str(v), errors="strict") for k, v in pairs}
            unknown = raw.keys() - cls.model_fields.keys()
            if unknown:
                raise MessageError(f"unknown parameters {sorted(unknown)}")
            for number in ("version", "stamp_ns"):
                if number in raw and not _STAMP_DIGITS.fullmatch(raw[number]):
                    raise MessageError(f"{number} {raw[number]!r} is not a non-negative integer")
            return cls.model_validate(raw)

    @classmethod
    def from_parameters_text(cls, text: str) -> Self:
        """Parse ``str(query.parameters)``: ``;``-separated ``k=v`` pairs (zenoh's syntax)."""
        with _decoding("RegistryRequest"):
            pairs = [part.partition("=") for part in str(text).split(";") if part]
            names = [k for k, _, _ in pairs]
            if len(set(names)) != len(names):
                raise MessageError(f"repeated parameters in {text!r}")
            return cls.from_parameters((k, v) for k, _, v in pairs)

    def to_parameters(self) -> str:
        """``op=rollback;version=2;reason=...``: zenoh's ``;``-separated pairs, values quoted."""
        values = self.model_dump(exclude_none=True, exclude_defaults=True)
        values["op"] = self.op
        order = [k for k in type(self).model_fields if k in values]
        return ";".join(f"{k}={quote(str(values[k]), safe='')}" for k in order)


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class VersionSummary:
    """One registry version as ``list`` shows it."""

    version: Version
    sha256: Sha256
    parent: Version | None
    created_at: AwareDatetime
    metrics: Mapping[str, FiniteFloat]
    # {"robots": [...], "frames": n, "first_stamp_ns": t0, "last_stamp_ns": t1}
    data_window: Mapping[str, JsonValue]
    active: bool


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class AuditEntry:
    """One line of the channel's audit log: who changed what runs, when, and why.

    ``robots``: the canary robots of a ``stage``, the robots whose failures ``halt`` a
    rollout (none when an operator halts it); empty for every other action, and in the
    entries written before staged rollouts.
    """

    activation: Annotated[int, Field(ge=0)]
    stamp_ns: Stamp
    by: str
    action: AuditAction
    from_version: Version | None
    to_version: Version
    robot: RobotName | None
    reason: Text
    robots: tuple[RobotName, ...] = ()


NonNegative = Annotated[FiniteFloat, Field(ge=0.0)]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class RolloutSummary:
    """A channel's staged rollout as the operator sees it: the version, its canary robots,
    and how far it is from promotion (healthy robot-minutes) or a halt (failures)."""

    version: Version
    sha256: Sha256
    robots: tuple[RobotName, ...]
    since_ns: Stamp
    healthy_robot_minutes: NonNegative
    needed_robot_minutes: NonNegative
    running: tuple[RobotName, ...]  # canaries that run it and are alive now
    failures: Mapping[RobotName, Text]  # canary -> what it reported
    halt_failures: Annotated[int, Field(ge=1)]


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class RegistryReply(_JsonMessage):
    """The registry's answer to any op: the channel's state after it.

    Version 2: audit entries may be robots' refusals (action ``refused``), which a
    version-1 reader could not read.

    Version 3 added ``staged`` (the staged rollout, if any) and audit entries of staged
    rollouts (actions ``stage``, ``promote``, ``halt``, with ``robots``).

    Version 4 added ``trainer``: the trainer that answered (the channel's owner), so that an
    operator sees who serves a channel and notices two answering.
    """

    VERSION: ClassVar[int] = 4
    ADDED_IN: ClassVar[Mapping[str, int]] = {"staged": 3, "trainer": 4}
    ENCODING: ClassVar[str] = _encoding(_JSON, "RegistryReply", VERSION)

    channel: ChannelName
    active: Version
    pins: Mapping[RobotName, Version]
    versions: Sequence[VersionSummary]
    audit: Sequence[AuditEntry] | None = None
    manifest: Mapping[str, JsonValue] | None = None  # op=show: that version's manifest.json
    note: str = ""  # e.g. "version 3 is already active": a request that changed nothing
    staged: RolloutSummary | None = None
    trainer: TrainerName | None = None  # None: a trainer of before version 4

    @classmethod
    def _check_version(cls, obj: Mapping[str, Any], version: int) -> None:
        super()._check_version(obj, version)
        audit = obj.get("audit")
        if version >= 3 or not isinstance(audit, list):
            return
        for entry in audit:
            if isinstance(entry, dict) and (
                "robots" in entry or entry.get("action") not in _AUDIT_ACTIONS_V2
            ):
                raise MessageError(
                    f"audit entry {entry.get('action')!r} is not in version {version}"
                )


@pydantic_dataclass(frozen=True, config=_STRICT_JSON)
class RegistryError(_JsonMessage):
    """Sent with ``query.reply_err`` for a bad request, an unknown channel or version."""

    ENCODING: ClassVar[str] = _encoding(_JSON, "RegistryError")

    error: Text
