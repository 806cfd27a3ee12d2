"""``rangeteach experiment paper``: the paper's tables on the simulator (``experiments.paper``),
or on DROW and JRDB with ``--drow DIR --jrdb DIR`` (``experiments.datasets``).

Writes OUT/report.md (the tables in the paper's layout beside the paper's numbers, the
issue's figures, wall times), OUT/results.json and PNG plots; OUT/data holds the
simulated MCAP files and OUT/runs every run (weights, resume file, result). Re-running
the same command skips finished rows.
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field

from common.config import load_config
from common.machine import cpu_features
from common.perception.weights import load_weights
from experiments.cost import CostModel, estimate_seconds, measure_cost, relative_speed
from experiments.datasets import DatasetSpec
from experiments.paper import (
    SCALES,
    Data,
    Experiment,
    ExperimentPlan,
    Row,
    RowResult,
    Scale,
    check_row_ids,
    plan_for,
    plan_rows,
    trains,
    with_real_data,
)
from experiments.paper_report import ExperimentRecord, write_report

log = logging.getLogger("rangeteach.paper")

DEFAULT_PRETRAINED = Path("models/drow3-drow-like/model")


class PaperConfig(BaseModel):
    """What ``rangeteach experiment paper`` runs; ``out`` defaults to out/paper-SCALE."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scale: Scale = "small"
    out: Path | None = None
    pretrained: Path | None = Field(
        None, description="weights directory; default: the shipped model, else pre-train"
    )
    device: str = "cpu"
    threads: int | None = Field(
        None,
        ge=0,
        description="torch threads, 0: torch's default; None: 1 at tiny and small scale (on "
        "a shared 2-core machine two threads per process stall each other: evaluation was "
        "measured 15x slower), torch's default at full scale (a GPU box's CPU evaluates)",
    )
    seed: int = Field(1, ge=0, description="training seed (the data's seeds are the plan's)")
    seeds: int = Field(
        1,
        ge=1,
        le=20,
        description="runs per training row, with seeds seed, seed + 1, ...: the tables give "
        "mean ± sd (one seed per row is not a result); rows that do not train run once",
    )
    only: tuple[str, ...] | None = Field(None, description="run these rows, reuse the rest")
    dry_run: bool = False
    drow: Path | None = Field(None, description="DROW-data: pre-train on DROW's train split")
    jrdb: Path | None = Field(None, description="JRDB's root: its train_dataset's two splits")
    limit: int | None = Field(None, gt=0, description="real data: first N frames per sequence")

    @property
    def out_dir(self) -> Path:
        return self.out or Path(f"out/paper-{self.scale}")

    @property
    def torch_threads(self) -> int:
        """Threads to set, 0 for torch's default."""
        if self.threads is not None:
            return self.threads
        return 0 if self.scale == "full" else 1

    def command(self) -> str:
        """The command line that makes this experiment."""
        words = ["rangeteach", "experiment", "paper", "--scale", self.scale]
        words += ["--out", str(self.out_dir)]
        if self.pretrained is not None:
            words += ["--pretrained", str(self.pretrained)]
        if self.device != "cpu":
            words += ["--device", self.device]
        if self.threads is not None:
            words += ["--threads", str(self.threads)]
        if self.seed != 1:
            words += ["--seed", str(self.seed)]
        if self.seeds != 1:
            words += ["--seeds", str(self.seeds)]
        if self.drow is not None:
            words += ["--drow", str(self.drow)]
        if self.jrdb is not None:
            words += ["--jrdb", str(self.jrdb)]
        if self.limit is not None:
            words += ["--limit", str(self.limit)]
        if self.only:
            words += ["--only", *self.only]
        return shlex.join(words)

    def plan(self) -> ExperimentPlan:
        """The scale's plan, on DROW and JRDB where given."""
        plan = plan_for(self.scale)
        if self.drow is None and self.jrdb is None:
            if self.limit is not None:
                raise ValueError("--limit takes a subset of real data: give --drow or --jrdb")
            return plan
        return with_real_data(plan, drow=self.drow, jrdb=self.jrdb, limit=self.limit)


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "experiment", help="the paper's experiments on the simulator"
    )
    commands = parser.add_subparsers(dest="experiment_command", required=True)
    paper = commands.add_parser(
        "paper", help="Tables I-IV and V-D of Jia et al. 2021", description=__doc__
    )
    paper.add_argument("--config", type=Path, help="YAML overrides of PaperConfig")
    paper.add_argument("--scale", choices=SCALES, help="tiny (tests), small (CPU), full (GPU)")
    paper.add_argument("--out", type=Path, help="default out/paper-SCALE")
    paper.add_argument(
        "--pretrained",
        type=Path,
        help=f"DROW3 weights directory (default: {DEFAULT_PRETRAINED} if it exists, "
        "else pre-train on drow-like as part of the run)",
    )
    paper.add_argument("--device", help="cpu, cuda, cuda:1, ...")
    paper.add_argument(
        "--threads", type=int, help="torch threads (default 1, full scale: 0 = torch's choice)"
    )
    paper.add_argument("--seed", type=int, help="training seed (the first, with --seeds)")
    paper.add_argument(
        "--seeds", type=int, help="runs per training row (seeds SEED, SEED+1, ...): mean ± sd"
    )
    paper.add_argument("--only", nargs="+", metavar="ROW", help="row ids to run")
    paper.add_argument("--drow", type=Path, help="DROW-data directory: pre-train on DROW")
    paper.add_argument("--jrdb", type=Path, help="JRDB root (with train_dataset/): its splits")
    paper.add_argument("--limit", type=int, help="with --drow/--jrdb: first N frames per sequence")
    paper.add_argument(
        "--dry-run",
        action="store_true",
        default=None,
        help="print the rows and the time estimate, run nothing",
    )
    paper.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    cli = {
        "scale": args.scale,
        "out": args.out,
        "pretrained": args.pretrained,
        "device": args.device,
        "threads": args.threads,
        "seed": args.seed,
        "seeds": args.seeds,
        "only": args.only,
        "dry_run": args.dry_run,
        "drow": args.drow,
        "jrdb": args.jrdb,
        "limit": args.limit,
    }
    config = load_config(PaperConfig, path=args.config, env_prefix="RANGETEACH_PAPER_", cli=cli)
    log.info("resolved config: %s", config.model_dump_json())
    run_paper(config)
    return 0


