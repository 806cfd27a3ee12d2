"""The JackRabbot dataset (JRDB, 2019/2022 release) on disk: reading sequences, writing them.

Layout under ``train_dataset/`` (or ``test_dataset/``), per sequence ``<seq>``:

- ``rosbags/<seq>.bag``: ROS 1 bag, the merged scan on ``/segway/scan_multi``
  (sensor_msgs/LaserScan), read with ``rosbags`` (no ROS install);
- ``lasers/<seq>/NNNNNN.txt`` + ``lasers/<seq>/timestamps.txt``: the same scans as the
  release's ``setup_jrdb_dataset.py`` extracts them (ranges, and the bag's record times
  in seconds, space-separated);
- ``timestamps/<seq>/frames_pc.json``, ``frames_img.json`` (the release) and, once
  prepared, ``frames_pc_im_laser.json`` (each point-cloud frame with its nearest stitched
  image and laser scan);
- ``labels/labels_3d/<seq>.json``: 3D boxes per point-cloud file;
- ``labels/labels_2d_stitched/<seq>.json`` (optional): 2D person boxes per stitched image;
- ``detections/detections_2d_stitched/<seq>.json``: the shipped image detector's boxes.

Every laser scan is a frame, in time order. A scan that is the match of a point-cloud
frame (the prepared json's ``laser_frame``, else the nearest scan by the bag's record time,
as the release matches) takes that frame's 3D labels as truth and its stitched image's
detections as the boxes of camera ``stitched``; any other scan takes the detections of the
image nearest to it and no truth (``frames="annotated"`` drops those). Two point-cloud
frames matched to one scan: the first wins, the other is counted.

Truth, as the release makes it: boxes with ``cz - h/2 < -0.69`` (on the ground) in the
base frame, their centres rotated into the laser frame (the laser is turned pi/120 about z
against the base, SPEC 9), ``num_points`` counted on the scan. The 3D labels are taken to
be in the base frame, not the upper velodyne's: the release's ``jrdb_dataset`` applies only
``base_to_laser`` to them, and its plots draw them untransformed beside velodyne points
moved into the base (the velodyne-to-base step would turn them by 0.085 rad).
Scan stamps: ``header.stamp`` from a bag, the record time from the prepared layout (the
only one it keeps).
Malformed labels or detections of one frame are dropped and counted (a frame loses its
truth or its boxes, never half of them); files that are not JSON are a ``JrdbError``
naming the file and line.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson

from common.data.drow import person_truth
from common.data.frame import BoxTruth, CameraBoxes, Frame, GroundTruth, Scan
from common.data.mcaplog import DatasetError
from common.data.sensors import CylindricalCamera, LidarSpec, Rig, mount_camera
from common.data.stream import FrameStream
from common.data.textfields import NS, ns_to_seconds, seconds_to_ns, seconds_value_to_ns

_log = logging.getLogger(__name__)

SCAN_TOPIC = "/segway/scan_multi"
LASER_MSGTYPE = "sensor_msgs/msg/LaserScan"
CAMERA = "stitched"
# SPEC 9: the stitched panorama, and the laser 0.5 m below its centre, turned pi/120.
PANORAMA_WIDTH = 3760
PANORAMA_HEIGHT = 480
PANORAMA_F = 485.78
PANORAMA_CY = 0.4375 * PANORAMA_HEIGHT
LASER_YAW_IN_BASE = math.pi / 120
LASER_Z_IN_BASE = -0.5
# The release's rule for boxes on the ground (their bottom below this, base frame, m).
GROUND_BOTTOM_MAX = -0.69
# Assumed for the prepared layout (its txt files keep no geometry): the release's
# linspace(-pi, pi, N), and the jrdb-like preset's range limits and height.
RANGE_MIN = 0.05
RANGE_MAX = 29.5
MOUNTING_HEIGHT = 0.45
RATE_HZ = 15.0
FRAME_ID = "laser"
PERSON_LABEL = "pedestrian"
DETECTION_LABEL = "person"

LaserSource = Literal["rosbag", "lasers"]
FrameSelection = Literal["all", "annotated"]


class JrdbError(DatasetError):
    """A JRDB file that cannot be used; names the file and, where known, the line."""

    def __init__(self, path: Path, reason: str, line: int | None = None) -> None:
        where = str(path) if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {reason}")
        self.path = path
        self.line = line


def jrdb_lidar(
    beams: int,
    *,
    angle_min: float = -math.pi,
    angle_increment: float | None = None,
    range_min: float = RANGE_MIN,
    range_max: float = RANGE_MAX,
    frame_id: str = FRAME_ID,
) -> LidarSpec:
    """The merged scan; by default the release's bearings ``linspace(-pi, pi, beams)``."""
    return LidarSpec(
        frame_id=frame_id,
        beams=beams,
        angle_min=angle_min,
        angle_increment=2.0 * math.pi / (beams - 1) if angle_increment is None else angle_increment,
        range_min=range_min,
        range_max=range_max,
        mounting_height=MOUNTING_HEIGHT,
        rate_hz=RATE_HZ,
    )


