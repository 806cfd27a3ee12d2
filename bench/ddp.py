"""A round's training step as a torchrun DDP job against one process: updates/s, and how
close the job trains to one process.

    .venv/bin/python -m bench.ddp                          # make bench-ddp: gloo, 2 x 1 thread
    .venv/bin/python -m bench.ddp --device cuda --check    # make gpu-check: nccl, a GPU each

Training as the DROW3 demo's rounds train (``deploy/demo-trainer-drow3.yaml``: BCE,
mixup, lr 3e-4 decaying to 1e-5; 16 cutouts per scan on the CPU, every one on CUDA) from
the shipped drow-like DROW3 on pseudo-labels of ``--places`` jrdb-like places of 10 s
(every 4th scan, ``bench.round_recipe``'s), for ``--steps`` updates, four times: one
process (``--threads`` torch threads, default all cores); the job (``--processes``, the
cores shared out); one process again on the same scans with half their ranges one float32
ulp longer; and one process through the job's code path (synchronised batch norms inside
DDP, over a process group of one). The third run's distance from the first is what
float32 rounding alone does to this training, which is chaotic (a max-pool that ties
flips with the last bit); the fourth's is what the job's other rounding does (its batch
norms' kernel is not torch's), and the job's distance from the fourth is what splitting
the batch does. Dropout is off in all four (the weights are the shipped ones; dropout has
none), since the job's processes draw their own masks. Updates/s are timed from the
first update to the last, so the job's start (torchrun, imports, its frames read back) is
reported apart; every process of the job takes part in every update, on its share of each
batch. Each model is scored on the demo's held-out places (AP0.5, SPEC 7).

``--check`` (``make gpu-check``) exits 1 unless CUDA is there (for ``--device cuda``),
the first update's loss agrees to 1e-4 and the job's AP0.5 is within 3 points of one
process's, and says which.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from bench.curve_models import drow3_config
from bench.round_recipe import SHIPPED, TRAIN_SEED, held_out_ap05, places
from common.machine import cpu_features
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, load_weights, save_weights
from trainer.parallel import Replica
from trainer.round_job import train_in_job
from trainer.rounds import CPU_CUTOUTS_PER_SCAN
from trainer.spool import SpooledFrame, recordings
from trainer.train import TrainConfig, TrainResult, train


class Clock:
    """Times from the first progress report to the last: the updates alone."""

    def __init__(self) -> None:
        self.stamps: list[tuple[int, float]] = []

    def __call__(self, step: int, steps: int) -> None:
        self.stamps.append((step, time.perf_counter()))

    def updates_per_s(self) -> float:
        (first, t0), (last, t1) = self.stamps[0], self.stamps[-1]
        return (last - first) / (t1 - t0)


def without_dropout(directory: Path) -> Path:
    """The shipped weights as a DROW3 without dropout, in ``directory``."""
    network, manifest = load_weights(SHIPPED)
    arch = ArchConfig.of("drow3", dropout=0.0)
    info = ModelInfo(arch=arch, beam_order=manifest.beam_order, training={"from": str(SHIPPED)})
    save_weights(directory, network, info, overwrite=True)
    return directory


def one_ulp_longer(frames: list[SpooledFrame]) -> list[SpooledFrame]:
    """The frames with half of each scan's ranges (a fixed draw) one float32 ulp longer."""
    rng = np.random.default_rng(0)
    out = []
    for f in frames:
        ranges = f.frame.scan.ranges
        nudged = np.where(rng.random(ranges.shape) < 0.5, np.nextafter(ranges, np.inf), ranges)
        scan = dataclasses.replace(f.frame.scan, ranges=nudged.astype(ranges.dtype))
        out.append(dataclasses.replace(f, frame=dataclasses.replace(f.frame, scan=scan)))
    return out


def round_config(init: Path, out: Path, device: str, steps: int, frames: int) -> TrainConfig:
    """``bench.curve_models``' DROW3 round recipe without dropout, on ``device``."""
    cutouts = CPU_CUTOUTS_PER_SCAN if device == "cpu" else None
    arch = ArchConfig.of("drow3", dropout=0.0)
    update = {"arch": arch, "device": device, "cutouts_per_scan": cutouts, "out": out}
    return drow3_config(init, steps, frames).model_copy(update=update)


@dataclass(frozen=True)
class JobsPathAlone(Replica):
    """One process through the job's code path (synchronised batch norms inside DDP, loss
    means through the process group): what the job computes, less the split."""

    @property
    def alone(self) -> bool:
        return False


def train_as_a_job_alone(config: TrainConfig, frames: list[SpooledFrame]) -> TrainResult:
    """``train`` as a job of one process would run it, in this process."""
    store = config.out.with_name(f"{config.out.name}.store")  # the one process's rendezvous
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=0, world_size=1)
    try:
        replica = JobsPathAlone(0, 1, dist.GroupMember.WORLD)
        return train(config, recordings(frames), progress=False, replica=replica)
    finally:
        dist.destroy_process_group()


