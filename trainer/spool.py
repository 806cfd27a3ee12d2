"""The trainer's spool: every received keyframe on disk before it is acknowledged.

Each robot and boot gets its own rotating run log, ``DIR/ROBOT/BOOT-YYYYmmddTHHMMSS-NNN.mcap``
(``common.data.runlog``): dataset files, since a robot's rig may differ between boots, that
replay like any recording (``read_frames``, ``trainer-service --replay``). After each frame
an ``/events`` record of kind ``keyframe`` names it: ``{robot, boot, seq, boxes: [[camera,
stamp_ns]], odometry: stamp_ns | null, history: scans}`` (a frame's history, the scans
before it for multi-scan models, is on ``/scan/history``). A restarted trainer reads those
records back to know which ``(robot, boot, seq)`` it holds, and rebuilds exactly the frames
it received from the stamps they name (re-pairing boxes by time could pair them
differently). Files a crash cut short (``.mcap.part``) are salvaged up to their last
complete chunk; a frame lost with its chunk was never acknowledged, so the edge sends it
again. A finished file whose bytes went bad on disk is read record by record, and only its
damaged chunks are lost.

A failed write or fsync (a full or failing disk) is a crash of that one file: the file is
closed where it stands and left as a ``.part`` (``RunLog.close_unfinished``), and the frames
of its stream added since its last good sync are forgotten, so that none of them is
acknowledged and each resend is written again, to a new file. Trusting the old file instead
would be wrong twice over: after a failed fsync the kernel may have dropped the pages it
could not write, and a later fsync of that file can succeed without them.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.data.dataset import (
    TOPIC_ODOM,
    TOPIC_SCAN_HISTORY,
    TOPIC_SCAN_RAW,
    TOPIC_TRUTH_PEOPLE,
    DatasetError,
    PayloadError,
    box_truth_topic,
    boxes_topic,
    decode_box_truth,
    decode_boxes,
    decode_odometry,
    decode_people_truth,
    decode_scan_history,
    decode_scan_raw,
    open_dataset,
)
from common.data.frame import (
    BoxTruth,
    CameraBoxes,
    Frame,
    GroundTruth,
    Odometry,
    Scan,
    ScanHistory,
)
from common.data.mcaplog import iter_messages
from common.data.recording import detect_format, read_recording
from common.data.retention import RetentionConfig, expired, remove, stat_files
from common.data.ros.topics import TopicMapping
from common.data.runlog import EVENT_VERSION, TOPIC_EVENTS, RunLog
from common.data.sensors import Rig
from common.wire.messages import BootId, Keyframe, RobotName
from trainer.dataset import Recording

_log = logging.getLogger(__name__)

KEYFRAME_EVENT = "keyframe"
MiB = 1 << 20

FrameKey = tuple[str, str, int]  # (robot, boot, seq)
_UNNAMEABLE = re.compile(r"[^A-Za-z0-9_.-]")


class SpoolConfig(BaseModel):
    """Where the spool lives and how its files rotate."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_bytes: int = Field(64 * MiB, ge=MiB, description="per spool file")
    max_seconds: float = Field(3600.0, gt=0.0, description="per spool file")
    memory_frames: int | None = Field(
        20_000, ge=1, description="newest frames kept in memory for rounds; None: all"
    )


@dataclass(frozen=True)
class SpooledFrame:
    """A received keyframe as the trainer holds it."""

    robot: str
    boot: str
    seq: int
    rig: Rig
    frame: Frame

    @property
    def key(self) -> FrameKey:
        return (self.robot, self.boot, self.seq)