def stitched_camera() -> CylindricalCamera:
    """SPEC 9's stitched panorama: its centre 0.5 m above the scan, turned pi/120 from it."""
    return CylindricalCamera(
        name=CAMERA,
        width=PANORAMA_WIDTH,
        height=PANORAMA_HEIGHT,
        f=PANORAMA_F,
        cy=PANORAMA_CY,
        rate_hz=RATE_HZ,
        T_camera_lidar=mount_camera(
            0.0, 0.0, -LASER_Z_IN_BASE, yaw=-LASER_YAW_IN_BASE, optical=False
        ),
    )


def jrdb_rig(lidar: LidarSpec) -> Rig:
    return Rig(lidar=lidar, cameras=(stitched_camera(),))


def base_to_laser(xy_base: np.ndarray) -> np.ndarray:
    """Base-frame positions (P, 2) -> laser frame (P, 2) float64 (rotate by -pi/120)."""
    c, s = math.cos(LASER_YAW_IN_BASE), math.sin(LASER_YAW_IN_BASE)
    # Row vectors: p_laser = R_z(-yaw) p_base, i.e. p_base @ R_z(-yaw).T = p_base @ R_z(yaw).
    return np.asarray(xy_base, dtype=np.float64).reshape(-1, 2) @ np.array([[c, -s], [s, c]])


def laser_to_base(xy_laser: np.ndarray) -> np.ndarray:
    """Laser-frame positions (P, 2) -> base frame (P, 2) float64 (rotate by +pi/120)."""
    c, s = math.cos(LASER_YAW_IN_BASE), math.sin(LASER_YAW_IN_BASE)
    return np.asarray(xy_laser, dtype=np.float64).reshape(-1, 2) @ np.array([[c, s], [-s, c]])


# ---------------------------------------------------------------- where things are


@dataclass(frozen=True)
class SequenceFiles:
    """The files of one sequence inside a ``<split>_dataset`` directory."""

    dataset_dir: Path
    name: str

    @property
    def bag(self) -> Path:
        return self.dataset_dir / "rosbags" / f"{self.name}.bag"

    @property
    def lasers(self) -> Path:
        return self.dataset_dir / "lasers" / self.name

    @property
    def timestamps(self) -> Path:
        return self.dataset_dir / "timestamps" / self.name

    @property
    def labels_3d(self) -> Path:
        return self.dataset_dir / "labels" / "labels_3d" / f"{self.name}.json"

    @property
    def labels_2d(self) -> Path:
        return self.dataset_dir / "labels" / "labels_2d_stitched" / f"{self.name}.json"

    @property
    def detections(self) -> Path:
        return self.dataset_dir / "detections" / "detections_2d_stitched" / f"{self.name}.json"


def sequence_of(path: str | os.PathLike[str]) -> tuple[SequenceFiles, LaserSource]:
    """``.../rosbags/<seq>.bag`` or ``.../lasers/<seq>`` -> its sequence and laser source."""
    p = Path(path)
    if p.suffix == ".bag" and p.parent.name == "rosbags":
        return SequenceFiles(p.parent.parent, p.stem), "rosbag"
    if p.parent.name == "lasers" and p.is_dir():
        return SequenceFiles(p.parent.parent, p.name), "lasers"
    raise JrdbError(p, "not a JRDB sequence: expected rosbags/<seq>.bag or lasers/<seq>/")


def jrdb_sequences(
    dataset_dir: str | os.PathLike[str], *, prefer: LaserSource = "rosbag"
) -> list[Path]:
    """One path per sequence of a ``<split>_dataset`` directory, sorted by name: its bag,
    or its prepared lasers where it has no bag (or where ``prefer`` says so)."""
    root = Path(dataset_dir)
    bags = {p.stem: p for p in (root / "rosbags").glob("*.bag")}
    lasers = {p.name: p for p in (root / "lasers").glob("*") if p.is_dir()}
    names = sorted(set(bags) | set(lasers))
    if not names:
        raise JrdbError(root, "no JRDB sequence here (rosbags/*.bag or lasers/<seq>/)")
    first, second = (bags, lasers) if prefer == "rosbag" else (lasers, bags)
    return [first.get(n) or second[n] for n in names]


