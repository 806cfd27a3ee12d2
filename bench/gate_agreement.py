"""Does the gate's verdict agree with what a candidate does on places nobody trained on?

    .venv/bin/python -m bench.gate_agreement

Candidates of several recipes are fine-tuned from the shipped drow-like DROW3 on the same
jrdb-like places (seed 7, as ``bench.round_recipe``), and each is compared with the shipped
model three ways:
- ``interleaved``: the gate before issue 13: every 10th block of 5 keyframes of the places
  it trained on, held out of its training;
- ``newest``: the gate now (``trainer.gate``): the next six places of the same robot, which
  it never saw, on ground truth, and again without it (``proxy``: pseudo-labels inside the
  cameras' views, what a real robot's gate has); its bootstrap resamples places;
- ``held-out``: the demo's held-out places (seed 1000, 40 places, 80 frames), the answer.
Each line prints the AP0.5 difference with its paired-bootstrap interval and the verdict;
a gate agrees when it publishes exactly the candidates that are not worse on held-out.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path

import torch

from common.data.frame import Frame
from common.machine import cpu_features
from common.perception.comparison import FrameDetections
from common.perception.weights import load_weights
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from trainer.dataset import Recording
from trainer.gate import (
    EvidenceSet,
    GateConfig,
    ValFrame,
    compare,
    detect,
    evidence_set,
    judge,
    scored_detections,
)
from trainer.losses import ClsLossKind
from trainer.schedule import TrainSchedule
from trainer.train import TrainConfig, train

SHIPPED = Path("models/drow3-drow-like/model")
TRAIN_SEED = 7
HELD_OUT = (1000, 40, 2.0, 15)  # seed, places, seconds, every: demo/cli.py's defaults
EVERY = 4  # keyframes: every 4th scan
BLOCK, BLOCKS_EVERY = 5, 10  # the interleaved split of the old gate
GATE = GateConfig(max_frames=None, block_s=10.0)  # a block: one 10-s place


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str
    loss: ClsLossKind
    mixup: bool
    lr: float
    lr_final: float
    steps: int
    places: int


RECIPES = (
    Recipe("bce 3e-4 (the demo's)", "bce", True, 3e-4, 1e-5, 85, 8),
    Recipe("bce 1e-4", "bce", True, 1e-4, 1e-5, 85, 8),
    Recipe("huber 1e-3", "huber", True, 1e-3, 1e-3, 85, 8),
    Recipe("bce 1e-3 on 2 places, 4 passes", "bce", False, 1e-3, 1e-3, 100, 2),
)


def place_frames(seed: int, sequence: int, seconds: float, every: int) -> list[Frame]:
    """One place's keyframes, stamped as if the robot came there ``sequence`` hours in (the
    simulator starts every sequence at the same time; the gate's blocks follow time)."""
    offset = sequence * 3600 * 10**9
    return [
        dataclasses.replace(f, scan=dataclasses.replace(f.scan, stamp_ns=f.scan.stamp_ns + offset))
        for f in simulate_frames(jrdb_like(), seed, seconds, sequence=sequence)[::every]
    ]


def interleaved(frames: list[Frame]) -> tuple[list[Frame], list[Frame]]:
    """(train, validation) as the old gate split a window: blocks by keyframe number."""
    held = [(i // BLOCK) % BLOCKS_EVERY == BLOCKS_EVERY - 1 for i in range(len(frames))]
    return [f for f, h in zip(frames, held, strict=True) if not h], [
        f for f, h in zip(frames, held, strict=True) if h
    ]


def as_set(name: str, frames: list[Frame], truth: bool) -> EvidenceSet:
    rig = jrdb_like().rig
    kept = frames if truth else [dataclasses.replace(f, truth=None) for f in frames]
    return evidence_set(name, [ValFrame(("robot", name), f, rig) for f in kept], GATE)


def fine_tune(recipe: Recipe, data: list[Recording], out: Path) -> Path:
    frames = sum(len(r.frames) for r in data)
    passes = max(1, round(recipe.steps * 8 / frames))
    schedule = TrainSchedule.online_finetune().model_copy(
        update={"lr0": recipe.lr, "lr1": recipe.lr_final, "epochs": passes}
    )
    config = TrainConfig(
        arch=load_weights(SHIPPED)[1].arch,
        labels="pseudo",
        loss=recipe.loss,
        mixup=recipe.mixup,
        schedule=schedule,
        init=SHIPPED,
        seed=1,
        max_steps=recipe.steps,
        cutouts_per_scan=16,
        checkpoint_every=10**9,
        out=out,
    )
    return train(config, data, progress=False).model_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench-gate-agreement"))
    parser.add_argument("--new-places", type=int, default=6, help="of the newest segment")
    parser.add_argument("--new-every", type=int, default=12, help="scans per newest keyframe")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {cpu_features().describe()}")
    seed, count, seconds, every = HELD_OUT
    held_out = as_set(
        "held-out",
        [f for i in range(count) for f in place_frames(seed, i, seconds, every)],
        truth=True,
    )
    shipped: dict[str, list[FrameDetections]] = {}
    for n, recipe in enumerate(RECIPES):
        started = time.perf_counter()
        window = [f for i in range(recipe.places) for f in place_frames(TRAIN_SEED, i, 10.0, EVERY)]
        train_frames, interleaved_frames = interleaved(window)
        data = [Recording(name="window", frames=train_frames, rig=jrdb_like().rig)]
        new = [
            f
            for i in range(recipe.places, recipe.places + args.new_places)
            for f in place_frames(TRAIN_SEED, i, 10.0, args.new_every)
        ]
        sets = [
            as_set("interleaved", interleaved_frames, truth=True),
            as_set("newest", new, truth=True),
            as_set("proxy", new, truth=False),
            held_out,
        ]
        out = args.out / f"recipe{n + 1}"
        shutil.rmtree(out, ignore_errors=True)  # a run of other code would not resume
        candidate = fine_tune(recipe, data, out)
        print(f"\n{recipe.name} ({time.perf_counter() - started:.0f} s):")
        for s in sets:
            key = s.name if s is held_out else f"{s.name}-{recipe.places}"
            if key not in shipped:
                shipped[key] = scored_detections(
                    s, detect(SHIPPED, s.frames, device="cpu", precision="fp32")
                )
            ours = scored_detections(s, detect(candidate, s.frames, device="cpu", precision="fp32"))
            c = compare(s, ours, shipped[key], GATE)
            verdict = judge({s.name: (s.source, c)}, GATE)
            print(f"  {'publish' if verdict.passed else 'refuse '}  {verdict.reason}")


if __name__ == "__main__":
    main()
