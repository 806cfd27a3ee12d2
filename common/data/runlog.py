"""Rotating MCAP run logs, the same on the edge and on the trainer.

A run log is a sequence of segments ``PREFIX-YYYYmmddTHHMMSS-NNN.mcap`` (UTC time of the
segment's first message, NNN counting up). With a rig, each segment is a dataset file
(``common.data.dataset``): frames written here read back with ``read_frames`` and feed the
trainer's ``--replay``. Beside the dataset channels each segment may carry

===========  =====================  ========  ==============================================
topic        schema                 encoding  what
===========  =====================  ========  ==============================================
/detections  foxglove.SceneUpdate   json      one cylinder entity per detection (Foxglove 3D)
/tracks      foxglove.SceneUpdate   json      per track: cylinder, velocity arrow, id text
/events      rangeteach.Event       json      {v, stamp_ns, kind, payload}: model events etc.
===========  =====================  ========  ==============================================

Segments rotate by size and by duration, and whenever the calibration changes (each
segment registers its channels and calibration again). Every segment is written through
``NAME.mcap.part`` and flushed and fsynced every ``flush_interval_s``, so a crash loses at
most that much and leaves a ``.part`` that ``read_frames`` salvages.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import orjson

from common.data.dataset import JSON_ENCODING, TOPIC_SCAN_RAW, DatasetWriter
from common.data.frame import Frame
from common.data.mcaplog import McapLog, McapWriter, SchemaSpec
from common.data.sensors import Rig
from common.names import check_name

_log = logging.getLogger(__name__)

TOPIC_DETECTIONS = "/detections"
TOPIC_EVENTS = "/events"
TOPIC_TRACKS = "/tracks"
EVENT_VERSION = 1
MiB = 1 << 20

PERSON_DIAMETER_M = 0.5
PERSON_HEIGHT_M = 1.7
_ALL = 1  # foxglove.SceneEntityDeletionType.ALL
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_SEEN_PER_TOPIC = 256  # recent stamps remembered to skip boxes/odometry shared by frames


# ---------------------------------------------------------------- schemas


def _obj(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties, "required": [*properties]}


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_NUMBER = {"type": "number"}
_STRING = {"type": "string"}
_TIME = _obj("time", {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer"}})
_DURATION = _obj("duration", {"sec": {"type": "integer"}, "nsec": {"type": "integer"}})
_VECTOR3 = _obj("foxglove.Vector3", {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER})
_QUATERNION = _obj("foxglove.Quaternion", {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER})
_POSE = _obj("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_COLOR = _obj("foxglove.Color", {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER})
_KEY_VALUE = _obj("foxglove.KeyValuePair", {"key": _STRING, "value": _STRING})
_CYLINDER = _obj(
    "foxglove.CylinderPrimitive",
    {
        "pose": _POSE,
        "size": _VECTOR3,
        "bottom_scale": _NUMBER,
        "top_scale": _NUMBER,
        "color": _COLOR,
    },
)
_TEXT = _obj(
    "foxglove.TextPrimitive",
    {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": _STRING,
    },
)
_ARROW = _obj(
    "foxglove.ArrowPrimitive",
    {
        "pose": _POSE,
        "shaft_length": _NUMBER,
        "shaft_diameter": _NUMBER,
        "head_length": _NUMBER,
        "head_diameter": _NUMBER,
        "color": _COLOR,
    },
)
_UNUSED = _array({"type": "object"})  # primitives never written
_SCENE_ENTITY = _obj(
    "foxglove.SceneEntity",
    {
        "timestamp": _TIME,
        "frame_id": _STRING,
        "id": _STRING,
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_KEY_VALUE),
        "arrows": _array(_ARROW),
        "cubes": _UNUSED,
        "spheres": _UNUSED,
        "cylinders": _array(_CYLINDER),
        "lines": _UNUSED,
        "triangles": _UNUSED,
        "texts": _array(_TEXT),
        "models": _UNUSED,
    },
)
_DELETION = _obj(
    "foxglove.SceneEntityDeletion",
    {"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]}, "id": _STRING},
)


def _schema(body: dict[str, Any]) -> SchemaSpec:
    return SchemaSpec(body["title"], "jsonschema", orjson.dumps(body, option=orjson.OPT_INDENT_2))


SCENE_UPDATE_SCHEMA = _schema(
    {
        **_obj(
            "foxglove.SceneUpdate",
            {"deletions": _array(_DELETION), "entities": _array(_SCENE_ENTITY)},
        ),
        "description": "An update to the entities displayed in a 3D scene",
    }
)
EVENT_SCHEMA = _schema(
    {
        **_obj(
            "rangeteach.Event",
            {
                "v": {"type": "integer", "const": EVENT_VERSION},
                "stamp_ns": {"type": "integer", "minimum": 0},
                "kind": _STRING,
                "payload": {"type": "object"},
            },
        ),
        "description": "Something a service did or decided (model activated, refused, ...)",
    }
)


# ---------------------------------------------------------------- payloads


def _stamp(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def encode_scene_update(
    stamp_ns: int,
    frame_id: str,
    xy: np.ndarray,
    scores: np.ndarray,
    model_version: int | None,
    *,
    ground_z: float = 0.0,
) -> bytes:
    """foxglove.SceneUpdate: clear the previous scan's people, one cylinder entity each.

    ``xy`` (D, 2) in ``frame_id`` (the scan plane, z = 0); ``ground_z`` is the floor's z
    there (minus the LiDAR's mounting height) so the cylinders stand on it.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)  # (D, 2)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)  # (D,)
    if len(xy) != len(scores):
        raise ValueError(f"{len(xy)} positions but {len(scores)} scores")
    if not (np.isfinite(xy).all() and np.isfinite(scores).all()):
        raise ValueError("detections must be finite")
    stamp = _stamp(stamp_ns)
    version = "none" if model_version is None else str(model_version)
    entities = []
    for i, ((x, y), score) in enumerate(zip(xy.tolist(), scores.tolist(), strict=True)):
        color = {"r": 0.1, "g": 0.8, "b": 0.2, "a": 0.25 + 0.75 * min(max(score, 0.0), 1.0)}
        entities.append(
            {
                "timestamp": stamp,
                "frame_id": frame_id,
                "id": f"person-{i}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": True,
                "metadata": [
                    {"key": "score", "value": f"{score:.3f}"},
                    {"key": "model_version", "value": version},
                ],
                "arrows": [],
                "cubes": [],
                "spheres": [],
                "cylinders": [_person_cylinder(x, y, ground_z, color)],
                "lines": [],
                "triangles": [],
                "texts": [_person_label(x, y, ground_z, f"{score:.2f}")],
                "models": [],
            }
        )
    deletion = {"timestamp": stamp, "type": _ALL, "id": ""}
    return orjson.dumps({"deletions": [deletion], "entities": entities})


def encode_tracks_scene_update(
    stamp_ns: int,
    frame_id: str,
    ids: np.ndarray,
    xy: np.ndarray,
    velocity: np.ndarray,
    labels: Sequence[str],
    *,
    ground_z: float = 0.0,
) -> bytes:
    """foxglove.SceneUpdate of tracks: clear the previous scan's, then per track ids (T,)
    at xy (T, 2) moving at velocity (T, 2) (m/s, in ``frame_id``'s axes) an entity
    ``track-{id}`` with a cylinder, an arrow of one second's motion and ``labels`` (T,)
    as text (its id and state)."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)  # (T,)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)  # (T, 2)
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1, 2)  # (T, 2)
    if not len(ids) == len(xy) == len(velocity) == len(labels):
        raise ValueError(f"{len(ids)} ids, {len(xy)} positions, {len(velocity)} velocities")
    if not (np.isfinite(xy).all() and np.isfinite(velocity).all()):
        raise ValueError("tracks must be finite")
    stamp = _stamp(stamp_ns)
    mid = ground_z + PERSON_HEIGHT_M / 2
    entities = []
    for track_id, (x, y), (vx, vy), label in zip(
        ids.tolist(), xy.tolist(), velocity.tolist(), labels, strict=True
    ):
        hue = (track_id * 0.618033988749895) % 1.0
        color = {"r": hue, "g": 1.0 - hue, "b": 0.5, "a": 0.8}
        speed, heading = math.hypot(vx, vy), math.atan2(vy, vx)
        turned = {"x": 0.0, "y": 0.0, "z": math.sin(heading / 2), "w": math.cos(heading / 2)}
        entities.append(
            {
                "timestamp": stamp,
                "frame_id": frame_id,
                "id": f"track-{track_id}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": True,
                "metadata": [{"key": "track", "value": label}],
                "arrows": [
                    {
                        "pose": {"position": {"x": x, "y": y, "z": mid}, "orientation": turned},
                        "shaft_length": speed,
                        "shaft_diameter": 0.05,
                        "head_length": 0.1,
                        "head_diameter": 0.1,
                        "color": color,
                    }
                ],
                "cubes": [],
                "spheres": [],
                "cylinders": [_person_cylinder(x, y, ground_z, color)],
                "lines": [],
                "triangles": [],
                "texts": [_person_label(x, y, ground_z, label)],
                "models": [],
            }
        )
    deletion = {"timestamp": stamp, "type": _ALL, "id": ""}
    return orjson.dumps({"deletions": [deletion], "entities": entities})


def _person_cylinder(
    x: float, y: float, ground_z: float, color: dict[str, float]
) -> dict[str, Any]:
    """A person-sized cylinder standing on the floor at (x, y)."""
    return {
        "pose": {
            "position": {"x": x, "y": y, "z": ground_z + PERSON_HEIGHT_M / 2},
            "orientation": _IDENTITY,
        },
        "size": {"x": PERSON_DIAMETER_M, "y": PERSON_DIAMETER_M, "z": PERSON_HEIGHT_M},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": color,
    }


def _person_label(x: float, y: float, ground_z: float, text: str) -> dict[str, Any]:
    """White text floating just above a person's head at (x, y)."""
    return {
        "pose": {
            "position": {"x": x, "y": y, "z": ground_z + PERSON_HEIGHT_M + 0.1},
            "orientation": _IDENTITY,
        },
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
        "text": text,
    }


def encode_event(stamp_ns: int, kind: str, payload: Mapping[str, Any]) -> bytes:
    """rangeteach.Event JSON; TypeError if ``payload`` is not JSON-serialisable."""
    body = {"v": EVENT_VERSION, "stamp_ns": stamp_ns, "kind": kind, "payload": dict(payload)}
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


# ---------------------------------------------------------------- the log


class _RecentStamps:
    """Bounded memory of (topic, stamp) already written, oldest forgotten first."""

    def __init__(self, per_topic: int = _SEEN_PER_TOPIC) -> None:
        self._per_topic = per_topic
        self._seen: dict[str, tuple[deque[int], set[int]]] = {}

    def first_time(self, topic: str, stamp_ns: int) -> bool:
        order, members = self._seen.setdefault(topic, (deque(), set()))
        if stamp_ns in members:
            return False
        order.append(stamp_ns)
        members.add(stamp_ns)
        if len(order) > self._per_topic:
            members.discard(order.popleft())
        return True


@dataclass
class _Segment:
    dataset: DatasetWriter | None  # None: a log without a rig (events and detections only)
    mcap: McapWriter
    opened_at: float  # time.monotonic()
    recent: _RecentStamps = field(default_factory=_RecentStamps)

    def close(self) -> Path:
        return self.dataset.close() if self.dataset is not None else self.mcap.close()


class RunLog:
    """A rotating sequence of MCAP segments; thread-safe; a context manager.

    Without a rig only ``write_detections`` and ``write_event`` are possible until
    ``set_rig``. Segments open at their first message, so an idle log leaves no files.
    """

    def __init__(
        self,
        directory: Path,
        prefix: str,
        rig: Rig | None,
        *,
        max_bytes: int = 256 * MiB,
        max_seconds: float = 600.0,
        flush_interval_s: float = 2.0,
    ) -> None:
        if max_bytes < 4096 or not max_seconds > 0 or flush_interval_s < 0:
            raise ValueError(
                f"need max_bytes >= 4096, max_seconds > 0, flush_interval_s >= 0; got "
                f"{max_bytes}, {max_seconds}, {flush_interval_s}"
            )
        self.directory = Path(directory)
        self.prefix = check_name(prefix, "log prefix")
        self._rig = rig
        self._max_bytes = max_bytes
        self._max_seconds = max_seconds
        self._flush_interval_s = flush_interval_s
        # A chunk is flushed whole, so the file grows in chunk steps: keep them small
        # against max_bytes, so a segment overshoots it by little.
        self._chunk_size = min(MiB, max_bytes // 8)
        self._lock = threading.Lock()
        self._segment: _Segment | None = None
        self._index = 0
        self._closed_paths: list[Path] = []
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def rig(self) -> Rig | None:
        return self._rig

    @property
    def segments(self) -> list[Path]:
        """Finished segments (``.mcap``), oldest first."""
        with self._lock:
            return list(self._closed_paths)

    @property
    def current_path(self) -> Path | None:
        """The ``.mcap.part`` being written, if a segment is open."""
        with self._lock:
            return None if self._segment is None else self._segment.mcap.part_path

    def write_frame(self, frame: Frame) -> None:
        """Scan (and a keyframe's history), boxes (with truth), odometry and truth; boxes and
        odometry shared with an earlier frame of this segment are written once."""
        with self._lock:
            segment = self._open()
            if segment.dataset is None:
                raise ValueError("this run log has no rig: call set_rig before write_frame")
            segment.dataset.write_scan(frame.scan)
            if frame.history is not None:
                segment.dataset.write_history(frame.scan.stamp_ns, frame.history)
            for boxes in frame.boxes:
                if segment.recent.first_time(f"boxes/{boxes.camera}", boxes.stamp_ns):
                    segment.dataset.write_boxes(boxes)
            if frame.odometry is not None and segment.recent.first_time(
                "odom", frame.odometry.stamp_ns
            ):
                segment.dataset.write_odometry(frame.odometry)
            if frame.truth is not None:
                segment.dataset.write_truth(frame.truth)
            self._rotate_if_due()

    def write_detections(
        self, stamp_ns: int, xy: np.ndarray, scores: np.ndarray, model_version: int | None
    ) -> None:
        """Detections (D, 2) with scores (D,) of the scan at ``stamp_ns`` on /detections."""
        rig = self._rig
        frame_id = "laser" if rig is None else rig.lidar.frame_id
        ground = 0.0 if rig is None else -rig.lidar.mounting_height
        data = encode_scene_update(stamp_ns, frame_id, xy, scores, model_version, ground_z=ground)
        self._write(TOPIC_DETECTIONS, SCENE_UPDATE_SCHEMA, stamp_ns, data)

    def write_tracks(
        self,
        stamp_ns: int,
        ids: np.ndarray,
        xy: np.ndarray,
        velocity: np.ndarray,
        labels: Sequence[str],
    ) -> None:
        """Tracks ids (T,) at xy (T, 2) with velocity (T, 2) in the LiDAR frame on /tracks."""
        rig = self._rig
        frame_id = "laser" if rig is None else rig.lidar.frame_id
        ground = 0.0 if rig is None else -rig.lidar.mounting_height
        data = encode_tracks_scene_update(
            stamp_ns, frame_id, ids, xy, velocity, labels, ground_z=ground
        )
        self._write(TOPIC_TRACKS, SCENE_UPDATE_SCHEMA, stamp_ns, data)

    def write_event(self, stamp_ns: int, kind: str, payload: Mapping[str, Any]) -> None:
        self._write(TOPIC_EVENTS, EVENT_SCHEMA, stamp_ns, encode_event(stamp_ns, kind, payload))

    def set_rig(self, rig: Rig) -> None:
        """Use ``rig`` from now on; a different calibration starts a new segment."""
        with self._lock:
            if rig == self._rig:
                return
            self._rig = rig
            self._close_segment()

    def sync(self) -> None:
        """Flush and fsync the open segment now."""
        with self._lock:
            if self._segment is not None:
                self._segment.mcap.sync()

    def close_unfinished(self) -> None:
        """Close the log after a write or sync of it failed: the open segment stays the
        ``.part`` a crash would leave (``McapWriter.close_unfinished``) and nothing more is
        written to it. A writer that goes on opens a new log."""
        with self._lock:
            self._closed = True
            if self._segment is not None:
                segment, self._segment = self._segment, None
                segment.mcap.close_unfinished()

    def close(self) -> list[Path]:
        """Finish the open segment; every finished segment, oldest first."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._close_segment()
            return list(self._closed_paths)

    def _write(self, topic: str, schema: SchemaSpec, stamp_ns: int, data: bytes) -> None:
        if stamp_ns < 0:
            raise ValueError(f"stamps must be >= 0 ns, got {stamp_ns}")
        with self._lock:
            mcap = self._open().mcap
            mcap.write(mcap.channel(topic, JSON_ENCODING, schema), stamp_ns, data)
            self._rotate_if_due()

    def _open(self) -> _Segment:
        if self._closed:
            raise ValueError(f"run log {self.prefix} in {self.directory} is closed")
        if self._segment is not None and self._segment_age() >= self._max_seconds:
            self._close_segment()
        if self._segment is None:
            self._segment = self._new_segment()
        return self._segment

    def _new_segment(self) -> _Segment:
        path = self._next_path()
        info = {"producer": self.prefix, "segment": str(self._index)}
        if self._rig is None:
            mcap = McapWriter(
                path, chunk_size=self._chunk_size, flush_interval_s=self._flush_interval_s
            )
            mcap.add_metadata("rangeteach.runlog", info)
            segment = _Segment(None, mcap, time.monotonic())
        else:
            dataset = DatasetWriter(
                path,
                self._rig,
                info,
                chunk_size=self._chunk_size,
                flush_interval_s=self._flush_interval_s,
            )
            segment = _Segment(dataset, dataset.mcap, time.monotonic())
        _log.info("run log segment %s", path)
        return segment

    def _next_path(self) -> Path:
        """The next free ``PREFIX-YYYYmmddTHHMMSS-NNN.mcap`` (no ``.mcap`` or ``.part``)."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
        while True:
            path = self.directory / f"{self.prefix}-{stamp}-{self._index:03d}.mcap"
            self._index += 1
            if not path.exists() and not path.with_name(path.name + ".part").exists():
                return path

    def _segment_age(self) -> float:
        return 0.0 if self._segment is None else time.monotonic() - self._segment.opened_at

    def _rotate_if_due(self) -> None:
        """After a write: a segment past its size closes (its age is checked before writes)."""
        if self._segment is not None and _size(self._segment.mcap.part_path) >= self._max_bytes:
            self._close_segment()

    def _close_segment(self) -> None:
        if self._segment is not None:
            segment, self._segment = self._segment, None
            self._closed_paths.append(segment.close())


def _size(path: Path) -> int:
    try:
        return os.stat(path).st_size
    except FileNotFoundError:
        return 0


@dataclass(frozen=True)
class Coverage:
    """How many of the robot's scans a run log's edge detected on."""

    scans: int  # every scan the edge received (``/scan/raw``)
    detected: int  # one ``/detections`` message per detected scan

    @property
    def rate(self) -> float:
        return self.detected / self.scans if self.scans else 0.0

    def as_json(self) -> dict[str, float | int]:
        return {"scans": self.scans, "detected": self.detected, "rate": round(self.rate, 4)}


def coverage(log_dir: Path) -> Coverage:
    """Scans and detections logged over every finished segment of a run log's directory."""
    scans = detected = 0
    for path in sorted(log_dir.glob("*.mcap")):
        with McapLog(path) as log:
            for message in log.messages((TOPIC_SCAN_RAW, TOPIC_DETECTIONS)):
                scans += message.topic == TOPIC_SCAN_RAW
                detected += message.topic == TOPIC_DETECTIONS
    return Coverage(scans, detected)
