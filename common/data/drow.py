"""The DROW v2 dataset (Beyer et al. 2018) on disk: reading its sequences, writing them.

Layout (``DROW-data/{train,val,test}/``, one sequence per ``<seq>.csv``):

- ``<seq>.csv``: one scan per line, ``seq_number,time_s,r_0,...,r_449`` (metres);
- ``<seq>.wp``, ``<seq>.wc``, ``<seq>.wa``: one line per annotated scan (about every 4th),
  ``seq_number,<JSON list of [r, phi]>``: persons, wheelchairs, walking aids;
- ``<seq>.odom2`` (optional): ``seq,time_s,v,w,x,y,theta``.

The DROW frame is x forward, y right: the release feeds the csv's beams in order at
``linspace(-fov/2, fov/2, 450)`` (fov = 449 x 0.5 degrees), clockwise seen from above,
and annotations share those bearings. Frames here are REP-103 (counter-clockwise), so a
scan's ranges are the csv's reversed, on the same ascending bearings
``linspace(-fov/2, fov/2, 450)``, and an annotation ``[r, phi]`` lies at
``(r cos phi, -r sin phi)``. A model with ``beam_order: cw`` (the release's) reverses
them back: it sees the csv's order, as the release trained it.

Persons, wheelchairs and walking aids all count as people (the paper does). DROW has no
identities: a frame's ids are 0..P-1, persons first. Scans without annotations are frames
without truth (``frames="annotated"`` keeps only the others). A scan line that does not
parse is skipped and counted; an annotation line that does not parse, or holds a
non-finite number, is dropped and counted, leaving its scan unannotated (dropping one
person would teach that person's points as background). A missing annotation file is a
``DrowError``: silently reading persons only would do the same to wheelchairs.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
from collections.abc import Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import orjson

from common.data.frame import Frame, GroundTruth, Odometry, Scan, count_points_near
from common.data.mcaplog import DatasetError
from common.data.sensors import LidarSpec, Rig, scan_points_3d
from common.data.stream import FrameStream
from common.data.textfields import ns_to_seconds, seconds_to_ns

_log = logging.getLogger(__name__)

DROW_SPLITS = ("train", "val", "test")
BEAMS = 450
ANGLE_INCREMENT = math.radians(0.5)
FOV = (BEAMS - 1) * ANGLE_INCREMENT  # 224.5 degrees between the first and last beam
# SICK S300: ranges to 30 m; a zero is no return. The release pads no-returns with 29.99.
RANGE_MIN = 0.05
RANGE_MAX = 30.0
MOUNTING_HEIGHT = 0.37
RATE_HZ = 15.0  # the S300's scan rate as DROW recorded it (about 13-15 Hz)
FRAME_ID = "laser"
# People classes: persons, wheelchairs, walking aids (file suffix, in id order).
ANNOTATION_SUFFIXES = (".wp", ".wc", ".wa")
ODOMETRY_SUFFIX = ".odom2"
CSV_SUFFIX = ".csv"

FrameSelection = Literal["all", "annotated"]


class DrowError(DatasetError):
    """A DROW file that cannot be used; names the file and, where it applies, the line."""

    def __init__(self, path: Path, reason: str, line: int | None = None) -> None:
        where = str(path) if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {reason}")
        self.path = path
        self.line = line


def drow_lidar() -> LidarSpec:
    """The S300 as DROW presents it, beams in REP-103 order (see the module doc)."""
    return LidarSpec(
        frame_id=FRAME_ID,
        beams=BEAMS,
        angle_min=-FOV / 2.0,
        angle_increment=ANGLE_INCREMENT,
        range_min=RANGE_MIN,
        range_max=RANGE_MAX,
        mounting_height=MOUNTING_HEIGHT,
        rate_hz=RATE_HZ,
    )


def drow_rig() -> Rig:
    """DROW's robot: the S300 and no camera (DROW is the ground-truth domain)."""
    return Rig(lidar=drow_lidar())


def drow_sequences(root: str | os.PathLike[str], split: str) -> list[Path]:
    """The csv files of a split, sorted; ``root`` is ``DROW-data`` (or the split itself)."""
    if split not in DROW_SPLITS:
        raise ValueError(f"DROW splits are {DROW_SPLITS}, got {split!r}")
    base = Path(root)
    directory = base if base.name == split else base / split
    files = sorted(directory.glob(f"*{CSV_SUFFIX}"))
    if not files:
        raise DatasetError(f"{directory}: no DROW sequence (*{CSV_SUFFIX}) here")
    return files