# ---------------------------------------------------------------- json files


def load_json(path: Path) -> Any:
    """A JSON file's value; JrdbError naming the file and line if unreadable or not JSON."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise JrdbError(path, f"cannot read: {err}") from err
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as err:
        raise JrdbError(path, f"not JSON: {err.msg}", line=err.lineno) from err


def _member(value: Any, key: str, kind: type, path: Path) -> Any:
    if not isinstance(value, dict) or not isinstance(value.get(key), kind):
        raise JrdbError(path, f"expected an object with {key!r} ({kind.__name__})")
    return value[key]


@dataclass(frozen=True)
class Image:
    stamp_ns: int
    file: str  # basename, the key of detections and 2D labels


@dataclass(frozen=True)
class CloudFrame:
    """A point-cloud frame: its labels' key, its image and (prepared) its laser scan."""

    stamp_ns: int
    file: str  # pcd basename, the key of the 3D labels
    image: int  # index into FrameTable.images, -1: the sequence has no image
    laser: int | None  # the prepared json's scan index; None: nearest by time


@dataclass(frozen=True)
class FrameTable:
    images: tuple[Image, ...]  # in time order
    clouds: tuple[CloudFrame, ...]


def _stitched(cameras: Any, path: Path) -> Image:
    if not isinstance(cameras, list):
        raise JrdbError(path, "'cameras' is not a list")
    for camera in cameras:
        if isinstance(camera, dict) and "stitched" in str(camera.get("name", "")):
            return Image(seconds_value_to_ns(camera["timestamp"]), Path(camera["url"]).name)
    raise JrdbError(path, "a frame has no stitched image")


def _cloud_file(frame: Any, path: Path) -> tuple[int, str]:
    clouds = _member(frame, "pointclouds", list, path)
    if not clouds or not isinstance(clouds[0], dict) or "url" not in clouds[0]:
        raise JrdbError(path, "a frame has no point cloud")
    return seconds_value_to_ns(frame["timestamp"]), Path(clouds[0]["url"]).name


def read_frame_table(files: SequenceFiles) -> FrameTable:
    """The sequence's point-cloud and image frames, matched as the release matches them."""
    prepared = files.timestamps / "frames_pc_im_laser.json"
    images = files.timestamps / "frames_img.json"
    try:
        if prepared.is_file():
            # The prepared table lists matched images only: the rest serve the other scans.
            return _prepared_table(prepared, images if images.is_file() else None)
        return _release_table(files.timestamps / "frames_pc.json", images)
    except (KeyError, TypeError, ValueError) as err:
        raise JrdbError(files.timestamps, f"malformed frame table: {err}") from err


def _prepared_table(path: Path, images_path: Path | None) -> FrameTable:
    entries = _member(load_json(path), "data", list, path)
    images: dict[str, Image] = {}
    if images_path is not None:
        for image in _images(images_path):
            images[image.file] = image
    raw: list[tuple[int, str, str, int]] = []
    for entry in entries:
        stamp, cloud = _cloud_file(_member(entry, "pc_frame", dict, path), path)
        image = _stitched(_member(entry, "im_frame", dict, path).get("cameras"), path)
        images.setdefault(image.file, image)
        laser_url = _member(entry, "laser_frame", dict, path)["url"]
        raw.append((stamp, cloud, image.file, int(Path(laser_url).stem)))
    ordered = tuple(sorted(images.values(), key=lambda i: i.stamp_ns))
    index = {image.file: i for i, image in enumerate(ordered)}
    clouds = tuple(CloudFrame(s, c, index[im], laser) for s, c, im, laser in raw)
    return FrameTable(ordered, clouds)


def _release_table(clouds_path: Path, images_path: Path) -> FrameTable:
    for path in (clouds_path, images_path):
        if not path.is_file():
            raise JrdbError(path, "missing (and no prepared frames_pc_im_laser.json)")
    images = _images(images_path)
    stamps = np.array([i.stamp_ns for i in images], dtype=np.int64)  # (I,)
    clouds = []
    for entry in _member(load_json(clouds_path), "data", list, clouds_path):
        stamp, cloud = _cloud_file(entry, clouds_path)
        image = nearest(stamps, stamp) if len(stamps) else -1
        clouds.append(CloudFrame(stamp, cloud, image, None))
    return FrameTable(images, tuple(clouds))


