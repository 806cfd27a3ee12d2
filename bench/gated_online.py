"""Online fine-tuning behind the gate: the running version's held-out AP0.5, round by round.

    .venv/bin/python -m bench.gated_online --rounds 6 --plot docs/gated-online.png

Rounds as the trainer runs them for one robot, without the services. Each round's window
is the keyframes of ``--places`` new jrdb-like places of ``--place-seconds`` (the demo
robot's seed 7, every ``--every``-th scan), **without their truth**, as a real robot sends
them. The gate (``trainer.gate.split_window``, the demo's settings: places here change
every few seconds) keeps the newest fifth of the window apart: it validates, against
pseudo-labels inside the camera's views that the candidate never trained on; the rest
trains the candidate, fine-tuned from the running version with the trainer's recipe
(deploy/trainer.yaml: BCE + mixup, lr 3e-4 decaying to 1e-5, 16 cutouts per scan). The
candidate replaces the running version only when the gate publishes it
(``trainer.gate.judge``). For contrast, the ungated chain publishes every candidate it
trains on the same windows (``--no-ungated`` skips it).

Every version is scored on held-out places with truth (``--held-out`` places of 2 s at
one scan a second, seed 1000; SPEC 7's AP0.5). What the gate promises: the running
version is never credibly worse than the one it replaced; the curve shows whether that
held on places none of them saw. One torch thread, as the services run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from bench.curve_models import BATCH, finetune_config, passes
from bench.round_recipe import HELD_OUT, held_out_ap05, places
from common.data.frame import Frame
from common.machine import cpu_features
from trainer.gate import (
    GateConfig,
    Verdict,
    compare,
    detect,
    judge,
    scored_detections,
    split_window,
)
from trainer.schedule import TrainSchedule
from trainer.spool import SpooledFrame, recordings
from trainer.train import TrainConfig, train


@dataclasses.dataclass(frozen=True)
class RoundPoint:
    """One round's held-out AP0.5 (percent) of each line of the curve."""

    round: int
    running: float  # the gated chain's running version after the round
    candidate: float | None  # the round's gated candidate, published or not
    ungated: float | None  # the chain that publishes every candidate
    verdict: str


SHIPPED = Path("models/drow3-drow-like/model")
ROBOT = "bench-robot"
PLACE_GAP_S = 1.0  # sensor time between two places' keyframes
# deploy/demo-trainer-drow3.yaml's gate: places change every few seconds here.
GATE = GateConfig(holdout_fraction=0.2, guard_s=1.0, block_s=0.5)


def shifted(frame: Frame, offset_ns: int) -> Frame:
    """``frame`` with its scan ``offset_ns`` later (one robot's clock runs on across places)."""
    return dataclasses.replace(
        frame, scan=dataclasses.replace(frame.scan, stamp_ns=frame.scan.stamp_ns + offset_ns)
    )


def window_of(round_index: int, args: argparse.Namespace, start_ns: int) -> list[SpooledFrame]:
    """The round's keyframes, truth removed, one robot's clock running on from ``start_ns``."""
    data = places(round_index * args.places, args.places, args.place_seconds, args.every, args.seed)
    window: list[SpooledFrame] = []
    clock = start_ns
    for recording in data:
        offset = clock - recording.frames[0].scan.stamp_ns
        for frame in recording.frames:
            moved = shifted(frame.without_truth(), offset)
            window.append(SpooledFrame(ROBOT, "boot", len(window), recording.rig, moved))
        clock = window[-1].frame.scan.stamp_ns + int(PLACE_GAP_S * 1e9)
    return window


def round_config(
    args: argparse.Namespace, init: Path, frames: int, out: Path, seed: int
) -> TrainConfig:
    """The trainer's round recipe, its decay ending at ``--steps``, the result the weights'
    moving average (``TrainSchedule.gentle_finetune``)."""
    schedule = TrainSchedule.gentle_finetune(passes(args.steps, frames, BATCH))
    return finetune_config(
        "drow3", schedule, init, seed, args.steps, mixup=True, cutouts_per_scan=16, out=out
    )


