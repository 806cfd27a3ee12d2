"""Every recording rangeteach reads, behind one frame reader.

=============  ======================================================  =====================
format         what the path is                                         read by
=============  ======================================================  =====================
``rangeteach`` an MCAP file with ``/scan/raw`` (a dataset, an edge run   ``common.data.dataset``
               log, a trainer spool segment; ``.mcap.part`` salvaged)
``rosbag2``    a folder with ``metadata.yaml`` (MCAP or sqlite3), or    ``common.data.ros.bag``
               a bare ``.mcap`` (CDR channels) or ``.db3`` file, or a
               folder holding one of those without ``metadata.yaml``
``ros1``       a ROS 1 ``.bag`` file                                    ``common.data.ros.bag``
``drow``       a DROW v2 sequence's ``.csv`` (with its ``.wp/.wc/.wa``)  ``common.data.drow``
``jrdb``       a JRDB sequence: ``<split>_dataset/rosbags/<seq>.bag`` or  ``common.data.jrdb``
               ``<split>_dataset/lasers/<seq>/`` (labels and detections
               read from the dataset's own folders)
=============  ======================================================  =====================

The format comes from the path and the file's first bytes, never from a flag.
``open_recording`` gives the rig before any frame; ``read_recording`` the frames in time
order, paired by ``common.data.sync`` (causal by default, ``causal=False`` offline), with
undecodable messages skipped and counted in ``skipped``. A ``TopicMapping`` says which
topics of a ROS recording are what; rangeteach's own files need none.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Self

from common.data.dataset import TOPIC_SCAN_RAW, FrameReader, open_dataset
from common.data.drow import DrowReader, open_drow, read_drow
from common.data.frame import Frame
from common.data.jrdb import JrdbReader, open_jrdb, read_jrdb
from common.data.mcaplog import MAGIC, DatasetError, McapLog
from common.data.ros.bag import BagFrames, BagInfo, open_bag
from common.data.ros.topics import TopicMapping
from common.data.sensors import Rig

RecordingFormat = Literal["rangeteach", "rosbag2", "ros1", "drow", "jrdb"]

SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0"
CDR_ENCODING = "cdr"
_ROSBAG2_SUFFIXES = (".mcap", ".db3")
DROW_SUFFIX = ".csv"


@dataclass(frozen=True)
class RecordingInfo:
    """What one recording holds, whatever its format."""

    path: Path
    format: RecordingFormat
    rig: Rig
    info: Mapping[str, str]  # provenance: a dataset's pairs, or a bag's format and storage
    salvaged: bool = False  # a rangeteach file cut short: only its complete chunks are read
    uncalibrated: Mapping[str, str] = field(default_factory=dict)  # camera -> why no boxes
    bag: BagInfo | None = None  # a ROS recording's own description


def detect_format(path: str | os.PathLike[str]) -> tuple[RecordingFormat, Path]:
    """The format of ``path`` and the path its reader opens; DatasetError naming it if none."""
    path = Path(path)
    if _is_jrdb_sequence(path):
        return "jrdb", path
    if path.suffix == DROW_SUFFIX:
        return "drow", path
    if path.is_dir():
        return "rosbag2", _bag_in_folder(path)
    try:
        with open(path, "rb") as f:
            head = f.read(len(SQLITE_MAGIC))
    except OSError as err:
        raise DatasetError(f"{path}: cannot read: {err.strerror or err}") from err
    if head.startswith(MAGIC):
        return _mcap_format(path), path
    if head.startswith(SQLITE_MAGIC):
        return "rosbag2", _with_suffix(path, ".db3", "a rosbag2 sqlite3 file")
    if head.startswith(ROS1_MAGIC):
        return "ros1", _with_suffix(path, ".bag", "a ROS 1 bag")
    raise DatasetError(
        f"{path} is no recording rangeteach reads: neither rangeteach's MCAP, a rosbag2 "
        "(folder, .mcap, .db3) nor a ROS 1 .bag"
    )


def _is_jrdb_sequence(path: Path) -> bool:
    """A bag or a prepared lasers folder inside a JRDB ``<split>_dataset`` layout."""
    in_layout = (
        path.parent.name in ("rosbags", "lasers")
        and (path.parent.parent / "labels" / "labels_3d").is_dir()
    )
    return in_layout and (path.suffix == ".bag" or path.is_dir())


def _bag_in_folder(path: Path) -> Path:
    if (path / "metadata.yaml").is_file():
        return path
    storage = sorted(p for p in path.iterdir() if p.suffix in _ROSBAG2_SUFFIXES)
    if len(storage) == 1:
        return storage[0]  # a rosbag2 folder that lost its metadata.yaml
    raise DatasetError(
        f"{path} is a folder without metadata.yaml and with {len(storage)} .mcap/.db3 files: "
        "give one of them"
    )


def _with_suffix(path: Path, suffix: str, what: str) -> Path:
    if path.suffix != suffix:
        # rosbags picks its storage reader by the name: tell the user, do not guess.
        raise DatasetError(f"{path} is {what}: name it *{suffix} to read it")
    return path


def _mcap_format(path: Path) -> RecordingFormat:
    with McapLog(path) as log:
        channels = log.channels()
    if any(c.topic == TOPIC_SCAN_RAW for c in channels):
        return "rangeteach"
    if any(c.message_encoding == CDR_ENCODING for c in channels):
        _with_suffix(path, ".mcap", "a rosbag2 MCAP file")
        return "rosbag2"
    raise DatasetError(
        f"{path} is an MCAP file with neither rangeteach's {TOPIC_SCAN_RAW} nor ROS 2 CDR "
        "channels: not a recording rangeteach reads"
    )


def open_recording(
    path: str | os.PathLike[str], topics: TopicMapping | None = None
) -> RecordingInfo:
    """The rig and provenance of a recording (``topics`` apply to ROS recordings only)."""
    path = Path(path)
    format_, target = detect_format(path)
    if format_ == "rangeteach":
        dataset = open_dataset(target)
        return RecordingInfo(path, format_, dataset.rig, dataset.info, dataset.salvaged)
    if format_ in ("drow", "jrdb"):
        public = open_drow(target) if format_ == "drow" else open_jrdb(target)
        return RecordingInfo(path, format_, public.rig, public.info)
    bag = open_bag(target, topics)
    storage = "ros1" if bag.format == "ros1" else _storage_of(target)
    return RecordingInfo(
        path,
        format_,
        bag.rig,
        {"format": format_, "storage": storage},
        uncalibrated=bag.uncalibrated,
        bag=bag,
    )


def _storage_of(target: Path) -> str:
    if target.is_dir():
        files = {p.suffix for p in target.iterdir()}
        return "sqlite3" if ".db3" in files else "mcap"
    return "sqlite3" if target.suffix == ".db3" else "mcap"


class RecordingReader(Iterator[Frame]):
    """Frames of one recording in time order; ``info`` before the first, ``skipped`` after."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        topics: TopicMapping | None = None,
        *,
        tolerance_s: float = 0.05,
        causal: bool = True,
    ) -> None:
        self.info = open_recording(path, topics)
        self._reader: FrameReader | BagFrames | DrowReader | JrdbReader
        if self.info.format == "drow":
            self._reader = read_drow(path)
        elif self.info.format == "jrdb":
            self._reader = read_jrdb(path)
        elif self.info.bag is None:
            self._reader = FrameReader(path, tolerance_s=tolerance_s, causal=causal)
        else:
            self._reader = BagFrames(
                self.info.bag.path, tolerance_s=tolerance_s, causal=causal, info=self.info.bag
            )

    @property
    def skipped(self) -> Counter[str]:
        """Messages skipped so far, per topic."""
        return self._reader.skipped

    def __iter__(self) -> Self:
        return self

    def __next__(self) -> Frame:
        return next(self._reader)

    def close(self) -> None:
        self._reader.close()


def read_recording(
    path: str | os.PathLike[str],
    topics: TopicMapping | None = None,
    *,
    tolerance_s: float = 0.05,
    causal: bool = True,
) -> RecordingReader:
    """Frames of any recording in time order (see ``RecordingReader``)."""
    return RecordingReader(path, topics, tolerance_s=tolerance_s, causal=causal)