def _images(path: Path) -> tuple[Image, ...]:
    """The stitched images of ``frames_img.json``, in time order."""
    entries = _member(load_json(path), "data", list, path)
    found = (_stitched(_member(e, "cameras", list, path), path) for e in entries)
    return tuple(sorted(found, key=lambda i: i.stamp_ns))


def nearest(stamps: np.ndarray, stamp_ns: int) -> int:
    """Index of the stamp (sorted (K,) int64, K > 0) nearest to stamp_ns; earlier on a tie."""
    i = int(np.searchsorted(stamps, stamp_ns))
    if i == 0:
        return 0
    if i == len(stamps):
        return len(stamps) - 1
    return i - 1 if stamp_ns - stamps[i - 1] <= stamps[i] - stamp_ns else i


# ---------------------------------------------------------------- lasers


@dataclass(frozen=True)
class LaserScan:
    record_ns: int  # when the bag recorded it: what the release matches on
    scan: Scan


def read_bag_scans(bag: Path, topic: str = SCAN_TOPIC) -> Iterator[LaserScan]:
    """The bag's LaserScans on topic, in record order (``rosbags``' own type definitions)."""
    from rosbags.highlevel import AnyReader  # imported here: a second or so, bags only

    try:
        with AnyReader([bag]) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                topics = sorted({c.topic for c in reader.connections})
                raise JrdbError(bag, f"no {topic} in the bag (it has {topics})")
            for connection, record_ns, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                yield LaserScan(int(record_ns), scan_from_message(msg))
    except JrdbError:
        raise
    except Exception as err:  # rosbags raises its own error types for broken bags
        raise JrdbError(bag, f"not a readable ROS 1 bag: {type(err).__name__}: {err}") from err


def scan_from_message(msg: Any) -> Scan:
    """sensor_msgs/LaserScan -> Scan (header.stamp, its frame; a clockwise scan reversed)."""
    ranges = np.asarray(msg.ranges, dtype=np.float32)  # (N,)
    angle_min, increment = float(msg.angle_min), float(msg.angle_increment)
    if increment < 0:  # REP-103 scans here count counter-clockwise
        ranges, angle_min, increment = ranges[::-1].copy(), float(msg.angle_max), -increment
    stamp = int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)
    return Scan(
        stamp_ns=stamp,
        frame_id=str(msg.header.frame_id) or FRAME_ID,
        angle_min=angle_min,
        angle_increment=increment,
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        ranges=ranges,
    )


def read_laser_stamps(directory: Path) -> list[int]:
    path = directory / "timestamps.txt"
    try:
        return [seconds_to_ns(t) for t in path.read_text().split()]
    except OSError as err:
        raise JrdbError(path, f"cannot read: {err}") from err
    except ValueError as err:
        raise JrdbError(path, f"not a list of seconds: {err}") from err


def read_laser_file(path: Path) -> np.ndarray:
    """One prepared scan (N,) float32; JrdbError if it does not parse."""
    try:
        return np.array(path.read_text().split(), dtype=np.float32)
    except (OSError, ValueError) as err:
        raise JrdbError(path, f"not a scan: {err}") from err


def laser_path(directory: Path, index: int) -> Path:
    return directory / f"{index:06d}.txt"


def read_prepared_scans(directory: Path, lidar: LidarSpec) -> Iterator[LaserScan]:
    """The prepared scans of a sequence; a scan file of the wrong length is a JrdbError."""
    for index, stamp in enumerate(read_laser_stamps(directory)):
        path = laser_path(directory, index)
        ranges = read_laser_file(path)
        if len(ranges) != lidar.beams:
            raise JrdbError(path, f"{len(ranges)} ranges, the sequence's scans have {lidar.beams}")
        scan = Scan(
            stamp_ns=stamp,
            frame_id=lidar.frame_id,
            angle_min=lidar.angle_min,
            angle_increment=lidar.angle_increment,
            range_min=lidar.range_min,
            range_max=lidar.range_max,
            ranges=ranges,
        )
        yield LaserScan(stamp, scan)


def lidar_of(scan: Scan) -> LidarSpec:
    return LidarSpec(
        frame_id=scan.frame_id,
        beams=len(scan.ranges),
        angle_min=scan.angle_min,
        angle_increment=scan.angle_increment,
        range_min=scan.range_min,
        range_max=scan.range_max,
        mounting_height=MOUNTING_HEIGHT,
        rate_hz=RATE_HZ,
    )