# ---------------------------------------------------------------- parsing


@dataclass(frozen=True)
class ScanLine:
    seq: int
    stamp_ns: int
    ranges: np.ndarray  # (450,) float32, csv (DROW, clockwise) order


def parse_scan_line(text: str) -> ScanLine:
    """One csv line -> ScanLine; ValueError saying what is wrong."""
    fields = text.split(",")
    if len(fields) != 2 + BEAMS:
        raise ValueError(f"{len(fields)} fields, expected {2 + BEAMS} (seq, time, 450 ranges)")
    ranges = np.array(fields[2:], dtype=np.float32)  # (450,)
    return ScanLine(int(fields[0]), seconds_to_ns(fields[1]), ranges)


def parse_annotation_line(text: str) -> tuple[int, np.ndarray]:
    """``seq,[[r, phi], ...]`` -> (seq, polar (P, 2) float64); ValueError if malformed."""
    head, sep, tail = text.partition(",")
    if not sep:
        raise ValueError("no comma between the scan number and the annotations")
    value = orjson.loads(tail)
    if not isinstance(value, list):
        raise ValueError("annotations are not a JSON list")
    polar = np.array(value, dtype=np.float64).reshape(-1, 2) if value else np.zeros((0, 2))
    if len(value) and polar.shape != (len(value), 2):
        raise ValueError(f"annotations are not [r, phi] pairs: {tail.strip()[:60]}")
    if not np.isfinite(polar).all():
        raise ValueError("an annotation is not finite")
    return int(head), polar


def parse_odometry_line(text: str) -> Odometry:
    """``seq,time,v,w,x,y,theta`` -> Odometry; ValueError if malformed or not finite."""
    fields = text.split(",")
    if len(fields) != 7:
        raise ValueError(f"{len(fields)} fields, expected 7 (seq, time, v, w, x, y, theta)")
    v, w, x, y, theta = (float(f) for f in fields[2:])
    if not all(math.isfinite(a) for a in (v, w, x, y, theta)):
        raise ValueError("odometry is not finite")
    return Odometry(stamp_ns=seconds_to_ns(fields[1]), x=x, y=y, yaw=theta, vx=v, wz=w)


def polar_to_xy(polar: np.ndarray) -> np.ndarray:
    """DROW-frame [r, phi] (P, 2) -> REP-103 positions (P, 2) float32 (y mirrored)."""
    r, phi = polar[:, 0], polar[:, 1]
    return np.stack([r * np.cos(phi), -r * np.sin(phi)], axis=1).astype(np.float32)


def xy_to_polar(xy: np.ndarray) -> np.ndarray:
    """REP-103 positions (P, 2) -> DROW-frame [r, phi] (P, 2) float64."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([np.hypot(xy[:, 0], xy[:, 1]), -np.arctan2(xy[:, 1], xy[:, 0])], axis=1)


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """Non-empty lines with their 1-based numbers; DrowError if unreadable."""
    try:
        with path.open(encoding="utf-8") as f:
            for number, line in enumerate(f, start=1):
                if line.strip():
                    yield number, line
    except (OSError, UnicodeDecodeError) as err:
        raise DrowError(path, f"cannot read: {err}") from err


# ---------------------------------------------------------------- reading


@dataclass(frozen=True)
class DrowInfo:
    """What a DROW sequence is, as ``common.data.dataset.DatasetInfo`` says of a file."""

    path: Path  # the csv
    rig: Rig
    info: Mapping[str, str]  # dataset, split, sequence

    @property
    def name(self) -> str:
        return self.path.stem


def open_drow(path: str | os.PathLike[str]) -> DrowInfo:
    """A sequence's rig and provenance; DrowError if its csv or an annotation file is missing."""
    csv = Path(path)
    if csv.suffix != CSV_SUFFIX:
        raise DrowError(csv, f"not a DROW sequence (expected a {CSV_SUFFIX} file)")
    for file in (csv, *annotation_files(csv)):
        if not file.is_file():
            raise DrowError(file, "missing (a DROW sequence has .csv, .wp, .wc and .wa files)")
    info = {"dataset": "drow", "split": csv.parent.name, "sequence": csv.stem}
    return DrowInfo(csv, drow_rig(), info)