def run_paper(config: PaperConfig) -> ExperimentRecord:
    """Run (or resume) the experiment and write its report; the record it reports."""
    default_threads = torch.get_num_threads()
    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    try:
        return _run_paper(config)
    finally:
        torch.set_num_threads(default_threads)


def _run_paper(config: PaperConfig) -> ExperimentRecord:
    started = time.perf_counter()
    plan = config.plan()
    pretrained = config.pretrained
    # The shipped model learnt the simulated drow-like robot: with DROW, pre-train on DROW.
    if pretrained is None and config.drow is None and DEFAULT_PRETRAINED.exists():
        pretrained = DEFAULT_PRETRAINED
    experiments = [
        Experiment(plan, config.out_dir, pretrained=pretrained, device=config.device, seed=seed)
        for seed in range(config.seed, config.seed + config.seeds)
    ]
    experiment = experiments[0]
    rows = plan_rows(plan)
    check_row_ids(rows, config.only or ())
    cost = measure_cost()
    _announce(experiments, rows, config, cost)
    results: dict[str, list[RowResult]] = {}

    def record() -> ExperimentRecord:
        elapsed = time.perf_counter() - started
        return _record(experiments, rows, results, config, cost, elapsed)

    if config.dry_run:
        return record()

    def on_result(result: RowResult) -> None:
        results.setdefault(result.row.id, []).append(result)
        if not result.cached:  # a long run's report grows row by row
            write_report(config.out_dir, record())

    # Every row with the first seed, then the training rows again with each other seed: an
    # interrupted run still has whole tables of its first seeds.
    for later in experiments:
        own = rows if later is experiment else [r for r in rows if trains(r.run)]
        only = None if config.only is None else [r.id for r in own if r.id in config.only]
        later.run_rows(own, only=only, on_result=on_result)
    final = record()
    write_report(config.out_dir, final)
    print(f"wrote {config.out_dir / 'report.md'} in {final.wall_s / 60:.1f} min")
    return final