# ---------------------------------------------------------------- labels and detections


def _box_xyxy(value: Any) -> tuple[float, float, float, float]:
    """JRDB's [x0, y0, w, h] -> x1 y1 x2 y2; ValueError unless four finite numbers, w, h >= 0."""
    if not isinstance(value, list) or len(value) != 4:
        raise ValueError(f"box {value!r} is not [x0, y0, w, h]")
    x0, y0, w, h = (float(v) for v in value)
    if not all(math.isfinite(v) for v in (x0, y0, w, h)) or w < 0 or h < 0:
        raise ValueError(f"box {value!r} is not finite with w, h >= 0")
    return x0, y0, x0 + w, y0 + h


def parse_detections(entries: Any) -> tuple[np.ndarray, np.ndarray]:
    """One image's detections -> person boxes (M, 4) float32 x1 y1 x2 y2, scores (M,)."""
    if not isinstance(entries, list):
        raise ValueError("detections of an image are not a list")
    boxes, scores = [], []
    for entry in entries:
        if not str(entry.get("label_id", DETECTION_LABEL)).startswith(DETECTION_LABEL):
            continue
        score = float(entry["score"])
        if not 0.0 <= score <= 1.0:
            raise ValueError(f"score {score!r} is not in [0, 1]")
        boxes.append(_box_xyxy(entry["box"]))
        scores.append(score)
    return (
        np.array(boxes, dtype=np.float32).reshape(-1, 4),
        np.array(scores, dtype=np.float32),
    )


def parse_box_labels(entries: Any) -> BoxTruth:
    """One image's 2D person labels as BoxTruth (the paper's "2D annotations").

    Which detector box came from whom is unknown (-1 for every box, filled in by the
    reader), and so is how much of each person is visible (1).
    """
    if not isinstance(entries, list):
        raise ValueError("labels of an image are not a list")
    ids, boxes = [], []
    for entry in entries:
        label = str(entry["label_id"])
        if not label.startswith(PERSON_LABEL):
            continue
        ids.append(_label_number(label))
        boxes.append(_box_xyxy(entry["box"]))
    return BoxTruth(
        box_person_ids=np.zeros(0, dtype=np.int64),
        person_ids=np.array(ids, dtype=np.int64),
        person_boxes=np.array(boxes, dtype=np.float32).reshape(-1, 4),
        visible_fraction=np.ones(len(ids), dtype=np.float32),
    )


def _label_number(label: str) -> int:
    _, _, number = label.partition(":")
    return int(number)


def parse_people(entries: Any) -> tuple[np.ndarray, np.ndarray]:
    """One cloud's 3D labels -> ids (P,) and laser-frame centres (P, 2) of people on the
    ground (the release's ``cz - h/2 < -0.69``); ValueError if any label is malformed."""
    if not isinstance(entries, list):
        raise ValueError("labels of a point cloud are not a list")
    ids, centres = [], []
    for entry in entries:
        label = str(entry["label_id"])
        if not label.startswith(PERSON_LABEL):
            continue
        box = entry["box"]
        cx, cy, cz, h = (float(box[k]) for k in ("cx", "cy", "cz", "h"))
        if not all(math.isfinite(v) for v in (cx, cy, cz, h)):
            raise ValueError(f"box of {label} is not finite")
        if cz - 0.5 * h < GROUND_BOTTOM_MAX:
            ids.append(_label_number(label))
            centres.append((cx, cy))
    xy = base_to_laser(np.array(centres, dtype=np.float64).reshape(-1, 2))  # (P, 2)
    return np.array(ids, dtype=np.int64), xy


# ---------------------------------------------------------------- reading


@dataclass(frozen=True)
class JrdbInfo:
    """What a JRDB sequence is, as ``common.data.dataset.DatasetInfo`` says of a file."""

    path: Path  # the bag, or the prepared lasers directory
    rig: Rig
    info: Mapping[str, str]  # dataset, split, sequence, source
    files: SequenceFiles
    source: LaserSource

    @property
    def name(self) -> str:
        return self.files.name


def open_jrdb(path: str | os.PathLike[str]) -> JrdbInfo:
    """A sequence's rig (the first scan's geometry for a bag) and provenance."""
    files, source = sequence_of(path)
    if source == "rosbag":
        first = next(read_bag_scans(files.bag), None)
        if first is None:
            raise JrdbError(files.bag, f"no scan on {SCAN_TOPIC}")
        lidar = lidar_of(first.scan)
    else:
        stamps = read_laser_stamps(files.lasers)
        if not stamps:
            raise JrdbError(files.lasers / "timestamps.txt", "no scan")
        lidar = jrdb_lidar(len(read_laser_file(laser_path(files.lasers, 0))))
    split = files.dataset_dir.name.removesuffix("_dataset")
    info = {"dataset": "jrdb", "split": split, "sequence": files.name, "source": source}
    return JrdbInfo(Path(path), jrdb_rig(lidar), info, files, source)