class KeyframeRecord(BaseModel):
    """The ``/events`` payload naming a spooled frame."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot: RobotName
    boot: BootId
    seq: int = Field(ge=0)
    boxes: tuple[tuple[str, int], ...]  # (camera, stamp_ns) of each paired CameraBoxes
    odometry: int | None  # stamp_ns
    history: int = Field(0, ge=0)  # scans of the frame's history (0: none)

    @classmethod
    def of(cls, keyframe: Keyframe) -> KeyframeRecord:
        frame = keyframe.frame
        return cls(
            robot=keyframe.robot,
            boot=keyframe.boot,
            seq=keyframe.seq,
            boxes=tuple((b.camera, b.stamp_ns) for b in frame.boxes),
            odometry=None if frame.odometry is None else frame.odometry.stamp_ns,
            history=0 if frame.history is None else len(frame.history),
        )


class Spool:
    """Received keyframes: deduplicated, written, synced on demand; thread-safe.

    ``add`` writes (buffered); ``sync`` makes what was added so far durable, and the caller
    acknowledges only what is ``durable`` after it: a frame whose write or sync failed is
    forgotten (see the module's docstring). The newest ``memory_frames`` stay in memory for
    rounds.
    """

    def __init__(self, directory: Path, config: SpoolConfig | None = None) -> None:
        self.directory = Path(directory)
        self._config = config = config or SpoolConfig()
        self._lock = threading.Lock()
        self._logs: dict[tuple[str, str], RunLog] = {}
        self._seen: dict[tuple[str, str], set[int]] = {}
        # Added to a stream's file since its last good sync: not durable yet.
        self._unsynced: dict[tuple[str, str], set[int]] = {}
        self._frames: deque[SpooledFrame] = deque(maxlen=config.memory_frames)
        self._held = 0
        self.duplicates = 0
        self.directory.mkdir(parents=True, exist_ok=True)
        self._reload()

    def __len__(self) -> int:
        """Frames held on disk."""
        with self._lock:
            return self._held

    @property
    def held(self) -> int:
        """``len(spool)`` without waiting for the lock, which writes and fsyncs hold: for a
        scrape, which may show a count a moment old rather than wait on a hung disk."""
        return self._held

    def holds(self, key: FrameKey) -> bool:
        robot, boot, seq = key
        with self._lock:
            return seq in self._seen.get((robot, boot), ())

    def durable(self, key: FrameKey) -> bool:
        """Whether the frame is held and was synced: what may be acknowledged."""
        robot, boot, seq = key
        with self._lock:
            stream = (robot, boot)
            return seq in self._seen.get(stream, ()) and seq not in self._unsynced.get(stream, ())

    def add(self, keyframe: Keyframe) -> bool:
        """Write ``keyframe`` unless it is held already (then False: a resend). OSError if
        the write failed: then it and the stream's other frames not yet synced are
        forgotten, and a resend writes each again."""
        stream = (keyframe.robot, keyframe.boot)
        frame = keyframe.frame
        with self._lock:
            seen = self._seen.setdefault(stream, set())
            if keyframe.seq in seen:
                self.duplicates += 1
                return False
            record = KeyframeRecord.of(keyframe).model_dump(mode="json")
            try:
                log = self._log_for(keyframe)  # a new rig finishes a segment: a write too
                log.write_frame(frame)
                log.write_event(frame.scan.stamp_ns, KEYFRAME_EVENT, record)
            except OSError:
                self._forget_unsynced(stream)
                raise
            seen.add(keyframe.seq)
            self._unsynced.setdefault(stream, set()).add(keyframe.seq)
            self._held += 1
            self._frames.append(
                SpooledFrame(keyframe.robot, keyframe.boot, keyframe.seq, keyframe.rig, frame)
            )
            return True

    def sync(self) -> dict[tuple[str, str], OSError]:
        """Make every frame added so far durable, file by file; the streams ``(robot,
        boot)`` whose file failed to sync, with the error (their unsynced frames are
        forgotten: not ``durable``, and a resend is written again)."""
        failed: dict[tuple[str, str], OSError] = {}
        with self._lock:
            for stream, log in list(self._logs.items()):
                try:
                    log.sync()
                except OSError as err:
                    failed[stream] = err
                    self._forget_unsynced(stream)
                    continue
                self._unsynced.pop(stream, None)
        return failed

    def frames(self) -> list[SpooledFrame]:
        """The frames in memory, oldest first."""
        with self._lock:
            return list(self._frames)

    def files(self) -> list[Path]:
        """Every spool file, finished (.mcap) or cut short (.mcap.part)."""
        return sorted(spool_files(self.directory))

    def prune(self, config: RetentionConfig, now: float | None = None) -> list[Path]:
        """Remove the oldest spool files beyond ``config``'s limits, never one being
        written; the frames in memory (what rounds train on) stay. The paths removed."""
        with self._lock:
            writing = {log.current_path for log in self._logs.values()}
            candidates = [p for p in spool_files(self.directory) if p not in writing]
            old = expired(stat_files(candidates), config, time.time() if now is None else now)
            for f in old:
                with contextlib.suppress(DatasetError):  # unreadable: it held nothing counted
                    self._held -= len(read_spool_file(f.path))
            return remove(old, f"spool {self.directory}")

    def close(self) -> None:
        """Finish every open file."""
        with self._lock:
            for log in self._logs.values():
                log.close()
            self._logs.clear()

    def _finish(self, stream: tuple[str, str]) -> None:
        """Finish a stream's file (which syncs it); its frames are durable then, or
        forgotten if that failed (call with the lock held)."""
        try:
            self._logs.pop(stream).close()
        except OSError as err:
            _log.error("spool: finishing the file of %s/%s failed: %s", *stream, err)
            self._forget_unsynced(stream)
            return
        self._unsynced.pop(stream, None)

    def _forget_unsynced(self, stream: tuple[str, str]) -> None:
        """After a failed write or sync of the stream's file: close it where it stands and
        forget its frames that were not synced, as if the trainer had crashed (call with
        the lock held)."""
        log = self._logs.pop(stream, None)
        if log is not None:
            log.close_unfinished()
        lost = self._unsynced.pop(stream, set())
        if not lost:
            return
        self._seen[stream] -= lost
        self._held -= len(lost)
        kept = [f for f in self._frames if (f.robot, f.boot) != stream or f.seq not in lost]
        self._frames = deque(kept, maxlen=self._frames.maxlen)
        _log.error(
            "spool: %d frames of %s/%s are not on disk (their file failed): not acknowledged, "
            "written again when the edge resends them",
            len(lost),
            *stream,
        )

    def _log_for(self, keyframe: Keyframe) -> RunLog:
        stream = (keyframe.robot, keyframe.boot)
        log = self._logs.get(stream)
        if log is None:
            # A new boot of a robot: its earlier boot is over, finish that file.
            for old in [s for s in self._logs if s[0] == keyframe.robot]:
                self._finish(old)
            log = RunLog(
                self.directory / keyframe.robot,
                keyframe.boot,
                keyframe.rig,
                max_bytes=self._config.max_bytes,
                max_seconds=self._config.max_seconds,
            )
            self._logs[stream] = log
        log.set_rig(keyframe.rig)
        return log

    def _reload(self) -> None:
        """What earlier runs spooled: keys for dedup, the newest frames for rounds."""
        found: list[SpooledFrame] = []
        for path in spool_files(self.directory):
            try:
                found.extend(read_spool_file(path))
            except DatasetError as err:
                _log.error("spool file %s is unreadable, skipped: %s", path, err)
        duplicates = 0
        for spooled in sorted(found, key=lambda s: s.frame.scan.stamp_ns):
            seen = self._seen.setdefault((spooled.robot, spooled.boot), set())
            if spooled.seq in seen:
                duplicates += 1
                continue
            seen.add(spooled.seq)
            self._held += 1
            self._frames.append(spooled)
        if found:
            _log.info(
                "spool %s: %d frames of %d robot boots reloaded (%d duplicates skipped)",
                self.directory,
                self._held,
                len(self._seen),
                duplicates,
            )


def recordings(frames: Sequence[SpooledFrame]) -> list[Recording]:
    """One recording per robot boot and rig, in time order."""
    groups: dict[tuple[str, str, str], list[SpooledFrame]] = {}
    for f in frames:
        groups.setdefault((f.robot, f.boot, f.rig.model_dump_json()), []).append(f)
    out = []
    for (robot, boot, _), group in groups.items():
        group.sort(key=lambda f: f.frame.scan.stamp_ns)
        out.append(
            Recording(
                name=f"{robot}/{boot}",
                frames=[f.frame for f in group],
                rig=group[0].rig,
                source={"robot": robot, "boot": boot},
            )
        )
    return out


def spool_files(directory: Path) -> Iterator[Path]:
    for pattern in ("*/*.mcap", "*/*.mcap.part"):
        yield from Path(directory).glob(pattern)


class _SpoolFileParts:
    """The messages of one spool file by stamp, until a keyframe record claims them."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.scans: dict[int, Scan] = {}
        self.histories: dict[int, ScanHistory] = {}  # by the keyframe's scan stamp
        self.truths: dict[int, GroundTruth] = {}
        self.boxes: dict[tuple[str, int], CameraBoxes] = {}
        self.box_truths: dict[tuple[str, int], BoxTruth] = {}
        self.odometry: dict[int, Odometry] = {}

    def add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Decode a dataset message (PayloadError if it does not decode)."""
        if topic == TOPIC_SCAN_RAW:
            scan = decode_scan_raw(data, self.rig.lidar.frame_id)
            self.scans[scan.stamp_ns] = scan
        elif topic == TOPIC_SCAN_HISTORY:
            self.histories[log_time_ns] = decode_scan_history(data, self.rig.lidar.beams)
        elif topic == TOPIC_TRUTH_PEOPLE:
            truth = decode_people_truth(data)
            self.truths[truth.stamp_ns] = truth
        elif topic == TOPIC_ODOM:
            odometry = decode_odometry(data)
            self.odometry[odometry.stamp_ns] = odometry
        else:
            for camera in (c.name for c in self.rig.cameras):
                if topic == boxes_topic(camera):
                    boxes = decode_boxes(data)
                    self.boxes[(camera, boxes.stamp_ns)] = boxes
                elif topic == box_truth_topic(camera):
                    stamp_ns, box_truth = decode_box_truth(data)
                    self.box_truths[(camera, stamp_ns)] = box_truth

    def frame(self, stamp_ns: int, record: KeyframeRecord) -> Frame | None:
        """The frame a record names, if its scan and boxes (and history) are in the file."""
        scan = self.scans.pop(stamp_ns, None)
        if scan is None:
            return None
        boxes = []
        for camera, box_stamp in record.boxes:
            found = self.boxes.get((camera, box_stamp))
            if found is None:
                return None
            truth = self.box_truths.get((camera, box_stamp))
            boxes.append(found if truth is None else _with_truth(found, truth))
        odometry = None if record.odometry is None else self.odometry.get(record.odometry)
        people, history = self.truths.pop(stamp_ns, None), self.histories.pop(stamp_ns, None)
        if record.history != (0 if history is None else len(history)):
            return None
        try:
            return Frame(scan, tuple(boxes), odometry, people, history)
        except ValueError:  # a history that does not precede its scan: not what was received
            return None


def _with_truth(boxes: CameraBoxes, truth: BoxTruth) -> CameraBoxes:
    return CameraBoxes(boxes.stamp_ns, boxes.camera, boxes.boxes, boxes.scores, truth)


def read_spool_file(path: Path) -> list[SpooledFrame]:
    """The keyframes of one spool file, as received; undecodable messages are skipped, and
    so are the chunks of a damaged file (a bad sector): the rest of its frames still count."""
    try:
        return _read_spool_file(path, skip_damaged=False)
    except DatasetError as err:
        _log.error("spool file %s is damaged (%s): reading its intact records", path, err)
        return _read_spool_file(path, skip_damaged=True)


def _read_spool_file(path: Path, *, skip_damaged: bool) -> list[SpooledFrame]:
    rig = open_dataset(path).rig
    parts = _SpoolFileParts(rig)
    frames: list[SpooledFrame] = []
    skipped = 0
    for message in iter_messages(path, skip_damaged=skip_damaged):
        try:
            if message.topic != TOPIC_EVENTS:
                parts.add(message.topic, message.data, message.log_time_ns)
                continue
            record = _keyframe_record(message.data)
        except (PayloadError, ValueError) as err:
            skipped += 1
            _log.debug("%s: skipping %s message: %s", path, message.topic, err)
            continue
        if record is None:
            continue
        frame = parts.frame(message.log_time_ns, record)
        if frame is None:
            skipped += 1
            continue
        frames.append(SpooledFrame(record.robot, record.boot, record.seq, rig, frame))
    if skipped:
        _log.warning("%s: %d messages or frames could not be read back", path, skipped)
    return frames


def load_frames(path: Path, topics: TopicMapping | None = None) -> list[SpooledFrame]:
    """The frames of a spool file as received, or of any other recording (an edge's run log,
    a simulated sequence, a rosbag2 or ROS 1 bag mapped by ``topics``) as keyframes of robot
    ``producer`` (or ``replay``) and boot the file name, numbered."""
    format_, _ = detect_format(path)
    if format_ == "rangeteach":
        spooled = read_spool_file(path)
        if spooled:
            return spooled
    reader = read_recording(path, topics)
    robot = _as_name(reader.info.info.get("producer", "replay"))
    boot = _as_name(path.name.removesuffix(".part").removesuffix(".mcap").removesuffix(".bag"))
    return [
        SpooledFrame(robot, boot, seq, reader.info.rig, frame) for seq, frame in enumerate(reader)
    ]


def _as_name(text: str) -> str:
    """``text`` as a valid robot or boot name (other characters become ``_``)."""
    return _UNNAMEABLE.sub("_", text)[:64] or "replay"


def _keyframe_record(data: bytes) -> KeyframeRecord | None:
    """The record of a keyframe event; None for other events; ValueError if malformed."""
    event = orjson.loads(data)
    if not isinstance(event, dict) or event.get("v") != EVENT_VERSION:
        raise ValueError("not a rangeteach.Event of a known version")
    if event.get("kind") != KEYFRAME_EVENT:
        return None
    try:
        return KeyframeRecord.model_validate(event.get("payload"))
    except ValidationError as err:
        raise ValueError(f"bad keyframe record: {err}") from err
