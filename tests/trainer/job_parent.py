"""A trainer that starts a round's torchrun job and waits for it, run by
tests/trainer/test_round_job.py, which kills it outright (SIGKILL) once the job has made
its first update: prints ``started`` then."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.perception.models import ArchConfig
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from trainer.round_job import train_in_job
from trainer.spool import SpooledFrame
from trainer.train import TrainConfig


def report_start(step: int, steps: int) -> None:
    if step == 1:
        print("started", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("directory", type=Path)
    args = parser.parse_args()
    preset = drow_like()
    frames = [
        SpooledFrame("r1", "b1", seq, preset.rig, f)
        for seq, f in enumerate(simulate_frames(preset, seed=1, seconds=1.0))
    ]
    config = TrainConfig(
        arch=ArchConfig.of("drow3", dropout=0.0),
        labels="pseudo",
        cutouts_per_scan=16,
        max_steps=100_000,  # it never ends by itself
        out=args.directory,
    )
    train_in_job(config, frames, processes=2, threads=1, on_progress=report_start)
    sys.exit("the job ended by itself")


if __name__ == "__main__":
    main()