def annotation_files(csv: Path) -> tuple[Path, ...]:
    return tuple(csv.with_suffix(s) for s in ANNOTATION_SUFFIXES)


class DrowReader(FrameStream):
    """Frames of one DROW sequence in file order; drops are counted in ``skipped``.

    ``skipped`` keys: ``scan lines``, ``annotation lines``, ``odometry lines``,
    ``incomplete annotations`` (a scan annotated in some class files only) and
    ``unmatched annotations`` (a scan number the csv does not have).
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
        self.info = open_drow(path)
        super().__init__(self._stream(frames, limit))

    def _stream(self, selection: FrameSelection, limit: int | None) -> Generator[Frame, None, None]:
        people = self._annotations()
        odometry = self._odometry()
        odometry_stamps = [o.stamp_ns for o in odometry]
        seen: set[int] = set()
        emitted = 0
        for number, line in _lines(self.info.path):
            try:
                parsed = parse_scan_line(line)
            except ValueError as err:
                self._skip("scan lines", f"line {number}: {err}")
                continue
            seen.add(parsed.seq)
            polar = people.get(parsed.seq)
            if polar is None and selection == "annotated":
                continue
            yield self._frame(parsed, polar, _latest(odometry, odometry_stamps, parsed.stamp_ns))
            emitted += 1
            if limit is not None and emitted >= limit:
                return
        unmatched = len(set(people) - seen)
        if unmatched:
            self._skip(
                "unmatched annotations", f"{unmatched} scan numbers not in the csv", unmatched
            )
        if self.skipped:
            _log.warning("%s: dropped %s", self.info.path, dict(self.skipped))

    def _frame(self, line: ScanLine, polar: np.ndarray | None, odometry: Odometry | None) -> Frame:
        lidar = self.info.rig.lidar
        scan = Scan(
            stamp_ns=line.stamp_ns,
            frame_id=lidar.frame_id,
            angle_min=lidar.angle_min,
            angle_increment=lidar.angle_increment,
            range_min=lidar.range_min,
            range_max=lidar.range_max,
            ranges=np.ascontiguousarray(line.ranges[::-1]),  # (450,) REP-103 order
        )
        truth = None if polar is None else person_truth(scan, polar_to_xy(polar))
        return Frame(scan=scan, odometry=odometry, truth=truth)

    def _annotations(self) -> dict[int, np.ndarray]:
        """Scan number -> people [r, phi] (P, 2) of every scan annotated in all three files."""
        per_class = [self._annotation_file(f) for f in annotation_files(self.info.path)]
        complete = set.intersection(*(set(c) for c in per_class))
        incomplete = set.union(*(set(c) for c in per_class)) - complete
        if incomplete:
            self._skip("incomplete annotations", f"{len(incomplete)} scans", len(incomplete))
        return {seq: np.concatenate([c[seq] for c in per_class]) for seq in sorted(complete)}

    def _annotation_file(self, path: Path) -> dict[int, np.ndarray]:
        found: dict[int, np.ndarray] = {}
        broken: set[int] = set()
        for number, line in _lines(path):
            try:
                seq, polar = parse_annotation_line(line)
            except (ValueError, TypeError) as err:  # orjson's errors are ValueErrors
                self._skip("annotation lines", f"{path.name} line {number}: {err}")
                broken.add(_leading_int(line))
                continue
            found[seq] = polar
        # A scan whose annotation line is broken stays unannotated in every class.
        return {seq: polar for seq, polar in found.items() if seq not in broken}

    def _odometry(self) -> list[Odometry]:
        path = self.info.path.with_suffix(ODOMETRY_SUFFIX)
        if not path.is_file():
            return []
        found = []
        for number, line in _lines(path):
            try:
                found.append(parse_odometry_line(line))
            except ValueError as err:
                self._skip("odometry lines", f"{path.name} line {number}: {err}")
        return sorted(found, key=lambda o: o.stamp_ns)

    def _skip(self, what: str, detail: str, count: int = 1) -> None:
        if not self.skipped[what]:
            _log.warning("%s: dropping %s: %s", self.info.path, what, detail)
        self.skipped[what] += count


def _leading_int(line: str) -> int:
    """The scan number of a line that may be broken after it; -1 when there is none."""
    head = line.partition(",")[0].strip()
    return int(head) if head.lstrip("-").isdigit() else -1


def _latest(odometry: Sequence[Odometry], stamps: Sequence[int], stamp_ns: int) -> Odometry | None:
    """The newest odometry at or before the stamp (as a live robot would have it)."""
    i = bisect.bisect_right(stamps, stamp_ns)
    return odometry[i - 1] if i else None


def person_truth(scan: Scan, xy: np.ndarray, ids: np.ndarray | None = None) -> GroundTruth:
    """GroundTruth of people at xy (P, 2) in the scan's frame, num_points on its usable beams."""
    valid = scan.valid()
    points = scan_points_3d(scan.ranges[valid], scan.angles()[valid])[:, :2]  # (N, 2)
    return GroundTruth(
        stamp_ns=scan.stamp_ns,
        ids=np.arange(len(xy), dtype=np.int64) if ids is None else ids.astype(np.int64),
        xy=np.ascontiguousarray(xy, dtype=np.float32),
        num_points=count_points_near(np.asarray(xy, dtype=np.float64), points),
    )


