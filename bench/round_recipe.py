"""How much a trainer round's recipe gains on held-out places, offline and in one process.

    .venv/bin/python -m bench.round_recipe --lr 3e-4 --loss bce --mixup --steps 85 --rounds 2

Rounds as `make demo` runs them, without the services: each round fine-tunes the previous
round's model (the first: ``--init``, by default the shipped drow-like DROW3; the demo's
student: ``--init models/student-drow-like/model --cutouts-per-scan 0``, optionally
distilling a ``--teacher``) on pseudo-labels of its own fresh
jrdb-like places (``--seed`` 7, the demo robot's; ``--places`` places of
``--place-seconds`` 10 per round, every ``--every``-th scan kept from the second on, the
first having no camera boxes yet), and every model is scored (AP0.5, SPEC 7) on the demo's
held-out places (seed 1000, 40 places of 2 s, one scan a second; the shipped model: 21.6,
skipped with ``--no-score-shipped``). Each round training on from the last is what a
carried candidate does (trainer/carry.py). One torch thread, as the services run; two
recipes can run side by side on a 2-core machine. The figures in deploy/demo-trainer.yaml
come from here.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from common.machine import cpu_features
from common.perception.cli import detect_frames
from common.perception.detector import load_model
from common.perception.evaluation import ap_report
from common.perception.weights import load_weights
from common.sim.scenarios import Preset, jrdb_like
from common.sim.simulation import simulate_frames
from trainer.dataset import Recording
from trainer.schedule import TrainSchedule
from trainer.train import TrainConfig, train

SHIPPED = Path("models/drow3-drow-like/model")
TRAIN_SEED = 7  # the demo's robot
HELD_OUT = (1000, 40, 2.0, 15)  # seed, places, seconds, every: demo/cli.py's defaults
BATCH = 8


def places(
    first: int, count: int, seconds: float, every: int, seed: int, preset: Preset | None = None
) -> list[Recording]:
    """Places ``first`` .. ``first + count - 1`` of ``preset`` (the demo's jrdb-like)."""
    preset = preset or jrdb_like()
    return [
        Recording(
            name=f"seed{seed}-place{i}",
            frames=simulate_frames(preset, seed, seconds, sequence=i)[1::every],  # 0: no boxes yet
            rig=preset.rig,
        )
        for i in range(first, first + count)
    ]


def held_out_ap05(
    model_dir: Path, preset: Preset | None = None, held_out: tuple[int, int, float, int] = HELD_OUT
) -> float:
    """AP0.5 (SPEC 7) on the held-out places of ``preset`` (the demo's jrdb-like)."""
    seed, count, seconds, every = held_out
    preset = preset or jrdb_like()
    model = load_model(model_dir)
    detections, truths = [], []
    for i in range(count):
        d, t = detect_frames(model, simulate_frames(preset, seed, seconds, sequence=i)[::every])
        detections += d
        truths += t
    return 100.0 * ap_report(detections, truths)["AP0.5"]


def round_config(args: argparse.Namespace, init: Path, frames: int, index: int) -> TrainConfig:
    """The trainer's round recipe: passes sized so that the decay ends at ``--steps``."""
    passes = max(1, round(args.steps * BATCH / frames))
    schedule = TrainSchedule.online_finetune().model_copy(
        update={
            "lr0": args.lr,
            "lr1": args.lr_final,
            "epochs": passes,
            "freeze_batchnorm": args.freeze_batchnorm,
        }
    )
    return TrainConfig(
        arch=load_weights(init)[1].arch,
        labels="pseudo",
        loss=args.loss,
        mixup=args.mixup,
        schedule=schedule,
        init=init,
        seed=args.seed + index + 1,
        max_steps=args.steps,
        cutouts_per_scan=args.cutouts_per_scan or None,
        teacher=args.teacher,
        checkpoint_every=10**9,
        out=args.out / f"round{index + 1}",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--lr-final", type=float, default=1e-5)
    parser.add_argument("--loss", choices=("bce", "huber"), default="bce")
    parser.add_argument("--mixup", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--steps", type=int, default=85, help="updates per round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument(
        "--freeze-batchnorm",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="batch norms keep the initial model's statistics (rounds.freeze_batchnorm)",
    )
    parser.add_argument("--places", type=int, default=10, help="new places per round")
    parser.add_argument("--place-seconds", type=float, default=10.0, help="sensor time of each")
    parser.add_argument("--seed", type=int, default=TRAIN_SEED, help="places and sampling")
    parser.add_argument("--every", type=int, default=4, help="keep every n-th scan")
    parser.add_argument("--score-shipped", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--init", type=Path, default=SHIPPED, help="the model of round 0")
    parser.add_argument(
        "--cutouts-per-scan", type=int, default=16, help="beams in the loss per scan; 0: all"
    )
    parser.add_argument("--teacher", type=Path, help="distil this model in every round")
    parser.add_argument("--out", type=Path, default=Path("out/bench-round-recipe"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {cpu_features().describe()}")
    model = args.init
    if args.score_shipped:
        print(f"{model}: held-out AP0.5 {held_out_ap05(model):.1f}")
    for index in range(args.rounds):
        data = places(index * args.places, args.places, args.place_seconds, args.every, args.seed)
        frames = sum(len(r.frames) for r in data)
        started = time.perf_counter()
        result = train(round_config(args, model, frames, index), data, progress=False)
        seconds = time.perf_counter() - started
        model = result.model_dir
        print(
            f"round {index + 1}: {len(result.history)} updates on {frames} keyframes in "
            f"{seconds:.0f} s; held-out AP0.5 {held_out_ap05(model):.1f}"
        )


if __name__ == "__main__":
    main()
