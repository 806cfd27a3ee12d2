"""The on-disk layout of one recorded or simulated sequence: one MCAP file.

Channels (every message's log time is its stamp):

===========================  ===========================  =====================  ==========
topic                        schema                       message encoding       what
===========================  ===========================  =====================  ==========
/scan                        foxglove.LaserScan           protobuf               for viewing
/scan/raw                    rangeteach.ScanRaw           rangeteach.binary      for training
/scan/history                rangeteach.ScanHistory       rangeteach.binary      keyframes only
/camera/{name}/boxes         rangeteach.CameraBoxes       json (jsonschema)      detector boxes
/camera/{name}/annotations   foxglove.ImageAnnotations    json (jsonschema)      optional view
/odom                        rangeteach.Odometry          json (jsonschema)
/truth/people                rangeteach.PeopleTruth       json (jsonschema)      sim only
/truth/camera/{name}         rangeteach.BoxTruth          json (jsonschema)      sim only
===========================  ===========================  =====================  ==========

Metadata records: ``rangeteach.calibration`` {"rig": Rig as JSON} and
``rangeteach.dataset`` {"format_version": "1", plus the writer's free-form pairs}.

``/scan`` shows usable returns only (the rest are NaN: Foxglove has no range limits), in
Foxglove's protobuf ``foxglove.LaserScan`` (schema: its FileDescriptorSet), the encoding in
which a beam without a return is still a valid message. ``/scan/raw`` keeps the ranges
exactly as the sensor reported them (NaN, inf and 0 included) in the custom message
encoding ``rangeteach.binary``: a 48-byte little-endian header ``<HHIqdddd`` (version = 1,
header size = 48, beams, stamp_ns, angle_min, angle_increment, range_min, range_max)
followed by ``beams`` float32 ranges.
Its schema, encoding ``rangeteach.layout``, is a JSON document of that layout.
``/scan/history`` (a trainer's spool: a keyframe's ``Frame.history``, logged at the
keyframe's stamp) is a header ``<HHI`` (version = 1, scans H, beams N), H int64 stamps and
H x N uint16 ranges in whole millimetres, 0 for no return.

Every JSON payload carries a version ``v`` (now 1); decoders reject any other.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Callable, Generator, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import orjson
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan as FoxgloveLaserScan

from common.data.frame import (
    MAX_HISTORY_SCANS,
    BoxTruth,
    CameraBoxes,
    Frame,
    GroundTruth,
    Odometry,
    Scan,
    ScanHistory,
)
from common.data.mcaplog import ChannelInfo, McapLog, McapWriter, SchemaSpec
from common.data.mcaplog import DatasetError as DatasetError  # re-exported: readers catch it here
from common.data.protobuf import PROTOBUF_ENCODING, protobuf_schema
from common.data.sensors import Rig
from common.data.stream import FrameStream
from common.data.sync import FrameAssembler

_log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
PAYLOAD_VERSION = 1
CALIBRATION_METADATA = "rangeteach.calibration"
DATASET_METADATA = "rangeteach.dataset"

TOPIC_SCAN = "/scan"
TOPIC_SCAN_RAW = "/scan/raw"
TOPIC_SCAN_HISTORY = "/scan/history"
TOPIC_ODOM = "/odom"
TOPIC_TRUTH_PEOPLE = "/truth/people"

JSON_ENCODING = "json"
RAW_ENCODING = "rangeteach.binary"
RAW_SCHEMA_ENCODING = "rangeteach.layout"

_RAW_HEADER = struct.Struct("<HHIqdddd")
_RAW_FIELDS = (
    ("version", "uint16"),
    ("header_bytes", "uint16"),
    ("beams", "uint32"),
    ("stamp_ns", "int64"),
    ("angle_min", "float64"),
    ("angle_increment", "float64"),
    ("range_min", "float64"),
    ("range_max", "float64"),
)
_RAW_VERSION = 1
_HISTORY_HEADER = struct.Struct("<HHI")  # version, scans, beams
_HISTORY_FIELDS = (("version", "uint16"), ("scans", "uint16"), ("beams", "uint32"))
_HISTORY_VERSION = 1
_LINE_LOOP = 2  # foxglove.PointsAnnotationType


class PayloadError(DatasetError):
    """One message that does not decode (garbage, wrong shape, unknown version)."""


def boxes_topic(camera: str) -> str:
    return f"/camera/{camera}/boxes"


def annotations_topic(camera: str) -> str:
    return f"/camera/{camera}/annotations"


def box_truth_topic(camera: str) -> str:
    return f"/truth/camera/{camera}"


# ---------------------------------------------------------------- schemas


def _obj(
    title: str, description: str, properties: dict[str, Any], *, required: bool = True
) -> dict[str, Any]:
    schema = {"title": title, "description": description, "type": "object"}
    return {**schema, "properties": properties, "required": list(properties) if required else []}


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _int(description: str) -> dict[str, Any]:
    return {"type": "integer", "description": description}


def _arr(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


def _time(description: str) -> dict[str, Any]:
    sec = {"type": "integer", "minimum": 0}
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    return _obj("time", description, {"sec": sec, "nsec": nsec}, required=False)


def _color(description: str) -> dict[str, Any]:
    return _obj("foxglove.Color", description, {c: _num(f"{c} in [0, 1]") for c in "rgba"})


def _point2(description: str) -> dict[str, Any]:
    return _obj("foxglove.Point2", description, {"x": _num("x, px"), "y": _num("y, px")})


def _key_values() -> dict[str, Any]:
    text = {"type": "string"}
    pair = _obj("foxglove.KeyValuePair", "A key with its value", {"key": text, "value": text})
    return _arr(pair, "Additional user-provided metadata")


def _image_annotations_schema() -> dict[str, Any]:
    points = _obj(
        "foxglove.PointsAnnotation",
        "An array of points on a 2D image",
        {
            "timestamp": _time("Timestamp of annotation"),
            "type": {"type": "integer", "enum": [0, 1, 2, 3, 4], "description": "2 = LINE_LOOP"},
            "points": _arr(_point2("A point in image pixels"), "Points, px"),
            "outline_color": _color("Outline color"),
            "outline_colors": _arr(_color("Per-segment color"), "Per-segment colors"),
            "fill_color": _color("Fill color"),
            "thickness": _num("Stroke thickness, px"),
            "metadata": _key_values(),
        },
    )
    texts = _obj(
        "foxglove.TextAnnotation",
        "A text label on a 2D image",
        {
            "timestamp": _time("Timestamp of annotation"),
            "position": _point2("Bottom-left of the text, px"),
            "text": {"type": "string", "description": "Text to display"},
            "font_size": _num("Font size, px"),
            "text_color": _color("Text color"),
            "background_color": _color("Background color"),
            "metadata": _key_values(),
        },
    )
    return _obj(
        "foxglove.ImageAnnotations",
        "Array of annotations for a 2D image",
        {
            "circles": _arr({"type": "object"}, "Circle annotations (none written)"),
            "points": _arr(points, "Points annotations"),
            "texts": _arr(texts, "Text annotations"),
        },
    )


def _versioned(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    version = {"type": "integer", "const": PAYLOAD_VERSION, "description": "payload version"}
    return _obj(title, description, {"v": version, **properties})


_BOX = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
_XY = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}


def _schema(name: str, body: dict[str, Any]) -> SchemaSpec:
    return SchemaSpec(name, "jsonschema", orjson.dumps(body, option=orjson.OPT_INDENT_2))


# Protobuf, not JSON: Foxglove's JSON schema has no place for a beam without a return (no
# NaN in JSON, null is not a number); its protobuf LaserScan takes NaN.
LASER_SCAN_SCHEMA = protobuf_schema(FoxgloveLaserScan)
IMAGE_ANNOTATIONS_SCHEMA = _schema("foxglove.ImageAnnotations", _image_annotations_schema())
BOXES_SCHEMA = _schema(
    "rangeteach.CameraBoxes",
    _versioned(
        "rangeteach.CameraBoxes",
        "Person boxes from the image detector of one camera frame",
        {
            "stamp_ns": _int("camera frame time, ns"),
            "camera": {"type": "string", "description": "camera name in the rig"},
            "boxes": _arr(_BOX, "x1 y1 x2 y2, px (u right, v down)"),
            "scores": _arr({"type": "number"}, "detector score of each box, [0, 1]"),
        },
    ),
)
ODOMETRY_SCHEMA = _schema(
    "rangeteach.Odometry",
    _versioned(
        "rangeteach.Odometry",
        "Robot pose in the odometry frame and body-frame velocity",
        {
            "stamp_ns": _int("time, ns"),
            "x": _num("m"),
            "y": _num("m"),
            "yaw": _num("rad"),
            "vx": _num("forward speed, m/s"),
            "wz": _num("turn rate, rad/s"),
        },
    ),
)
PEOPLE_TRUTH_SCHEMA = _schema(
    "rangeteach.PeopleTruth",
    _versioned(
        "rangeteach.PeopleTruth",
        "People at the time of one scan, in the LiDAR frame (simulator only)",
        {
            "stamp_ns": _int("stamp of the scan, ns"),
            "ids": _arr({"type": "integer"}, "person ids"),
            "xy": _arr(_XY, "person centres in the scan plane, m"),
            "num_points": _arr({"type": "integer"}, "scan points within 0.5 m of each"),
        },
    ),
)
BOX_TRUTH_SCHEMA = _schema(
    "rangeteach.BoxTruth",
    _versioned(
        "rangeteach.BoxTruth",
        "What the simulator knows about one camera frame's boxes",
        {
            "stamp_ns": _int("stamp of the CameraBoxes, ns"),
            "box_person_ids": _arr({"type": "integer"}, "source of each box, -1 = false"),
            "person_ids": _arr({"type": "integer"}, "people the camera could see"),
            "person_boxes": _arr(_BOX, "their visible extent, px"),
            "visible_fraction": _arr({"type": "number"}, "unoccluded in-image fraction"),
        },
    ),
)
SCAN_RAW_SCHEMA = SchemaSpec(
    "rangeteach.ScanRaw",
    RAW_SCHEMA_ENCODING,
    orjson.dumps(
        {
            "title": "rangeteach.ScanRaw",
            "description": "one 2D scan, ranges exactly as reported (NaN, inf, 0 kept)",
            "byte_order": "little",
            "struct": _RAW_HEADER.format,
            "header": [{"name": n, "type": t} for n, t in _RAW_FIELDS],
            "body": {"name": "ranges", "type": "float32", "count": "beams"},
        },
        option=orjson.OPT_INDENT_2,
    ),
)
SCAN_HISTORY_SCHEMA = SchemaSpec(
    "rangeteach.ScanHistory",
    RAW_SCHEMA_ENCODING,
    orjson.dumps(
        {
            "title": "rangeteach.ScanHistory",
            "description": "the scans before a keyframe's, oldest first, of its LiDAR",
            "byte_order": "little",
            "struct": _HISTORY_HEADER.format,
            "header": [{"name": n, "type": t} for n, t in _HISTORY_FIELDS],
            "body": [
                {"name": "stamps_ns", "type": "int64", "count": "scans"},
                {"name": "ranges_mm", "type": "uint16", "count": "scans * beams", "no_return": 0},
            ],
        },
        option=orjson.OPT_INDENT_2,
    ),
)


# ---------------------------------------------------------------- payloads


@contextmanager
def _decoding(schema_name: str) -> Iterator[None]:
    """Turn whatever a malformed payload raises into PayloadError."""
    try:
        yield
    except PayloadError:
        raise
    except (ValueError, TypeError, KeyError, OverflowError, struct.error) as err:
        raise PayloadError(f"{schema_name}: {type(err).__name__}: {err}") from err


def _dumps(obj: Any) -> bytes:
    # orjson writes NaN and +-inf as null (never the invalid tokens NaN/Infinity).
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _loads(data: bytes, schema_name: str) -> dict[str, Any]:
    obj = orjson.loads(data)
    if not isinstance(obj, dict):
        raise ValueError("payload is not a JSON object")
    if obj.get("v") != PAYLOAD_VERSION:
        raise PayloadError(
            f"{schema_name}: unsupported payload version v={obj.get('v')!r} "
            f"(this reader knows v={PAYLOAD_VERSION})"
        )
    return obj


def _column(values: Any, dtype: type[np.generic], tail: tuple[int, ...], name: str) -> np.ndarray:
    """``values`` as a contiguous (n, *tail) array of dtype, finite; ValueError otherwise."""
    a = np.asarray(values, dtype=dtype)
    if a.size == 0:
        a = a.reshape((0, *tail))
    if a.shape[1:] != tail or a.ndim != 1 + len(tail):
        raise ValueError(f"{name} has shape {a.shape}, expected (n, {', '.join(map(str, tail))})")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return np.ascontiguousarray(a)  # orjson serialises only C-contiguous arrays


def _same_length(**arrays: np.ndarray) -> None:
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"lengths differ: {lengths}")


def _finite(**values: float) -> None:
    bad = [name for name, x in values.items() if not math.isfinite(x)]
    if bad:
        raise ValueError(f"non-finite {', '.join(bad)}")


def _foxglove_time(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def encode_scan_raw(scan: Scan) -> bytes:
    ranges = np.ascontiguousarray(scan.ranges, dtype="<f4")  # (N,)
    if ranges.ndim != 1:
        raise ValueError(f"scan ranges must be 1-D, got shape {ranges.shape}")
    header = _RAW_HEADER.pack(
        _RAW_VERSION,
        _RAW_HEADER.size,
        len(ranges),
        scan.stamp_ns,
        scan.angle_min,
        scan.angle_increment,
        scan.range_min,
        scan.range_max,
    )
    return header + ranges.tobytes()


def decode_scan_raw(data: bytes, frame_id: str) -> Scan:
    with _decoding(SCAN_RAW_SCHEMA.name):
        version, header_bytes, beams, stamp, a_min, a_inc, r_min, r_max = _RAW_HEADER.unpack_from(
            data
        )
        if version != _RAW_VERSION:
            raise PayloadError(
                f"{SCAN_RAW_SCHEMA.name}: unsupported version {version} (knows {_RAW_VERSION})"
            )
        if header_bytes != _RAW_HEADER.size or len(data) != header_bytes + 4 * beams:
            raise ValueError(f"{len(data)} bytes do not hold {beams} beams")
        ranges = np.frombuffer(data, dtype="<f4", count=beams, offset=header_bytes)
        return Scan(stamp, frame_id, a_min, a_inc, r_min, r_max, ranges.astype(np.float32))


def encode_scan_history(history: ScanHistory) -> bytes:
    header = _HISTORY_HEADER.pack(_HISTORY_VERSION, len(history), history.beams)
    stamps = np.ascontiguousarray(history.stamps_ns, dtype="<i8")  # (H,)
    return header + stamps.tobytes() + np.ascontiguousarray(history.codes, dtype="<u2").tobytes()


def decode_scan_history(data: bytes, beams: int) -> ScanHistory:
    """The history of a keyframe whose scan has ``beams`` beams (PayloadError otherwise)."""
    with _decoding(SCAN_HISTORY_SCHEMA.name):
        version, count, found_beams = _HISTORY_HEADER.unpack_from(data)
        if version != _HISTORY_VERSION:
            raise PayloadError(
                f"{SCAN_HISTORY_SCHEMA.name}: unsupported version {version} "
                f"(knows {_HISTORY_VERSION})"
            )
        if found_beams != beams or not 1 <= count <= MAX_HISTORY_SCANS:
            raise ValueError(
                f"{count} scans of {found_beams} beams: expected 1 to {MAX_HISTORY_SCANS} of "
                f"{beams}"
            )
        start = _HISTORY_HEADER.size
        if len(data) != start + count * (8 + 2 * beams):
            raise ValueError(f"{len(data)} bytes do not hold {count} scans of {beams} beams")
        stamps = np.frombuffer(data, dtype="<i8", count=count, offset=start)
        codes = np.frombuffer(data, dtype="<u2", count=count * beams, offset=start + 8 * count)
        return ScanHistory(stamps.astype(np.int64), codes.reshape(count, beams).astype(np.uint16))


def encode_scan_view(scan: Scan) -> bytes:
    """foxglove.LaserScan protobuf: usable returns to the mm, other beams NaN."""
    # Rounding to the mm only helps zstd: the view is for looking at, /scan/raw is exact.
    shown = np.where(scan.valid(), np.round(scan.ranges.astype(np.float64), 3), np.nan)  # (N,)
    view = FoxgloveLaserScan(
        frame_id=scan.frame_id,
        start_angle=scan.angle_min,
        end_angle=scan.angle_min + (len(scan.ranges) - 1) * scan.angle_increment,
        ranges=shown.tolist(),
    )
    view.timestamp.FromNanoseconds(scan.stamp_ns)
    view.pose.orientation.w = 1.0  # identity: the scan's own frame
    return view.SerializeToString()


def encode_boxes(boxes: CameraBoxes) -> bytes:
    xyxy = _column(boxes.boxes, np.float32, (4,), "boxes")
    scores = _column(boxes.scores, np.float32, (), "scores")
    _same_length(boxes=xyxy, scores=scores)
    return _dumps(
        {
            "v": PAYLOAD_VERSION,
            "stamp_ns": boxes.stamp_ns,
            "camera": boxes.camera,
            "boxes": xyxy,
            "scores": scores,
        }
    )


def decode_boxes(data: bytes) -> CameraBoxes:
    with _decoding(BOXES_SCHEMA.name):
        obj = _loads(data, BOXES_SCHEMA.name)
        xyxy = _column(obj["boxes"], np.float32, (4,), "boxes")
        scores = _column(obj["scores"], np.float32, (), "scores")
        _same_length(boxes=xyxy, scores=scores)
        return CameraBoxes(int(obj["stamp_ns"]), str(obj["camera"]), xyxy, scores)


def encode_box_truth(stamp_ns: int, truth: BoxTruth) -> bytes:
    return _dumps({"v": PAYLOAD_VERSION, "stamp_ns": stamp_ns, **_box_truth_columns(vars(truth))})


def decode_box_truth(data: bytes) -> tuple[int, BoxTruth]:
    """(stamp_ns of its CameraBoxes, truth)."""
    with _decoding(BOX_TRUTH_SCHEMA.name):
        obj = _loads(data, BOX_TRUTH_SCHEMA.name)
        return int(obj["stamp_ns"]), BoxTruth(**_box_truth_columns(obj))


def _box_truth_columns(fields: Mapping[str, Any]) -> dict[str, np.ndarray]:
    columns = {
        "box_person_ids": _column(fields["box_person_ids"], np.int64, (), "box_person_ids"),
        "person_ids": _column(fields["person_ids"], np.int64, (), "person_ids"),
        "person_boxes": _column(fields["person_boxes"], np.float32, (4,), "person_boxes"),
        "visible_fraction": _column(fields["visible_fraction"], np.float32, (), "visible_fraction"),
    }
    _same_length(
        person_ids=columns["person_ids"],
        person_boxes=columns["person_boxes"],
        visible_fraction=columns["visible_fraction"],
    )
    return columns


def encode_annotations(boxes: CameraBoxes) -> bytes:
    """foxglove.ImageAnnotations: each box as a LINE_LOOP with its score above it."""
    stamp = _foxglove_time(boxes.stamp_ns)
    green = {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
    clear = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
    shade = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.5}
    points, texts = [], []
    for (x1, y1, x2, y2), score in zip(
        np.asarray(boxes.boxes, dtype=float).tolist(),
        np.asarray(boxes.scores, dtype=float).tolist(),
        strict=True,
    ):
        corners = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
        points.append(
            {
                "timestamp": stamp,
                "type": _LINE_LOOP,
                "points": [{"x": x, "y": y} for x, y in corners],
                "outline_color": green,
                "outline_colors": [],
                "fill_color": clear,
                "thickness": 2.0,
                "metadata": [],
            }
        )
        texts.append(
            {
                "timestamp": stamp,
                "position": {"x": x1, "y": y1},
                "text": f"{score:.2f}",
                "font_size": 14.0,
                "text_color": green,
                "background_color": shade,
                "metadata": [],
            }
        )
    return _dumps({"circles": [], "points": points, "texts": texts})


def encode_odometry(odometry: Odometry) -> bytes:
    o = odometry
    _finite(x=o.x, y=o.y, yaw=o.yaw, vx=o.vx, wz=o.wz)
    return _dumps(
        {
            "v": PAYLOAD_VERSION,
            "stamp_ns": o.stamp_ns,
            "x": o.x,
            "y": o.y,
            "yaw": o.yaw,
            "vx": o.vx,
            "wz": o.wz,
        }
    )


def decode_odometry(data: bytes) -> Odometry:
    with _decoding(ODOMETRY_SCHEMA.name):
        obj = _loads(data, ODOMETRY_SCHEMA.name)
        values = {k: float(obj[k]) for k in ("x", "y", "yaw", "vx", "wz")}
        _finite(**values)
        return Odometry(stamp_ns=int(obj["stamp_ns"]), **values)


def encode_people_truth(truth: GroundTruth) -> bytes:
    return _dumps(
        {"v": PAYLOAD_VERSION, "stamp_ns": truth.stamp_ns, **_people_columns(vars(truth))}
    )


def decode_people_truth(data: bytes) -> GroundTruth:
    with _decoding(PEOPLE_TRUTH_SCHEMA.name):
        obj = _loads(data, PEOPLE_TRUTH_SCHEMA.name)
        return GroundTruth(stamp_ns=int(obj["stamp_ns"]), **_people_columns(obj))


def _people_columns(fields: Mapping[str, Any]) -> dict[str, np.ndarray]:
    columns = {
        "ids": _column(fields["ids"], np.int64, (), "ids"),
        "xy": _column(fields["xy"], np.float32, (2,), "xy"),
        "num_points": _column(fields["num_points"], np.int32, (), "num_points"),
    }
    _same_length(**columns)
    return columns


# ---------------------------------------------------------------- writing


class DatasetWriter:
    """Writes one sequence to ``PATH.mcap`` (through ``PATH.mcap.part``); a context manager.

    Truth channels appear on the first truth written, so a real recording has none.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        rig: Rig,
        info: Mapping[str, str] | None = None,
        *,
        flush_interval_s: float = 2.0,
        chunk_size: int = 1 << 20,
        annotations: bool = True,
        overwrite: bool = False,
    ) -> None:
        extra = dict(info or {})
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in extra.items()):
            raise TypeError(f"info must map str to str, got {extra}")
        if "format_version" in extra:
            raise ValueError("info must not set format_version")
        self.rig = rig
        self._mcap = McapWriter(
            path, chunk_size=chunk_size, flush_interval_s=flush_interval_s, overwrite=overwrite
        )
        try:
            self._register(extra, annotations)
            # The calibration must survive even a crash before the first flush.
            self._mcap.sync()
        except BaseException:
            self._mcap.close_unfinished()  # a full disk: no file handle left behind
            raise

    def _register(self, info: Mapping[str, str], annotations: bool) -> None:
        """The calibration, the dataset's metadata and its channels."""
        rig = self.rig
        self._mcap.add_metadata(CALIBRATION_METADATA, {"rig": rig.model_dump_json()})
        self._mcap.add_metadata(DATASET_METADATA, {"format_version": FORMAT_VERSION, **info})
        self._scan_view = self._mcap.channel(TOPIC_SCAN, PROTOBUF_ENCODING, LASER_SCAN_SCHEMA)
        self._scan_raw = self._mcap.channel(TOPIC_SCAN_RAW, RAW_ENCODING, SCAN_RAW_SCHEMA)
        self._odometry = self._mcap.channel(TOPIC_ODOM, JSON_ENCODING, ODOMETRY_SCHEMA)
        cameras = [c.name for c in rig.cameras]
        self._boxes = {
            c: self._mcap.channel(boxes_topic(c), JSON_ENCODING, BOXES_SCHEMA) for c in cameras
        }
        self._annotations = {
            c: self._mcap.channel(annotations_topic(c), JSON_ENCODING, IMAGE_ANNOTATIONS_SCHEMA)
            for c in (cameras if annotations else [])
        }

    @property
    def path(self) -> Path:
        """The final ``.mcap`` path (exists once closed)."""
        return self._mcap.path

    @property
    def mcap(self) -> McapWriter:
        """The file itself, for channels beside the dataset layout (a run log's events)."""
        return self._mcap

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._mcap.__exit__(exc_type, exc, tb)

    def close(self) -> Path:
        return self._mcap.close()

    def sync(self) -> None:
        self._mcap.sync()

    def write_scan(self, scan: Scan) -> None:
        if scan.frame_id != self.rig.lidar.frame_id:
            raise ValueError(
                f"scan frame {scan.frame_id!r} is not the rig's {self.rig.lidar.frame_id!r}"
            )
        self._write(self._scan_raw, scan.stamp_ns, encode_scan_raw(scan))
        self._write(self._scan_view, scan.stamp_ns, encode_scan_view(scan))

    def write_history(self, stamp_ns: int, history: ScanHistory) -> None:
        """The history of the keyframe at ``stamp_ns`` (its scan's stamp)."""
        if history.beams != self.rig.lidar.beams:
            raise ValueError(
                f"a history of {history.beams} beams for the rig's {self.rig.lidar.beams}"
            )
        channel = self._mcap.channel(TOPIC_SCAN_HISTORY, RAW_ENCODING, SCAN_HISTORY_SCHEMA)
        self._write(channel, stamp_ns, encode_scan_history(history))

    def write_boxes(self, boxes: CameraBoxes) -> None:
        """The boxes, their annotations view, and their truth when ``boxes.truth`` is set."""
        if boxes.camera not in self._boxes:
            raise ValueError(f"camera {boxes.camera!r} is not in the rig ({list(self._boxes)})")
        self._write(self._boxes[boxes.camera], boxes.stamp_ns, encode_boxes(boxes))
        if boxes.camera in self._annotations:
            self._write(self._annotations[boxes.camera], boxes.stamp_ns, encode_annotations(boxes))
        if boxes.truth is not None:
            channel = self._mcap.channel(
                box_truth_topic(boxes.camera), JSON_ENCODING, BOX_TRUTH_SCHEMA
            )
            self._write(channel, boxes.stamp_ns, encode_box_truth(boxes.stamp_ns, boxes.truth))

    def write_odometry(self, odometry: Odometry) -> None:
        self._write(self._odometry, odometry.stamp_ns, encode_odometry(odometry))

    def write_truth(self, truth: GroundTruth) -> None:
        channel = self._mcap.channel(TOPIC_TRUTH_PEOPLE, JSON_ENCODING, PEOPLE_TRUTH_SCHEMA)
        self._write(channel, truth.stamp_ns, encode_people_truth(truth))

    def _write(self, channel: int, stamp_ns: int, data: bytes) -> None:
        if stamp_ns < 0:
            raise ValueError(f"stamps must be >= 0 ns, got {stamp_ns}")
        self._mcap.write(channel, stamp_ns, data)