class JrdbReader(FrameStream):
    """Frames of one JRDB sequence in time order (module doc); drops counted in ``skipped``.

    ``skipped`` keys: ``labels`` (a cloud's malformed labels: its scan has no truth),
    ``detections`` (an image's malformed detections: no boxes), ``2d labels``,
    ``shared scans`` (a second cloud frame matched to an already matched scan),
    ``unmatched clouds`` (a prepared laser index past the last scan).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        frames: FrameSelection = "all",
        limit: int | None = None,
    ) -> None:
        if limit is not None and limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        self.info = open_jrdb(path)
        super().__init__(self._stream(frames, limit))

    def _scans(self) -> list[LaserScan]:
        files = self.info.files
        if self.info.source == "rosbag":
            return list(read_bag_scans(files.bag))
        return list(read_prepared_scans(files.lasers, self.info.rig.lidar))

    def _stream(self, selection: FrameSelection, limit: int | None) -> Generator[Frame, None, None]:
        files = self.info.files
        table = read_frame_table(files)
        scans = self._scans()
        people = self._keyed(files.labels_3d, "labels", "labels 3d")
        detections = self._keyed(files.detections, "detections", "detections")
        box_labels = (
            self._keyed(files.labels_2d, "labels", "2d labels") if files.labels_2d.is_file() else {}
        )
        matched = self._match(table, [s.record_ns for s in scans])
        image_stamps = np.array([i.stamp_ns for i in table.images], dtype=np.int64)  # (I,)
        emitted = 0
        for index, laser in enumerate(scans):
            cloud = matched.get(index)
            truth = None if cloud is None else self._truth(laser.scan, people.get(cloud.file))
            if truth is None and selection == "annotated":
                continue
            if cloud is not None:
                image: Image | None = table.images[cloud.image] if cloud.image >= 0 else None
            elif len(image_stamps):
                image = table.images[nearest(image_stamps, laser.record_ns)]
            else:
                image = None
            boxes = () if image is None else self._boxes(image, detections, box_labels)
            yield Frame(scan=laser.scan, boxes=boxes, truth=truth)
            emitted += 1
            if limit is not None and emitted >= limit:
                return
        if self.skipped:
            _log.warning("%s: dropped %s", self.info.path, dict(self.skipped))

    def _match(self, table: FrameTable, record_ns: Sequence[int]) -> dict[int, CloudFrame]:
        """Scan index -> the cloud frame matched to it (the first, where several are)."""
        stamps = np.asarray(record_ns, dtype=np.int64)  # (S,)
        matched: dict[int, CloudFrame] = {}
        if not len(stamps):
            return matched
        for cloud in table.clouds:
            index = cloud.laser if cloud.laser is not None else nearest(stamps, cloud.stamp_ns)
            if not 0 <= index < len(stamps):
                self._skip("unmatched clouds", f"{cloud.file} names scan {index}")
            elif index in matched:
                self._skip("shared scans", f"{cloud.file} and {matched[index].file} -> {index}")
            else:
                matched[index] = cloud
        return matched

    def _keyed(self, path: Path, key: str, what: str) -> Mapping[str, Any]:
        """A labels/detections file's per-file dict; empty (logged) when the file is missing."""
        if not path.is_file():
            _log.warning("%s: no %s file %s", self.info.path, what, path)
            return {}
        return dict(_member(load_json(path), key, dict, path))

    def _truth(self, scan: Scan, entries: Any) -> GroundTruth | None:
        if entries is None:
            return None
        try:
            ids, xy = parse_people(entries)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            self._skip("labels", str(err))
            return None
        return person_truth(scan, xy, ids)

    def _boxes(
        self, image: Image, detections: Mapping[str, Any], box_labels: Mapping[str, Any]
    ) -> tuple[CameraBoxes, ...]:
        try:
            boxes, scores = parse_detections(detections.get(image.file, []))
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            self._skip("detections", f"{image.file}: {err}")
            return ()
        truth = None
        if image.file in box_labels:
            try:
                labels = parse_box_labels(box_labels[image.file])
                truth = BoxTruth(
                    box_person_ids=np.full(len(boxes), -1, dtype=np.int64),
                    person_ids=labels.person_ids,
                    person_boxes=labels.person_boxes,
                    visible_fraction=labels.visible_fraction,
                )
            except (KeyError, TypeError, ValueError, AttributeError) as err:
                self._skip("2d labels", f"{image.file}: {err}")
        return (CameraBoxes(image.stamp_ns, CAMERA, boxes, scores, truth),)

    def _skip(self, what: str, detail: str) -> None:
        if not self.skipped[what]:
            _log.warning("%s: dropping %s: %s", self.info.path, what, detail)
        self.skipped[what] += 1


