"""How long a plan of the paper's experiments takes: seconds per unit of work
(``CostModel``), the figures of the CPU the plans were sized for (``REFERENCE_CPU``: a
2-core Intel Xeon with AMX, whose bf16 inference is about ten times an AVX2-only CPU's
fp32), the same figures measured on this machine (``measure_cost``), and the estimate per
stage (``estimate_seconds``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch
from pydantic import BaseModel, ConfigDict

from common.perception.cutout import CutoutParams
from common.perception.detector import fast_runner, inference_dtype
from common.perception.models.checkpoints import ArchName
from experiments.paper import (
    Data,
    DataSpec,
    ExperimentPlan,
    LabelStatsRun,
    PretrainedRun,
    Row,
    TrainRun,
    split_data,
)
from trainer.schedule import TrainSchedule
from trainer.train import release_arch


class CostModel(BaseModel):
    """Seconds per unit of work, one torch thread. The defaults are the 2-core CPU the plans
    were sized for (measured with 30-step runs and 150-frame evaluations; +-20 % between
    runs); ``measure_cost`` replaces the inference and training figures with this CPU's."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sim_per_frame: float = 0.0045  # simulate and write one frame
    labels_per_frame: float = 0.001  # pseudo-labels and targets of one frame
    load_per_frame: float = 0.0004  # read one frame back from MCAP
    step_fixed: float = 0.01  # one DROW3 batch of 8: cutouts of 8 scans, the update
    step_per_cutout: float = 0.002  # ... plus this per cutout in the batch (fwd + bwd)
    eval_per_beam: float = 0.00008  # fast inference + NMS, per beam of a test scan
    run_fixed: float = 1.5  # per run: model load and save, fast-path preparation

    def step_s(self, cutouts_per_scan: int | None, beams: int, batch_size: int) -> float:
        cutouts = batch_size * (cutouts_per_scan or beams)
        return self.step_fixed * batch_size / 8 + self.step_per_cutout * cutouts

    def eval_s(self, spec: Data) -> float:
        return self.run_fixed + spec.frames() * (self.eval_per_beam * spec.beams())


REFERENCE_CPU = CostModel()


def steps_per_run(epochs: int, frames: int, batch_size: int, max_steps: int | None) -> int:
    steps = epochs * math.ceil(frames / batch_size)
    return min(steps, max_steps or steps)


def estimate_seconds(
    plan: ExperimentPlan,
    rows: Sequence[Row],
    *,
    pretrain: bool,
    cost: CostModel = REFERENCE_CPU,
    data: bool = True,
    made: Callable[[Data], bool] | None = None,
) -> dict[str, float]:
    """Expected wall time per stage (data, pretraining, each table) at ``cost``'s figures;
    with ``data``, making the splits that ``made`` (None: none) does not say exist."""
    estimate: dict[str, float] = {}

    def add(stage: str, seconds: float) -> None:
        estimate[stage] = estimate.get(stage, 0.0) + seconds

    specs = {plan.jrdb.train, plan.jrdb.test, plan.budget.train, plan.budget.test}
    if pretrain:
        specs.add(plan.pretrain_data)
        add("pretraining", _train_s(plan, plan.pretrain_data, "drow3", cost, pretrain=True))
    if data:
        to_make = [s for s in specs if made is None or not made(s)]
        add("data", sum(s.frames() * _data_cost(s, cost) for s in to_make))
    seen: set[str] = set()
    for row in rows:
        key = row.run.model_dump_json()
        if key in seen:
            continue
        seen.add(key)
        add(f"Table {row.table}", _row_s(plan, row, cost))
    return estimate


def _data_cost(spec: Data, cost: CostModel) -> float:
    """Seconds per frame to make a split's data: simulate it, or read it."""
    return cost.sim_per_frame if isinstance(spec, DataSpec) else cost.load_per_frame