# ---------------------------------------------------------------- reading


@dataclass(frozen=True)
class DatasetInfo:
    path: Path
    rig: Rig
    info: Mapping[str, str]  # the writer's free-form pairs
    channels: tuple[ChannelInfo, ...]
    message_counts: Mapping[str, int] | None  # per topic, when the file has a summary
    salvaged: bool  # the file was cut short; only its complete chunks are read

    @property
    def topics(self) -> frozenset[str]:
        return frozenset(c.topic for c in self.channels)


def open_dataset(path: str | os.PathLike[str]) -> DatasetInfo:
    """Calibration, info and channels of a dataset file; DatasetError if it is not one."""
    with McapLog(path) as log:
        info = _describe(log)
    if info.salvaged:
        _log.warning("%s was cut short (no footer): reading its complete chunks only", info.path)
    return info


def _describe(log: McapLog) -> DatasetInfo:
    channels = log.channels()
    raw = [c for c in channels if c.topic == TOPIC_SCAN_RAW]
    if not raw:
        raise DatasetError(f"{log.path} has no {TOPIC_SCAN_RAW} channel: not a rangeteach dataset")
    schema_name = None if raw[0].schema is None else raw[0].schema.name
    if schema_name != SCAN_RAW_SCHEMA.name or raw[0].message_encoding != RAW_ENCODING:
        raise DatasetError(
            f"{log.path}: {TOPIC_SCAN_RAW} carries {schema_name!r} in "
            f"{raw[0].message_encoding!r}, expected {SCAN_RAW_SCHEMA.name!r} in {RAW_ENCODING!r}"
        )
    metadata = log.metadata()
    if CALIBRATION_METADATA not in metadata or "rig" not in metadata[CALIBRATION_METADATA]:
        raise DatasetError(f"{log.path} has no {CALIBRATION_METADATA} metadata")
    try:
        rig = Rig.model_validate_json(metadata[CALIBRATION_METADATA]["rig"])
    except ValueError as err:
        raise DatasetError(f"{log.path}: invalid {CALIBRATION_METADATA}: {err}") from err
    dataset = dict(metadata.get(DATASET_METADATA, {}))
    version = dataset.pop("format_version", None)
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{log.path}: dataset format_version {version!r}, this reader knows {FORMAT_VERSION!r}"
        )
    return DatasetInfo(log.path, rig, dataset, channels, log.message_counts(), log.salvaged)