def read_jrdb(
    path: str | os.PathLike[str], *, frames: FrameSelection = "all", limit: int | None = None
) -> JrdbReader:
    """Frames of a JRDB sequence (see JrdbReader); ``limit``: at most that many frames."""
    return JrdbReader(path, frames=frames, limit=limit)


# ---------------------------------------------------------------- writing


@dataclass(frozen=True)
class PersonBox:
    """What the writer assumes of a person's 3D box (the simulator has no body sizes)."""

    length: float = 0.5
    width: float = 0.5
    height: float = 1.7


def write_jrdb_sequence(
    dataset_dir: str | os.PathLike[str],
    name: str,
    scans: Sequence[Scan],
    truths: Sequence[GroundTruth | None],
    images: Sequence[CameraBoxes],
    *,
    mounting_height: float = MOUNTING_HEIGHT,
    person: PersonBox = PersonBox(),
) -> SequenceFiles:
    """Write one sequence in the release's layout, both laser forms and every json file.

    One point-cloud frame per scan, stamped like it (so the release's matching pairs them
    back); images are the camera frames given, each matched to its nearest cloud frame.
    """
    if len(scans) != len(truths):
        raise ValueError(f"{len(scans)} scans but {len(truths)} truths")
    if not scans:
        raise ValueError("a JRDB sequence needs at least one scan")
    files = SequenceFiles(Path(dataset_dir), name)
    ordered = sorted(images, key=lambda b: b.stamp_ns)
    _write_bag(files.bag, scans)
    _write_lasers(files.lasers, scans)
    image_stamps = np.array([b.stamp_ns for b in ordered], dtype=np.int64)  # (I,)
    cloud_images = [nearest(image_stamps, s.stamp_ns) if len(ordered) else -1 for s in scans]
    _write_frame_tables(files, scans, ordered, cloud_images)
    ground_z = LASER_Z_IN_BASE - mounting_height
    labels = {
        _cloud_name(i): _labels_3d(truth, ground_z, person)
        for i, truth in enumerate(truths)
        if truth is not None
    }
    _write_json(files.labels_3d, {"labels": labels})
    detections = {_image_name(i): _detections(b, _image_name(i)) for i, b in enumerate(ordered)}
    _write_json(files.detections, {"detections": detections})
    labels_2d = {
        _image_name(i): _labels_2d(b.truth, _image_name(i))
        for i, b in enumerate(ordered)
        if b.truth is not None
    }
    _write_json(files.labels_2d, {"labels": labels_2d})
    return files


def _cloud_name(index: int) -> str:
    return f"{index:06d}.pcd"


def _image_name(index: int) -> str:
    return f"{index:06d}.jpg"


def _seconds(stamp_ns: int) -> float:
    return float(ns_to_seconds(stamp_ns))


def _write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY))


def _write_bag(path: Path, scans: Sequence[Scan]) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    laser_scan = store.types[LASER_MSGTYPE]
    header = store.types["std_msgs/msg/Header"]
    time = store.types["builtin_interfaces/msg/Time"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)  # rosbags refuses to overwrite; exports are reproducible
    with Writer(path) as writer:
        connection = writer.add_connection(SCAN_TOPIC, LASER_MSGTYPE, typestore=store)
        for seq, scan in enumerate(scans):
            sec, nsec = divmod(scan.stamp_ns, NS)
            msg = laser_scan(
                header=header(seq=seq, stamp=time(sec=sec, nanosec=nsec), frame_id=scan.frame_id),
                angle_min=scan.angle_min,
                angle_max=scan.angle_min + (len(scan.ranges) - 1) * scan.angle_increment,
                angle_increment=scan.angle_increment,
                time_increment=0.0,
                scan_time=1.0 / RATE_HZ,
                range_min=scan.range_min,
                range_max=scan.range_max,
                ranges=np.asarray(scan.ranges, dtype=np.float32),
                intensities=np.zeros(0, dtype=np.float32),
            )
            # The record time is the stamp: the release matches frames on it.
            writer.write(connection, scan.stamp_ns, store.serialize_ros1(msg, LASER_MSGTYPE))


