"""The trainer's tests' shared data: one robot's window of two places; a short jrdb-like
recording on disk and the ``rangeteach`` parser the CLI tests run it through."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from common.data.frame import Frame
from common.sim.export import write_sequence
from common.sim.scenarios import drow_like, jrdb_like
from common.sim.simulation import SequenceSimulator, simulate_frames
from trainer import cli
from trainer.spool import SpooledFrame

PRESET = drow_like()
GAP_S = 1.0  # between the two places' recordings


def shifted(frame: Frame, offset_ns: int) -> Frame:
    return dataclasses.replace(
        frame, scan=dataclasses.replace(frame.scan, stamp_ns=frame.scan.stamp_ns + offset_ns)
    )


def two_places_window() -> list[SpooledFrame]:
    """A robot's window: 45 keyframes of one place, then 15 of the next (the newest)."""
    first = simulate_frames(PRESET, seed=24, seconds=9.0)[::3][:45]
    second = simulate_frames(PRESET, seed=41, seconds=3.0)[::3][:15]
    offset = first[-1].scan.stamp_ns + int(GAP_S * 1e9) - second[0].scan.stamp_ns
    second = [shifted(f, offset) for f in second]
    assert (len(first), len(second)) == (45, 15)
    return [SpooledFrame("r1", "boot1", seq, PRESET.rig, f) for seq, f in enumerate(first + second)]


def jrdb_file(directory: Path, seconds: float = 0.3) -> Path:
    """A jrdb-like recording of ``seconds`` in ``directory``."""
    preset = jrdb_like()
    path = directory / "seq.mcap"
    write_sequence(path, preset, list(SequenceSimulator(preset, 1, 0).run(seconds)), {})
    return path


def trainer_parser() -> argparse.ArgumentParser:
    """The trainer's ``rangeteach`` subcommands."""
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    return parser