def gate_verdict(candidate: Path, running: Path, window: list[SpooledFrame]) -> Verdict:
    """The gate's decision on the window's held-out evidence."""
    split = split_window(window, GATE)
    comparisons = {}
    for evidence in split.evidence:
        new, old = (
            scored_detections(evidence, detect(m, evidence.frames, device="cpu", precision="auto"))
            for m in (candidate, running)
        )
        comparisons[evidence.name] = (evidence.source, compare(evidence, new, old, GATE))
    verdict = judge(comparisons, GATE)
    if split.left_out:  # what the trainer's round logs; with no set left it would wait
        verdict = dataclasses.replace(
            verdict, reason=f"{verdict.reason}; {'; '.join(split.left_out)}"
        )
    return verdict


def held_out(count: int) -> tuple[int, int, float, int]:
    """``count`` of the demo's held-out places (seed 1000, 2 s, one scan a second)."""
    seed, _, seconds, every = HELD_OUT
    return (seed, count, seconds, every)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--places", type=int, default=6, help="new places per round")
    parser.add_argument("--place-seconds", type=float, default=10.0)
    parser.add_argument("--every", type=int, default=4, help="keep every n-th scan")
    parser.add_argument("--steps", type=int, default=85, help="updates per round")
    parser.add_argument("--seed", type=int, default=7, help="places and sampling")
    parser.add_argument("--held-out", type=int, default=20, help="held-out places scored")
    parser.add_argument("--ungated", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--init", type=Path, default=SHIPPED)
    parser.add_argument("--out", type=Path, default=Path("out/bench-gated-online"))
    parser.add_argument("--plot", type=Path, help="write the curve here (PNG)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {cpu_features().describe()}")
    start = held_out_ap05(args.init, held_out=held_out(args.held_out))
    print(f"round 0: {args.init}: held-out AP0.5 {start:.1f}")
    gated, ungated = args.init, args.init
    points = [RoundPoint(0, start, None, start, "")]
    clock = 0
    for index in range(args.rounds):
        window = window_of(index, args, clock)
        clock = window[-1].frame.scan.stamp_ns + int(PLACE_GAP_S * 1e9)
        train_frames = split_window(window, GATE).train
        data = recordings(train_frames)
        began = time.perf_counter()
        out, seed = args.out / f"round{index + 1}", args.seed + index + 1
        candidate = train(
            round_config(args, gated, len(train_frames), out / "gated", seed), data, progress=False
        ).model_dir
        verdict = gate_verdict(candidate, gated, window)
        candidate_ap = held_out_ap05(candidate, held_out=held_out(args.held_out))
        if verdict.passed:
            gated = candidate
        ungated_ap = None
        if args.ungated:
            config = round_config(args, ungated, len(train_frames), out / "ungated", seed)
            ungated = train(config, data, progress=False).model_dir
            ungated_ap = held_out_ap05(ungated, held_out=held_out(args.held_out))
        point = RoundPoint(
            index + 1,
            candidate_ap if verdict.passed else points[-1].running,
            candidate_ap,
            ungated_ap,
            ("published: " if verdict.passed else "refused: ") + verdict.reason,
        )
        points.append(point)
        print(
            f"round {point.round} ({time.perf_counter() - began:.0f} s, {len(train_frames)} "
            f"frames train): candidate {candidate_ap:.1f}, running {point.running:.1f}"
            + ("" if ungated_ap is None else f", ungated {ungated_ap:.1f}")
            + f"; {point.verdict}",
            flush=True,
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "curve.json").write_text(
        json.dumps([dataclasses.asdict(p) for p in points], indent=2)
    )
    if args.plot is not None:
        plot(points, args.plot)


def plot(points: list[RoundPoint], path: Path) -> None:
    """The running version's held-out AP0.5 per round, its candidates, the ungated chain."""
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    rounds = [p.round for p in points]
    ax.plot(
        rounds,
        [p.running for p in points],
        marker="o",
        drawstyle="steps-post",
        label="running version (gated)",
    )
    tried = [(p.round, p.candidate) for p in points if p.candidate is not None]
    ax.plot(*zip(*tried, strict=True), ls="", marker="x", label="the round's candidate")
    chain = [(p.round, p.ungated) for p in points if p.ungated is not None]
    if len(chain) > 1:
        ax.plot(*zip(*chain, strict=True), marker=".", ls="--", label="every candidate published")
    ax.set_xlabel("round")
    ax.set_ylabel("held-out AP0.5 (%)")
    ax.set_title("online fine-tuning of DROW3 on pseudo-labels, behind the gate")
    ax.legend()
    save_figure(fig, path, dpi=100)


if __name__ == "__main__":
    main()
