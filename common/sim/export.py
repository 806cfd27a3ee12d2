"""``rangeteach sim export``: simulated sequences in the public datasets' own layouts.

``--format drow`` writes ``OUT/<split>/<name>.{csv,wp,wc,wa,odom2}`` (OUT plays
``DROW-data``) from the ``drow-like`` robot, whose scanner is DROW's (450 beams, 0.5
degrees, 224.5 degrees from first to last beam, 37 cm). ``--format jrdb`` writes
``OUT/<split>_dataset/`` (OUT plays the JRDB root: ROS 1 bags, the prepared lasers and
every json file, ``common.data.jrdb``) from the ``jrdb-like`` robot, its merged scan put
on the release's bearings ``linspace(-pi, pi, 1091)`` (the preset's 1091 beams are
2 pi / 1091 apart, which the prepared layout could not say). ``--format rosbag2
[--preset P]`` writes ``OUT/<name>/`` as ``rangeteach convert`` does (a rosbag2 MCAP folder
of standard ROS 2 messages, ``common.data.ros.export``; its ``calibration.yaml`` beside).
Each format's writer lives beside its reader in ``common.data``; the tests read these
files back frame for frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.data.dataset import DatasetWriter
from common.data.drow import DROW_SPLITS, write_drow_sequence
from common.data.frame import CameraBoxes, Frame
from common.data.jrdb import write_jrdb_sequence
from common.data.ros.export import export_bag
from common.sim.scenarios import PRESET_NAMES, Preset, PresetName, drow_like, jrdb_like, preset
from common.sim.simulation import Record, ScanRecord, SequenceSimulator, record_stamp

log = logging.getLogger("rangeteach.sim")

ExportFormat = Literal["drow", "jrdb", "rosbag2"]
EXPORT_FORMATS: tuple[ExportFormat, ...] = ("drow", "jrdb", "rosbag2")
JRDB_SPLITS = ("train", "test")


class ExportConfig(BaseModel):
    """What ``rangeteach sim export`` writes."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format: ExportFormat
    out: Path
    sequences: int = Field(default=2, ge=1, le=10_000)
    seconds: float = Field(default=30.0, gt=0.0)
    seed: int = 7
    first_sequence: int = Field(default=0, ge=0)
    split: str = "train"
    annotate_every: int = Field(
        default=1, ge=1, description="DROW: annotate every k-th scan (DROW itself: about 4)"
    )
    preset: PresetName = Field(default="jrdb-like", description="rosbag2: the robot")


def export_preset(fmt: ExportFormat, rosbag_preset: PresetName = "jrdb-like") -> Preset:
    """The simulated robot a format's data come from (a rosbag2 is of any preset)."""
    match fmt:
        case "drow":
            return drow_like()
        case "jrdb":
            return jrdb_on_release_bearings(jrdb_like())
        case "rosbag2":
            return preset(rosbag_preset)


def jrdb_on_release_bearings(preset: Preset) -> Preset:
    """The preset with its merged scan on ``linspace(-pi, pi, beams)``, as JRDB's release
    reads every scan (the first and last beam both look straight back)."""
    dumped = preset.model_dump()
    beams = preset.rig.lidar.beams
    increment = 2.0 * math.pi / (beams - 1)
    dumped["rig"]["lidar"].update(angle_min=-math.pi, angle_increment=increment)
    for scanner in dumped["scanners"]:
        scanner["angle_increment"] = increment
    return Preset.model_validate(dumped)


def sequence_name(preset: PresetName | str, seed: int, sequence: int) -> str:
    return f"{preset}-seed{seed}-seq{sequence:03d}"


def split_directory(config: ExportConfig) -> Path:
    """Where a format's split goes under OUT."""
    match config.format:
        case "drow":
            return config.out / config.split
        case "jrdb":
            return config.out / f"{config.split}_dataset"
        case "rosbag2":
            return config.out


def export(config: ExportConfig) -> list[Path]:
    """Simulate and write every sequence; the paths a reader opens, one per sequence."""
    _check_split(config)
    robot = export_preset(config.format, config.preset)
    written = []
    for seq in range(config.first_sequence, config.first_sequence + config.sequences):
        records = list(SequenceSimulator(robot, config.seed, seq).run(config.seconds))
        name = sequence_name(robot.name, config.seed, seq)
        written.append(_write(config, robot, name, records))
        log.info("wrote %s (%s, %d records)", written[-1], config.format, len(records))
    return written


def _check_split(config: ExportConfig) -> None:
    if config.format == "rosbag2":
        return  # a bag has no splits
    splits = DROW_SPLITS if config.format == "drow" else JRDB_SPLITS
    if config.split not in splits:
        raise ValueError(f"{config.format} splits are {splits}, got {config.split!r}")


def _write(config: ExportConfig, robot: Preset, name: str, records: list[Record]) -> Path:
    scans = [r for r in records if isinstance(r, ScanRecord)]
    directory = split_directory(config)
    match config.format:
        case "drow":
            frames = [Frame(scan=r.scan, odometry=r.odometry, truth=r.truth) for r in scans]
            return write_drow_sequence(
                directory, name, frames, annotate_every=config.annotate_every
            )
        case "jrdb":
            images = [r for r in records if isinstance(r, CameraBoxes)]
            files = write_jrdb_sequence(
                directory, name, [r.scan for r in scans], [r.truth for r in scans], images
            )
            return files.bag
        case "rosbag2":
            # Through rangeteach's own file, as `rangeteach convert` makes a bag of any log.
            directory.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=directory) as scratch:
                own = Path(scratch) / f"{name}.mcap"
                write_sequence(own, robot, records, {"preset": robot.name})
                bag = directory / name
                if bag.exists():
                    shutil.rmtree(bag)  # simulated data is reproducible from its seed
                export_bag([own], bag)
            return bag


def write_sequence(path: Path, preset: Preset, records: list[Record], info: dict[str, str]) -> None:
    """Records as rangeteach's own dataset file (what ``rangeteach sim`` writes)."""
    # Simulated data is reproducible from its seed: rerunning replaces it.
    with DatasetWriter(path, preset.rig, info, overwrite=True) as writer:
        for record in sorted(records, key=record_stamp):
            if isinstance(record, ScanRecord):
                writer.write_scan(record.scan)
                writer.write_odometry(record.odometry)
                writer.write_truth(record.truth)
            else:
                writer.write_boxes(record)


def register(subparsers: Any) -> None:
    """Add ``export`` to ``rangeteach sim``'s actions."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "export",
        help="write simulated sequences in the DROW or JRDB layout",
        description=__doc__,
    )
    parser.add_argument("out", type=Path, help="DROW: the DROW-data directory; JRDB: its root")
    parser.add_argument("--format", choices=EXPORT_FORMATS, required=True)
    parser.add_argument("--preset", choices=PRESET_NAMES, default="jrdb-like", help="rosbag2")
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--first-sequence", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--split", default="train", help="drow: train/val/test; jrdb: train/test")
    parser.add_argument(
        "--annotate-every", type=int, default=1, help="drow: annotate every k-th scan"
    )
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    config = ExportConfig(
        format=args.format,
        out=args.out,
        sequences=args.sequences,
        first_sequence=args.first_sequence,
        seconds=args.seconds,
        seed=args.seed,
        split=args.split,
        annotate_every=args.annotate_every,
        preset=args.preset,
    )
    paths = export(config)
    print(json.dumps({"format": config.format, "sequences": [str(p) for p in paths]}, indent=2))
    return 0