def _announce(
    experiments: Sequence[Experiment], rows: Sequence[Row], config: PaperConfig, cost: CostModel
) -> None:
    """Print the rows to run and the time they take on this CPU (``cost``) before starting."""
    experiment = experiments[0]
    plan = experiment.plan
    pending = _pending(experiment, rows, config)
    whole = _estimate(experiments, rows, cost)
    left = _estimate(experiments, rows, cost, config)
    seeds = f", {config.seeds} seeds per training row" if config.seeds > 1 else ""
    print(f"experiment paper, scale {plan.scale}: {len(rows)} rows, {len(pending)} to run{seeds}")
    for row in rows:
        state = "to run" if row in pending else "cached or skipped"
        print(f"  {row.id:<28} {state:<18} {row.label}")
    print(f"estimated wall time on this CPU, every seed ({relative_speed(cost)}), s:")
    for stage, seconds in whole.items():
        print(f"  {stage:<14} {seconds:7.0f}  (left: {left.get(stage, 0.0):.0f})")
    total, remaining = sum(whole.values()), sum(left.values())
    print(f"  {'total':<14} {total:7.0f}  = {total / 60:.0f} min (left: {remaining / 60:.0f} min)")


def _estimate(
    experiments: Sequence[Experiment],
    rows: Sequence[Row],
    cost: CostModel,
    pending: PaperConfig | None = None,
) -> dict[str, float]:
    """Seconds per stage of every row of the first seed and the training rows of the
    others; with ``pending``, only of the runs not cached that its ``--only`` asks for."""
    estimate: dict[str, float] = {}
    for index, experiment in enumerate(experiments):
        first = index == 0  # every seed shares the data and the pre-training: counted once
        own = rows if first else [r for r in rows if trains(r.run)]
        if pending is not None:
            own = _pending(experiment, own, pending)
        pretrain = first and (
            experiment.pretraining_pending() if pending is not None else experiment.pretrains
        )
        seconds = estimate_seconds(
            experiment.plan,
            own,
            pretrain=pretrain,
            cost=cost,
            data=first,
            made=experiment.simulated if pending is not None else None,
        )
        for stage, spent in seconds.items():
            estimate[stage] = estimate.get(stage, 0.0) + spent
    return estimate


def _pending(experiment: Experiment, rows: Sequence[Row], config: PaperConfig) -> list[Row]:
    """Of ``rows``, those ``experiment`` has not cached and ``--only`` asks for."""
    pending = [r for r in rows if experiment.cached(r) is None]
    return pending if config.only is None else [r for r in pending if r.id in config.only]


def _record(
    experiments: Sequence[Experiment],
    rows: Sequence[Row],
    results: dict[str, list[RowResult]],
    config: PaperConfig,
    cost: CostModel,
    wall_s: float,
) -> ExperimentRecord:
    experiment = experiments[0]
    plan = experiment.plan
    stages: dict[str, float] = {}
    for each in experiments:
        for stage, seconds in each.stages.items():
            stages[stage] = stages.get(stage, 0.0) + seconds
    return ExperimentRecord(
        plan=plan,
        command=config.command(),
        seeds=tuple(e.seed for e in experiments),
        machine=machine_description(config.device),
        pretrained=_pretrained_description(experiment),
        data=[_data_description(experiment, role, spec) for role, spec in _splits(plan)],
        rows=[(row, tuple(results.get(row.id, ()))) for row in rows],
        stages_s=stages,
        estimate_s=_estimate(experiments, rows, cost),
        wall_s=wall_s,
        deviations=deviations(plan),
    )


def _splits(plan: ExperimentPlan) -> list[tuple[str, Data]]:
    jrdb = "JRDB" if isinstance(plan.jrdb.train, DatasetSpec) else "jrdb-like"
    drow = "DROW" if isinstance(plan.pretrain_data, DatasetSpec) else "drow-like"
    return [
        (f"{jrdb} train", plan.jrdb.train),
        (f"{jrdb} test", plan.jrdb.test),
        ("budget-robot train", plan.budget.train),
        ("budget-robot test", plan.budget.test),
        (f"{drow} pre-training", plan.pretrain_data),
    ]