def weight_distance(a: TrainResult, b: TrainResult) -> float:
    """The largest relative difference of a parameter tensor (max |difference| / max |a|)
    between two runs' weights: buffers left out (batch norms' running variances are in
    the tens, and follow from the parameters)."""
    first, _ = load_weights(a.model_dir)
    second, _ = load_weights(b.model_dir)
    theirs = dict(second.named_parameters())
    with torch.no_grad():
        return max(
            float((p - theirs[name]).abs().max() / p.abs().max().clamp(min=1e-12))
            for name, p in first.named_parameters()
        )


def mean_loss_difference(a: TrainResult, b: TrainResult) -> float:
    """The mean over updates of |loss difference| / loss."""
    pairs = zip(a.history, b.history, strict=True)
    return float(np.mean([abs(p.loss - q.loss) / p.loss for p, q in pairs]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu, or cuda (nccl)")
    parser.add_argument("--processes", type=int, default=None, help="default: 2, or the GPUs")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--places", type=int, default=10)
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args(argv)
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        print("no CUDA device here: torch", torch.__version__, "built for", torch.version.cuda)
        return 1
    processes = args.processes or (min(2, torch.cuda.device_count()) if cuda else 2)
    job_threads = max(1, args.threads // processes)
    torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_features()}")
    if cuda:
        print(f"GPU: {torch.cuda.get_device_name(0)} x {torch.cuda.device_count()}")

    frames = [
        SpooledFrame("demo", f"place{i}", seq, place.rig, f)
        for i, place in enumerate(places(0, args.places, 10.0, 4, TRAIN_SEED))
        for seq, f in enumerate(place.frames)
    ]
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        init = without_dropout(root / "init")
        config = round_config(init, root / "one", args.device, args.steps, len(frames))

        clock_one = Clock()
        one = train(config, recordings(frames), progress=False, on_progress=clock_one)
        clock_job = Clock()
        launched = time.perf_counter()
        job = train_in_job(
            config.model_copy(update={"out": root / "job"}),
            frames,
            processes=processes,
            threads=job_threads,
            on_progress=clock_job,
        )
        start_s = clock_job.stamps[0][1] - launched
        nudged = train(
            config.model_copy(update={"out": root / "nudged"}),
            recordings(one_ulp_longer(frames)),
            progress=False,
        )
        same_path = train_as_a_job_alone(config.model_copy(update={"out": root / "same"}), frames)
        ap = {name: held_out_ap05(r.model_dir) for name, r in [("one", one), ("job", job)]}
        ap["start"] = held_out_ap05(init)
        ap["nudged"] = held_out_ap05(nudged.model_dir)
        distance = {
            "job": weight_distance(one, job),
            "nudged": weight_distance(one, nudged),
            "same_path": weight_distance(one, same_path),
            "split": weight_distance(same_path, job),
        }

    rate_one, rate_job = clock_one.updates_per_s(), clock_job.updates_per_s()
    backend = "nccl" if cuda else "gloo"
    print(f"{len(frames)} frames, {args.steps} updates, device {args.device}")
    print(f"one process, {args.threads} threads: {rate_one:.2f} updates/s")
    print(
        f"job, {processes} {backend} processes x {job_threads} threads: {rate_job:.2f} "
        f"updates/s in every process ({rate_job / rate_one:.2f}x one process); "
        f"its start took {start_s:.1f} s"
    )
    first_loss = abs(job.history[0].loss - one.history[0].loss) / one.history[0].loss
    print(f"first update's loss, job vs one process: relative difference {first_loss:.1e}")
    print(
        "largest relative parameter difference from one process: "
        f"job {distance['job']:.3g}, one ulp {distance['nudged']:.3g}, one process on the "
        f"job's code path {distance['same_path']:.3g}; job from that: {distance['split']:.3g}"
    )
    print(
        "mean relative loss difference per update: "
        f"job {mean_loss_difference(one, job):.2%}, one ulp {mean_loss_difference(one, nudged):.2%}"
    )
    print(
        f"held-out AP0.5: shipped {ap['start']:.1f}; after the updates: one process "
        f"{ap['one']:.1f}, job {ap['job']:.1f}, one ulp {ap['nudged']:.1f}"
    )
    if not args.check:
        return 0
    failures = []
    if first_loss > 1e-4:
        failures.append(f"the first update's loss differs by {first_loss:.1e}")
    if abs(ap["job"] - ap["one"]) > 3.0:
        failures.append(f"the job's AP0.5 is {ap['job'] - ap['one']:+.1f} from one process's")
    print("check:", "; ".join(failures) if failures else "passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