def _row_s(plan: ExperimentPlan, row: Row, cost: CostModel) -> float:
    run = row.run
    if isinstance(run, LabelStatsRun):
        spec = split_data(plan, run.split).train
        return spec.frames() * (cost.labels_per_frame + cost.load_per_frame)
    if isinstance(run, PretrainedRun):
        return cost.eval_s(split_data(plan, run.split).test)
    if isinstance(run, TrainRun):
        data = split_data(plan, run.split)
        factor = 2.0 if run.mixup else 1.0  # two updates per step
        return factor * _train_s(plan, data.train, run.arch, cost) + cost.eval_s(data.test)
    test = plan.jrdb.test
    if isinstance(test, DataSpec):
        online_s = cost.eval_s(test.model_copy(update={"sequences": plan.online_test_sequences}))
    else:  # a dataset's sequences differ in length: scale by their share
        online_s = cost.eval_s(test) * min(1.0, plan.online_test_sequences / test.sequences)
    batch = TrainSchedule.online_finetune().batch_size
    steps = steps_per_run(1, plan.jrdb.train.frames(), batch, plan.online_updates)
    step = cost.step_s(plan.cutouts_per_scan, plan.jrdb.train.beams(), batch)
    prepare = plan.jrdb.train.frames() * (cost.labels_per_frame + cost.load_per_frame)
    return prepare + steps * step + (1 + len(plan.online_eval_at)) * online_s


def _train_s(
    plan: ExperimentPlan, spec: Data, arch: ArchName, cost: CostModel, pretrain: bool = False
) -> float:
    recipe = TrainSchedule.drow3() if arch == "drow3" else TrainSchedule.dr_spaam()
    if pretrain:
        epochs, cutouts = plan.pretrain_epochs, plan.pretrain_cutouts_per_scan
    elif arch == "drow3":
        epochs, cutouts = plan.epochs, plan.cutouts_per_scan
    else:  # DR-SPAAM: every cutout of T scans of a crop
        epochs, cutouts = plan.dr_spaam_epochs or recipe.epochs, None
    steps = steps_per_run(epochs, spec.frames(), recipe.batch_size, plan.max_steps)
    beams = min(spec.beams(), recipe.crop_points or spec.beams()) * recipe.num_scans
    prepare = spec.frames() * (cost.labels_per_frame + cost.load_per_frame)
    return cost.run_fixed + prepare + steps * cost.step_s(cutouts, beams, recipe.batch_size)


# What ``measure_cost`` times: one scan's cutouts, one DROW3 batch of the small plans.
MEASURE_BEAMS = 1091
MEASURE_BATCH = 8
MEASURE_CUTOUTS_PER_SCAN = 16


def measure_cost(reference: CostModel = REFERENCE_CPU) -> CostModel:
    """``reference`` with its inference and training figures taken from this machine: one
    DROW3 scan of ``MEASURE_BEAMS`` beams on the evaluation's fast path and one update of
    ``MEASURE_BATCH`` x ``MEASURE_CUTOUTS_PER_SCAN`` cutouts, each timed once after a warm-up
    (a few seconds; the other figures, simulation and label making, keep the reference's)."""
    torch.manual_seed(0)
    network = release_arch("drow3", panoramic=True).build()
    length = CutoutParams().num_cutout_pts  # the evaluation's cutouts
    dtype = inference_dtype("auto", torch.device("cpu"))
    run = fast_runner(network, dtype if dtype is not None else torch.float32)
    scan = torch.rand(MEASURE_BEAMS, length)  # (N, L)
    scan_s = _timed(lambda: run(scan, None))
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-6)
    batch = torch.rand(MEASURE_BATCH, MEASURE_CUTOUTS_PER_SCAN, 1, length)  # (B, N, T, L)

    def update() -> None:
        out = network.train()(batch)
        optimizer.zero_grad()
        (out.cls_logits.mean() + out.reg.mean()).backward()
        optimizer.step()

    update_s = _timed(update)
    step_ratio = update_s / reference.step_s(MEASURE_CUTOUTS_PER_SCAN, 0, MEASURE_BATCH)
    return reference.model_copy(
        update={
            "eval_per_beam": scan_s / MEASURE_BEAMS,
            "step_fixed": reference.step_fixed * step_ratio,
            "step_per_cutout": reference.step_per_cutout * step_ratio,
        }
    )


def relative_speed(cost: CostModel, reference: CostModel = REFERENCE_CPU) -> str:
    """``cost`` against ``reference`` in words, for the heading of an estimate."""
    scan_s = cost.eval_per_beam * MEASURE_BEAMS
    inference = cost.eval_per_beam / reference.eval_per_beam
    training = cost.step_per_cutout / reference.step_per_cutout
    return (
        f"a {MEASURE_BEAMS}-beam DROW3 scan in {scan_s:.2f} s, {inference:.1f}x the reference "
        f"CPU's time; an update {training:.1f}x"
    )


def _timed(work: Callable[[], object]) -> float:
    """Seconds of one call of ``work`` after one untimed call (the warm-up)."""
    work()
    started = time.perf_counter()
    work()
    return time.perf_counter() - started