def read_drow(
    path: str | os.PathLike[str], *, frames: FrameSelection = "all", limit: int | None = None
) -> DrowReader:
    """Frames of a DROW sequence (see DrowReader); ``limit``: at most that many frames."""
    return DrowReader(path, frames=frames, limit=limit)


# ---------------------------------------------------------------- writing


def write_drow_sequence(
    directory: str | os.PathLike[str],
    name: str,
    frames: Iterable[Frame],
    *,
    annotate_every: int = 1,
) -> Path:
    """Write frames as ``directory/name.{csv,wp,wc,wa,odom2}``; returns the csv's path.

    Every ``annotate_every``-th scan gets its truth as persons (the simulator has no
    wheelchairs to tell apart: .wc and .wa list nobody). Scans must be DROW's: 450 beams
    on ``drow_lidar()``'s bearings.
    """
    if annotate_every < 1:
        raise ValueError(f"annotate_every must be >= 1, got {annotate_every}")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / f"{name}{CSV_SUFFIX}"
    scans, persons, odometry = [], [], []
    for seq, frame in enumerate(frames):
        _check_drow_scan(frame.scan)
        ranges = frame.scan.ranges[::-1]  # (450,) back to the csv's clockwise order
        scans.append(f"{seq},{ns_to_seconds(frame.scan.stamp_ns)},{_ranges_text(ranges)}\n")
        if frame.truth is not None and seq % annotate_every == 0:
            polar = xy_to_polar(frame.truth.xy)  # (P, 2)
            persons.append(f"{seq},{orjson.dumps(polar.tolist()).decode()}\n")
        if frame.odometry is not None:
            odometry.append(_odometry_text(seq, frame.odometry))
    annotated = [line.partition(",")[0] for line in persons]
    csv_path.write_text("".join(scans))
    csv_path.with_suffix(".wp").write_text("".join(persons))
    for suffix in (".wc", ".wa"):
        csv_path.with_suffix(suffix).write_text("".join(f"{seq},[]\n" for seq in annotated))
    if odometry:
        csv_path.with_suffix(ODOMETRY_SUFFIX).write_text("".join(odometry))
    return csv_path


def _check_drow_scan(scan: Scan) -> None:
    lidar = drow_lidar()
    if len(scan.ranges) != lidar.beams or not (
        math.isclose(scan.angle_min, lidar.angle_min, abs_tol=1e-9)
        and math.isclose(scan.angle_increment, lidar.angle_increment, abs_tol=1e-12)
    ):
        raise ValueError(
            f"DROW scans are {lidar.beams} beams from {lidar.angle_min:.6f} rad at "
            f"{lidar.angle_increment:.6f} rad; got {len(scan.ranges)} from "
            f"{scan.angle_min:.6f} at {scan.angle_increment:.6f} (use the drow-like preset)"
        )


def _ranges_text(ranges: np.ndarray) -> str:
    # Nine significant digits give every float32 back exactly.
    return ",".join(f"{r:.9g}" for r in np.asarray(ranges, dtype=np.float64).tolist())


def _odometry_text(seq: int, o: Odometry) -> str:
    values = ",".join(repr(float(v)) for v in (o.vx, o.wz, o.x, o.y, o.yaw))
    return f"{seq},{ns_to_seconds(o.stamp_ns)},{values}\n"
