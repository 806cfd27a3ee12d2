"""What track-propagated pseudo-labels change: label count, TPR/TNR and AP0.5 after a round.

    .venv/bin/python -m bench.propagation --preset budget-robot [--preset jrdb-like] [--quick]

For each preset: ``--places`` fresh places (seed 7, ``--place-seconds`` each) thinned to
keyframes at about ``--keyframe-hz`` (the edge's 2 Hz; the first scan, which has no camera
boxes yet, dropped), their pseudo-labels rated against the simulator's truth (paper
Table I's TPR/TNR over the points trained on, ``rangeteach pseudo-labels stats``) without
and with propagation (``trainer.propagation``), then the shipped drow-like DROW3 fine-tuned
on them once each way with the trainer's round recipe (``bench.round_recipe``: BCE +
mixup, lr 3e-4 decaying to 1e-5, ``--steps`` updates, 16 cutouts per scan, one torch
thread) for each of ``--seeds`` training seeds, and every model scored (AP0.5, SPEC 7) on
the preset's held-out places (round_recipe's: seed 1000, 40 places of 2 s, one scan in 15).
Both presets with one seed take about 9 minutes on a loaded 2-core EPYC; ``--quick`` about
one and a half per preset. AP0.5 differs by a few points between training seeds alone:
compare means over ``--seeds``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any, get_args

import numpy as np
import torch

from bench.round_recipe import HELD_OUT, SHIPPED, TRAIN_SEED, held_out_ap05, places, round_config
from common.machine import cpu_features
from common.sim.scenarios import PresetName, preset
from trainer.cli import label_stats
from trainer.dataset import Recording
from trainer.propagation import PropagationParams
from trainer.train import train

QUICK_HELD_OUT = (HELD_OUT[0], 10, HELD_OUT[2], HELD_OUT[3])


def keyframe_every(rate_hz: float, keyframe_hz: float) -> int:
    """Keep one scan in this many for keyframes at about ``keyframe_hz``."""
    return max(1, round(rate_hz / keyframe_hz))


def label_figures(data: list[Recording]) -> dict[str, dict[str, Any]]:
    """Label statistics of the training data without and with propagation."""
    return {
        "without": label_stats(data).summary(),
        "with": label_stats(data, propagation=PropagationParams()).summary(),
    }


def fine_tuned_ap(
    args: argparse.Namespace, data: list[Recording], name: PresetName, propagate: bool, seed: int
) -> float:
    """Held-out AP0.5 of the shipped model after one round on ``data``."""
    frames = sum(len(r.frames) for r in data)
    arm = "with" if propagate else "without"
    out = args.out / name / f"{arm}-seed{seed}"
    shutil.rmtree(out, ignore_errors=True)  # an earlier run's resume file is another run's
    recipe = argparse.Namespace(
        steps=args.steps,
        lr=3e-4,
        lr_final=1e-5,
        loss="bce",
        mixup=True,
        seed=seed,
        cutouts_per_scan=16,
        teacher=None,
        out=out,
    )
    config = round_config(recipe, SHIPPED, frames, 0).model_copy(update={"propagate": propagate})
    result = train(config, data, progress=False)
    return held_out_ap05(result.model_dir, preset(name), args.held_out)


def run_preset(args: argparse.Namespace, name: PresetName) -> dict[str, Any]:
    sim = preset(name)
    every = keyframe_every(sim.rig.lidar.rate_hz, args.keyframe_hz)
    started = time.perf_counter()
    data = places(0, args.places, args.place_seconds, every, TRAIN_SEED, sim)
    labels = label_figures(data)
    labelled_s = time.perf_counter() - started
    shipped = held_out_ap05(SHIPPED, sim, args.held_out)
    ap: dict[str, list[float]] = {"without": [], "with": []}
    for k in range(args.seeds):
        for arm, propagate in (("without", False), ("with", True)):
            ap[arm].append(fine_tuned_ap(args, data, name, propagate, TRAIN_SEED + k))
    return {
        "preset": name,
        "keyframes": sum(len(r.frames) for r in data),
        "keyframe_every": every,
        "labels": labels,
        "labels_s": round(labelled_s, 1),
        "AP0.5_shipped": round(shipped, 2),
        "AP0.5_without": [round(a, 2) for a in ap["without"]],
        "AP0.5_with": [round(a, 2) for a in ap["with"]],
        "AP0.5_mean_gain": round(float(np.mean(ap["with"]) - np.mean(ap["without"])), 2),
        "seconds": round(time.perf_counter() - started, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--preset", choices=get_args(PresetName), action="append", help="repeatable"
    )
    parser.add_argument("--places", type=int, default=12, help="training places per preset")
    parser.add_argument("--place-seconds", type=float, default=15.0)
    parser.add_argument("--keyframe-hz", type=float, default=2.0)
    parser.add_argument("--steps", type=int, default=85, help="updates per fine-tune")
    parser.add_argument("--seeds", type=int, default=1, help="fine-tunes per arm")
    parser.add_argument("--quick", action="store_true", help="4 places, 40 steps, 1 seed")
    parser.add_argument("--out", type=Path, default=Path("out/bench-propagation"))
    args = parser.parse_args()
    args.held_out = HELD_OUT
    if args.quick:
        args.places, args.steps, args.seeds, args.held_out = 4, 40, 1, QUICK_HELD_OUT
    torch.set_num_threads(1)
    print(f"machine: {cpu_features().describe()}", flush=True)
    for name in args.preset or ["budget-robot"]:
        print(json.dumps(run_preset(args, name), indent=1), flush=True)


if __name__ == "__main__":
    main()
