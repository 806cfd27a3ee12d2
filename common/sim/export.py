"""``rangeteach sim export``: simulated sequences in the public datasets' own layouts.

``--format drow`` writes ``OUT/<split>/<name>.{csv,wp,wc,wa,odom2}`` (OUT plays
``DROW-data``) from the ``drow-like`` robot, whose scanner is DROW's (450 beams, 0.5
degrees, 224.5 degrees from first to last beam, 37 cm). ``--format jrdb`` writes
``OUT/<split>_dataset/`` (OUT plays the JRDB root: ROS 1 bags, the prepared lasers and
every json file, ``common.data.jrdb``) from the ``jrdb-like`` robot, its merged scan put
on the release's bearings ``linspace(-pi, pi, 1091)`` (the preset's 1091 beams are
2 pi / 1091 apart, which the prepared layout could not say). Each format's writer lives
beside its reader in ``common.data``; the tests read these files back frame for frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.data.drow import DROW_SPLITS, write_drow_sequence
from common.data.frame import CameraBoxes, Frame
from common.data.jrdb import write_jrdb_sequence
from common.sim.scenarios import Preset, PresetName, drow_like, jrdb_like
from common.sim.simulation import Record, ScanRecord, SequenceSimulator

log = logging.getLogger("rangeteach.sim")

ExportFormat = Literal["drow", "jrdb"]
EXPORT_FORMATS: tuple[ExportFormat, ...] = ("drow", "jrdb")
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


def export_preset(fmt: ExportFormat) -> Preset:
    """The simulated robot a format's data come from."""
    match fmt:
        case "drow":
            return drow_like()
        case "jrdb":
            return jrdb_on_release_bearings(jrdb_like())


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


def export(config: ExportConfig) -> list[Path]:
    """Simulate and write every sequence; the paths a reader opens, one per sequence."""
    _check_split(config)
    preset = export_preset(config.format)
    written = []
    for seq in range(config.first_sequence, config.first_sequence + config.sequences):
        records = list(SequenceSimulator(preset, config.seed, seq).run(config.seconds))
        name = sequence_name(preset.name, config.seed, seq)
        written.append(_write(config, name, records))
        log.info("wrote %s (%s, %d records)", written[-1], config.format, len(records))
    return written


def _check_split(config: ExportConfig) -> None:
    splits = DROW_SPLITS if config.format == "drow" else JRDB_SPLITS
    if config.split not in splits:
        raise ValueError(f"{config.format} splits are {splits}, got {config.split!r}")


def _write(config: ExportConfig, name: str, records: list[Record]) -> Path:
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


def register(subparsers: Any) -> None:
    """Add ``export`` to ``rangeteach sim``'s actions."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "export",
        help="write simulated sequences in the DROW or JRDB layout",
        description=__doc__,
    )
    parser.add_argument("out", type=Path, help="DROW: the DROW-data directory; JRDB: its root")
    parser.add_argument("--format", choices=EXPORT_FORMATS, required=True)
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
    )
    paths = export(config)
    print(json.dumps({"format": config.format, "sequences": [str(p) for p in paths]}, indent=2))
    return 0