def _data_description(experiment: Experiment, role: str, spec: Data) -> dict[str, Any]:
    if isinstance(spec, DatasetSpec):
        return {
            "role": role,
            "name": spec.name,
            "dataset": spec.dataset,
            "sequences": spec.sequences,
            "paths": [str(p) for p in spec.paths],
            "limit": spec.limit,
            "frames": spec.frames(),
            "stats": None,
        }
    return {
        "role": role,
        "name": spec.name,
        "preset": spec.preset,
        "seed": spec.seed,
        "sequences": spec.sequences,
        "seconds": spec.seconds,
        "frames": spec.frames(),
        "stats": experiment.data_stats(spec),
    }


def _pretrained_description(experiment: Experiment) -> dict[str, Any]:
    path = experiment.pretrained_path()
    if path is None or not path.exists():
        return {"path": "(pre-trained by this run)", "how": "not made yet"}
    manifest = load_weights(path)[1]
    training = manifest.training
    how = "trained by this run" if experiment.pretrains else "given"
    return {
        "path": str(path),
        "sha256": manifest.sha256,
        "how": f"{how}: {training.get('steps', '?')} steps on {training.get('labels', '?')}",
    }


def machine_description(device: str) -> dict[str, str]:
    """What ran the experiment (timings mean little without it)."""
    cpu = cpu_features()
    described = {
        "cpu": cpu.model,
        "torch ISA": cpu.capability,
        "native bf16": "yes" if cpu.native_bf16 else "no",
        "cores": str(os.cpu_count()),
        "torch": torch.__version__,
        "torch threads": str(torch.get_num_threads()),
        "device": device,
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        described["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return described


def deviations(plan: ExperimentPlan) -> list[str]:
    """How this scale differs from the paper's setup, for the report."""
    found = []
    if isinstance(plan.jrdb.train, DatasetSpec):
        found.append(
            "Data: JRDB (the release's split of train_dataset where its sequences are there), "
            "annotated scans only, ground truth the centres of 3D boxes on the ground; the "
            "budget-robot rows stay simulated."
            + (
                f" First {plan.jrdb.train.limit} frames per sequence."
                if plan.jrdb.train.limit
                else ""
            )
        )
    else:
        found.append(
            "Data: the simulator's jrdb-like robot (two merged SICK-like scanners, a 360-degree "
            "panorama with a simulated Faster R-CNN), not JRDB; ground truth is the simulator's "
            "person centres (the paper: 3D box centres)."
        )
    if isinstance(plan.pretrain_data, DatasetSpec):
        found.append(
            "Pre-trained model (unless --pretrained): DROW3 trained here on DROW's train split "
            "(persons, wheelchairs and walking aids), with this scale's budget."
        )
    else:
        found.append(
            "Pre-trained model: DROW3 trained on simulated drow-like ground truth (the paper: "
            "the release's model trained on DROW)."
        )
    found += [
        "Table III follows the release's pl_correction_level: wrong points become ignored, "
        "nothing is added; 'correct reg.' takes the true offsets of the remaining points.",
    ]
    if plan.cutouts_per_scan is not None:
        found.append(
            f"DROW3 trains on a balanced sample of {plan.cutouts_per_scan} cutouts per scan "
            "(up to half positives; the paper: every point of the scan)."
        )
    if plan.epochs != 40:
        found.append(
            f"{plan.epochs} epoch(s) per DROW3 run (the paper: 40), the learning-rate decay "
            "stretched to fit (constant for the first quarter, then exponential to 1e-6)."
        )
    if plan.robust_init == "pretrained":
        found.append(
            "Table IV fine-tunes from the pre-trained model (the paper trains from scratch), "
            "so its cross-entropy row is Table II's fine-tuned row."
        )
    if plan.dr_spaam_epochs is None:
        found.append("No DR-SPAAM rows at this scale (CPU: DR-SPAAM needs every cutout).")
    else:
        found.append(
            "DR-SPAAM rows train from scratch only: no DR-SPAAM is pre-trained on drow-like."
        )
    found.append(
        f"V-D: at most {plan.online_updates} updates, AP0.5 on the first "
        f"{plan.online_test_sequences} test sequence(s) only (each point is an evaluation)."
    )
    return found