class FrameReader(FrameStream):
    """Time-ordered Frames of one dataset file, streamed with bounded buffers.

    Each scan gets, per camera, the boxes paired by ``common.data.sync`` (with their truth
    re-attached when recorded), the latest odometry at or before it, and its truth. Payloads
    that do not decode are skipped, logged and counted in ``skipped`` (per topic).
    """

    def __init__(
        self, path: str | os.PathLike[str], *, tolerance_s: float = 0.05, causal: bool = True
    ) -> None:
        if not tolerance_s >= 0:
            raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s}")
        self.info = open_dataset(path)
        super().__init__(self._stream(round(tolerance_s * 1e9), causal))

    def _stream(self, tolerance_ns: int, causal: bool) -> Generator[Frame, None, None]:
        cameras = [c.name for c in self.info.rig.cameras]
        assembler = FrameAssembler(cameras, tolerance_ns, causal)
        handlers = self._handlers(assembler, cameras)
        with McapLog(self.info.path) as log:
            for message in log.messages(handlers):
                yield from assembler.advance(message.log_time_ns)
                try:
                    handlers[message.topic](message.data)
                except PayloadError as err:
                    self._skip(message.topic, err)
        yield from assembler.drain()
        if self.skipped:
            _log.warning("%s: skipped undecodable messages %s", self.info.path, dict(self.skipped))

    def _handlers(
        self, assembler: FrameAssembler, cameras: list[str]
    ) -> dict[str, Callable[[bytes], None]]:
        frame_id = self.info.rig.lidar.frame_id
        handlers: dict[str, Callable[[bytes], None]] = {
            TOPIC_SCAN_RAW: lambda data: assembler.add_scan(decode_scan_raw(data, frame_id)),
            TOPIC_ODOM: lambda data: assembler.add_odometry(decode_odometry(data)),
            TOPIC_TRUTH_PEOPLE: lambda data: assembler.add_truth(decode_people_truth(data)),
        }
        for camera in cameras:
            handlers[boxes_topic(camera)] = partial(_add_boxes, assembler, camera)
            handlers[box_truth_topic(camera)] = partial(_add_box_truth, assembler, camera)
        return handlers

    def _skip(self, topic: str, err: PayloadError) -> None:
        if not self.skipped[topic]:
            _log.warning("%s: skipping undecodable message on %s: %s", self.info.path, topic, err)
        self.skipped[topic] += 1


def _add_boxes(assembler: FrameAssembler, camera: str, data: bytes) -> None:
    boxes = decode_boxes(data)
    if boxes.camera != camera:
        raise PayloadError(f"boxes of camera {boxes.camera!r} on the topic of {camera!r}")
    assembler.add_boxes(boxes)


def _add_box_truth(assembler: FrameAssembler, camera: str, data: bytes) -> None:
    stamp_ns, truth = decode_box_truth(data)
    assembler.add_box_truth(camera, stamp_ns, truth)


def read_frames(
    path: str | os.PathLike[str], *, tolerance_s: float = 0.05, causal: bool = True
) -> FrameReader:
    """Frames of a dataset file in time order (see FrameReader); causal pairing by default."""
    return FrameReader(path, tolerance_s=tolerance_s, causal=causal)