def _write_lasers(directory: Path, scans: Sequence[Scan]) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for index, scan in enumerate(scans):
        # The release's np.savetxt default: '%.18e', which keeps every float32 exactly.
        text = " ".join(f"{r:.18e}" for r in np.asarray(scan.ranges, dtype=np.float64).tolist())
        laser_path(directory, index).write_text(text + " ")
    stamps = " ".join(ns_to_seconds(s.stamp_ns) for s in scans)
    (directory / "timestamps.txt").write_text(stamps + " ")


def _write_frame_tables(
    files: SequenceFiles,
    scans: Sequence[Scan],
    images: Sequence[CameraBoxes],
    cloud_images: list[int],
) -> None:
    seq = files.name

    def cloud_frame(i: int, scan: Scan) -> dict[str, Any]:
        stamp = _seconds(scan.stamp_ns)
        clouds = [
            {
                "name": f"{which}_velodyne",
                "url": f"pointclouds/{which}_velodyne/{seq}/{_cloud_name(i)}",
                "timestamp": stamp,
            }
            for which in ("upper", "lower")
        ]
        return {"frame_id": i, "timestamp": stamp, "pointclouds": clouds}

    def image_frame(j: int, boxes: CameraBoxes) -> dict[str, Any]:
        stamp = _seconds(boxes.stamp_ns)
        url = f"images/image_stitched/{seq}/{_image_name(j)}"
        camera = {"name": "stitched_image0", "url": url, "timestamp": stamp}
        return {"frame_id": j, "timestamp": stamp, "cameras": [camera]}

    clouds = [cloud_frame(i, s) for i, s in enumerate(scans)]
    pictures = [image_frame(j, b) for j, b in enumerate(images)]
    _write_json(files.timestamps / "frames_pc.json", {"data": clouds})
    _write_json(files.timestamps / "frames_img.json", {"data": pictures})
    if not pictures:
        return  # the prepared table needs an image per frame
    merged = [
        {
            "pc_frame": cloud,
            "im_frame": pictures[cloud_images[i]],
            "laser_frame": {
                "url": f"lasers/{seq}/{i:06d}.txt",
                "name": "laser_combined",
                "timestamp": cloud["timestamp"],
            },
            "timestamp": cloud["timestamp"],
            "frame_id": cloud["frame_id"],
        }
        for i, cloud in enumerate(clouds)
    ]
    _write_json(files.timestamps / "frames_pc_im_laser.json", {"data": merged})


def _labels_3d(truth: GroundTruth, ground_z: float, person: PersonBox) -> list[dict[str, Any]]:
    xy = laser_to_base(truth.xy)  # (P, 2)
    cz = ground_z + 0.5 * person.height
    return [
        {
            "box": {
                "cx": float(x),
                "cy": float(y),
                "cz": cz,
                "l": person.length,
                "w": person.width,
                "h": person.height,
                "rot_z": 0.0,
            },
            "label_id": f"{PERSON_LABEL}:{int(i)}",
            "attributes": {"num_points": int(n)},
            "observation_angle": 0.0,
        }
        for (x, y), i, n in zip(
            xy.tolist(), truth.ids.tolist(), truth.num_points.tolist(), strict=True
        )
    ]


def _xywh(box: Sequence[float]) -> list[float]:
    x1, y1, x2, y2 = box
    return [x1, y1, x2 - x1, y2 - y1]


def _detections(boxes: CameraBoxes, file_id: str) -> list[dict[str, Any]]:
    return [
        {
            "box": _xywh(b),
            "score": float(s),
            "label_id": f"{DETECTION_LABEL}:-1",
            "file_id": file_id,
        }
        for b, s in zip(
            np.asarray(boxes.boxes, dtype=np.float64).tolist(), boxes.scores.tolist(), strict=True
        )
    ]


def _labels_2d(truth: BoxTruth, file_id: str) -> list[dict[str, Any]]:
    return [
        {
            "box": _xywh(b),
            "label_id": f"{PERSON_LABEL}:{int(i)}",
            "occlusion": "Fully_visible",
            "truncated": False,
            "no_eval": False,
            "file_id": file_id,
        }
        for b, i in zip(
            np.asarray(truth.person_boxes, dtype=np.float64).tolist(),
            truth.person_ids.tolist(),
            strict=True,
        )
    ]
