"""The paper's experiments on the simulator: a plan per scale, its rows, and running them.

Every row of the paper's tables is one run here: trained on simulated training sequences
(jrdb-like, or budget-robot for the forward-camera rows) and evaluated on held-out
sequences of other seeds with the project's evaluation (``common.perception.cli.evaluate_files``,
as ``rangeteach eval`` runs it). A plan fixes the data and the training budget:

- ``tiny``: a handful of frames and steps that exercises every table (the tests);
- ``small``: under an hour of one seed on the 2-core AMX CPU it was sized for (about four
  hours on an AVX2-only one; ``experiments.cost``): DROW3 on a balanced sample of
  cutouts per scan (``trainer.dataset``), two epochs over a few minutes of data;
- ``full``: the paper's recipe for a GPU: every cutout, 40 epochs for DROW3, and
  DR-SPAAM rows (20 epochs, from scratch only: nothing pre-trains a DR-SPAAM here).

Runs are cached in ``OUT/runs/`` under a hash of everything that decides their result (the
run, its data, the training budget, the seed, the pre-trained weights): re-running skips
finished rows, rows that are the same run (Table III's first row is Table II's second)
run once, and an interrupted training run resumes from its resume file.

``with_real_data`` swaps the simulated jrdb-like splits for JRDB's and the drow-like
pre-training data for DROW's (``experiments.datasets``); the budget-robot rows stay
simulated (no public dataset has that robot).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

from common.atomicfile import replace_file
from common.data.sensors import LidarSpec
from common.perception.cli import evaluate_files, evaluate_streams, summary
from common.perception.detector import (
    LoadedModel,
    StreamKey,
    fast_runner,
    inference_dtype,
    load_model,
    loaded_model,
)
from common.perception.models.checkpoints import ArchName
from common.perception.pseudo_labels import PseudoLabelParams
from common.perception.weights import Manifest, load_weights
from common.sim.cli import SimConfig, run_config, sequence_path
from common.sim.scenarios import PresetName, preset
from experiments.datasets import DatasetSpec, drow_pretrain_spec, jrdb_split_specs, load_recordings
from trainer.cli import label_stats, plot_distances
from trainer.corrections import LabelCorrections
from trainer.dataset import LabelSource, Recording, load_recording
from trainer.losses import ClsLossKind
from trainer.schedule import TrainSchedule
from trainer.train import MODEL_DIR, RESUME_FILE, SampleOrder, TrainConfig, release_arch, train

log = logging.getLogger("rangeteach.paper")

Scale = Literal["tiny", "small", "full"]
SCALES: tuple[Scale, ...] = ("tiny", "small", "full")
Split = Literal["jrdb", "budget"]
Table = Literal["I", "II", "III", "IV", "V-D", "budget"]
CACHE_FORMAT = 1  # bump when a run's meaning changes, so old results are not reused
RESULT_FILE = "result.json"
DATA_STATS_FILE = "stats.json"
FIGURE_DISTANCES = "fig3_distances.png"


# ---------------------------------------------------------------- the plan


class DataSpec(BaseModel):
    """``sequences`` simulated sequences of ``seconds`` each, of one preset and seed."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: PresetName
    seed: int = Field(ge=0)
    sequences: int = Field(ge=1)
    seconds: float = Field(gt=0.0)

    @property
    def name(self) -> str:
        return f"{self.preset}-seed{self.seed}-{self.seconds:g}s"

    def frames(self) -> int:
        """Scans in the split (one frame each)."""
        rate = preset(self.preset).rig.lidar.rate_hz
        return round(rate * self.seconds) * self.sequences

    def beams(self) -> int:
        return preset(self.preset).rig.lidar.beams

    def directory(self, root: Path) -> Path:
        return root / self.name

    def sim_config(self, root: Path) -> SimConfig:
        return SimConfig(
            preset=self.preset,
            sequences=self.sequences,
            seconds=self.seconds,
            seed=self.seed,
            out=self.directory(root),
        )

    def files(self, root: Path) -> list[Path]:
        config = self.sim_config(root)
        return [sequence_path(config.out, config, s) for s in range(self.sequences)]


# Simulated sequences, or a public dataset's (``--drow``, ``--jrdb``).
Data = DataSpec | DatasetSpec


class SplitData(BaseModel):
    """Training and held-out test sequences of one robot, from different seeds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    train: Data
    test: Data


class ExperimentPlan(BaseModel):
    """The data and training budget of one scale; the rows follow (``plan_rows``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scale: Scale
    pretrain_data: Data = Field(description="drow-like or DROW, used only without --pretrained")
    jrdb: SplitData
    budget: SplitData
    epochs: int = Field(gt=0, description="DROW3 rows; the schedule's decay shrinks to fit")
    dr_spaam_epochs: int | None = Field(None, gt=0, description="None: no DR-SPAAM rows")
    max_steps: int | None = Field(None, gt=0, description="cap per run (tiny only)")
    cutouts_per_scan: int | None = Field(gt=0, description="None: all cutouts (the paper)")
    pretrain_epochs: int = Field(gt=0)
    pretrain_cutouts_per_scan: int | None = Field(gt=0)
    online_updates: int = Field(gt=0, description="V-D: updates of the single pass shown")
    online_eval_at: tuple[int, ...] = Field(min_length=1, description="V-D: AP after these")
    online_test_sequences: int = Field(gt=0, description="V-D: first test sequences evaluated")
    robust_init: Literal["scratch", "pretrained"] = Field(
        description="Table IV's start (the paper: scratch)"
    )


def jrdb_split(train: tuple[int, float], test: tuple[int, float]) -> SplitData:
    return SplitData(
        train=DataSpec(preset="jrdb-like", seed=101, sequences=train[0], seconds=train[1]),
        test=DataSpec(preset="jrdb-like", seed=201, sequences=test[0], seconds=test[1]),
    )


def budget_split(train: tuple[int, float], test: tuple[int, float]) -> SplitData:
    return SplitData(
        train=DataSpec(preset="budget-robot", seed=301, sequences=train[0], seconds=train[1]),
        test=DataSpec(preset="budget-robot", seed=401, sequences=test[0], seconds=test[1]),
    )


def drow_pretrain_data(sequences: int, seconds: float) -> DataSpec:
    """As the shipped models/drow3-drow-like was made (seed 21)."""
    return DataSpec(preset="drow-like", seed=21, sequences=sequences, seconds=seconds)


def plan_for(scale: Scale) -> ExperimentPlan:
    """The plan of a scale (numbers chosen by the cost model in ``estimate_seconds``)."""
    if scale == "tiny":
        return ExperimentPlan(
            scale=scale,
            pretrain_data=drow_pretrain_data(1, 1.0),
            jrdb=jrdb_split(train=(2, 0.6), test=(1, 0.2)),
            budget=budget_split(train=(2, 0.6), test=(4, 0.3)),
            epochs=1,
            max_steps=2,
            cutouts_per_scan=8,
            pretrain_epochs=1,
            pretrain_cutouts_per_scan=8,
            online_updates=2,
            online_eval_at=(1, 2),
            online_test_sequences=1,
            robust_init="pretrained",
        )
    if scale == "small":
        return ExperimentPlan(
            scale=scale,
            pretrain_data=drow_pretrain_data(4, 30.0),
            jrdb=jrdb_split(train=(8, 15.0), test=(6, 5.0)),
            budget=budget_split(train=(6, 15.0), test=(6, 8.0)),
            epochs=2,
            cutouts_per_scan=16,
            pretrain_epochs=3,
            pretrain_cutouts_per_scan=32,
            online_updates=160,
            online_eval_at=(10, 20, 40, 80, 120, 160),
            online_test_sequences=2,
            robust_init="pretrained",
        )
    return ExperimentPlan(
        scale=scale,
        pretrain_data=drow_pretrain_data(16, 60.0),
        jrdb=jrdb_split(train=(17, 60.0), test=(10, 60.0)),
        budget=budget_split(train=(12, 60.0), test=(8, 60.0)),
        epochs=40,
        dr_spaam_epochs=20,
        cutouts_per_scan=None,
        pretrain_epochs=40,
        pretrain_cutouts_per_scan=None,
        online_updates=400,
        online_eval_at=(10, 25, 50, 75, 100, 150, 200, 300, 400),
        online_test_sequences=4,
        robust_init="scratch",
    )


def with_real_data(
    plan: ExperimentPlan, *, drow: Path | None, jrdb: Path | None, limit: int | None = None
) -> ExperimentPlan:
    """The plan on DROW (pre-training) and JRDB (Tables I-IV, V-D) where they are given."""
    update: dict[str, Any] = {}
    if drow is not None:
        update["pretrain_data"] = drow_pretrain_spec(drow, limit)
    if jrdb is not None:
        train, test = jrdb_split_specs(jrdb, limit)
        update["jrdb"] = SplitData(train=train, test=test)
    return plan.model_copy(update=update)


# ---------------------------------------------------------------- rows


class LabelStatsRun(BaseModel):
    """Table I: pseudo-labels of a training split rated against its ground truth."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["label_stats"] = "label_stats"
    split: Split
    truth_boxes: bool = Field(False, description="the simulator's true boxes (paper: 2D annot.)")
    unseen_negative: bool = Field(False, description="the release's negatives")
    figure: str | None = Field(None, description="draw the distance histogram here (Fig. 3)")


class PretrainedRun(BaseModel):
    """The pre-trained model evaluated on a test split, no training."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["pretrained"] = "pretrained"
    split: Split


class TrainRun(BaseModel):
    """Train on a split's training sequences, evaluate on its test sequences."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["train"] = "train"
    split: Split
    arch: ArchName = "drow3"
    labels: LabelSource = "pseudo"
    fine_tune: bool = Field(False, description="start from the pre-trained model")
    recipe: Literal["paper", "gentle"] = Field(
        "paper",
        description="paper: the architecture's schedule over the plan's epochs (DROW3: lr "
        "1e-3); gentle: TrainSchedule.gentle_finetune, as the demo's rounds fine-tune",
    )
    loss: ClsLossKind = "bce"
    mixup: bool = False
    corrections: LabelCorrections = LabelCorrections()
    unseen_negative: bool = Field(False, description="the release's negatives")


class OnlineRun(BaseModel):
    """V-D: one pass of online fine-tuning on jrdb-like, AP0.5 along the way."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["online"] = "online"
    order: SampleOrder


RunSpec = Annotated[
    LabelStatsRun | PretrainedRun | TrainRun | OnlineRun, Field(discriminator="kind")
]


def trains(run: RunSpec) -> bool:
    """Whether a run trains, so that its result depends on the training seed."""
    return isinstance(run, TrainRun | OnlineRun)


class Row(BaseModel):
    """One cell group of the paper's tables: a line, for one architecture, and its run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    table: Table
    line: str = Field(description="the table line; DROW3 and DR-SPAAM rows share it")
    label: str
    run: RunSpec

    @property
    def arch(self) -> ArchName:
        return self.run.arch if isinstance(self.run, TrainRun) else "drow3"


NO_FP = LabelCorrections(remove_false_positives=True)
NO_FN = LabelCorrections(remove_false_negatives=True)
NO_FP_FN = LabelCorrections(remove_false_positives=True, remove_false_negatives=True)
ALL_CORRECTIONS = LabelCorrections(
    remove_false_positives=True, remove_false_negatives=True, correct_regression=True
)


def _offline_rows(arch: ArchName, robust_fine_tune: bool) -> list[Row]:
    """Tables II-IV for one architecture; only DROW3 has a pre-trained model to start from."""
    robust_lines = [
        ("bce", "Cross-entropy loss", "bce", False),
        ("bce_mixup", "+ mixup regularization", "bce", True),
        ("huber", "Partially Huberized cross-entropy loss", "huber", False),
        ("huber_mixup", "+ mixup regularization", "huber", True),
    ]
    lines: list[tuple[Table, str, str, dict[str, Any]]] = [
        ("II", "pseudo", "Pseudo-labels", {}),
        ("II", "pseudo_ft", "+ fine-tuning from pre-trained", {"fine_tune": True}),
        ("II", "gt", "Ground truth (paper: 3D annotation)", {"labels": "gt"}),
        ("II", "gt_ft", "+ fine-tuning from pre-trained", {"labels": "gt", "fine_tune": True}),
        ("III", "pseudo", "Pseudo-labels", {}),
        ("III", "no_fp", "... (remove FP)", {"corrections": NO_FP}),
        ("III", "no_fn", "... (remove FN)", {"corrections": NO_FN}),
        ("III", "no_fp_fn", "... (remove FP & FN)", {"corrections": NO_FP_FN}),
        ("III", "all", "... (remove FP & FN, correct reg.)", {"corrections": ALL_CORRECTIONS}),
        (
            "III",
            "all_ft",
            "+ fine-tuning from pre-trained",
            {"corrections": ALL_CORRECTIONS, "fine_tune": True},
        ),
    ]
    lines += [
        ("IV", key, label, {"loss": loss, "mixup": mixup, "fine_tune": robust_fine_tune})
        for key, label, loss, mixup in robust_lines
    ]
    return [
        Row(
            id=f"{table}.{key}.{arch}",
            table=table,
            line=f"{table}.{key}",
            label=label,
            run=TrainRun(split="jrdb", arch=arch, **run),
        )
        for table, key, label, run in lines
        if arch == "drow3" or not run.get("fine_tune")
    ]


# The budget robot's rows fine-tune gently: on a few hundred pseudo-labels of one 90-degree
# view, 225 updates at DROW3's lr 1e-3 unlearn more than they teach, and the last weights of
# a short run vary by seed far more than their average does (README).
GENTLE_BUDGET_RUN = TrainRun(split="budget", fine_tune=True, recipe="gentle", mixup=True)


def recipe_schedule(run: TrainRun) -> TrainSchedule | None:
    """The schedule a row's recipe names; None: the architecture's (the ``paper`` recipe)."""
    return TrainSchedule.gentle_finetune() if run.recipe == "gentle" else None


def _row(table: Table, line: str, label: str, run: RunSpec) -> Row:
    """A row whose table line has one architecture (DROW3)."""
    return Row(id=line, table=table, line=line, label=label, run=run)


def plan_rows(plan: ExperimentPlan) -> list[Row]:
    """Every row of the experiment, in the order they run."""
    rows = [
        _row(
            "I",
            "I.detector",
            "Detector boxes (paper: Faster R-CNN)",
            LabelStatsRun(split="jrdb", figure=FIGURE_DISTANCES),
        ),
        _row(
            "I",
            "I.true_boxes",
            "True boxes (paper: 2D annotations)",
            LabelStatsRun(split="jrdb", truth_boxes=True),
        ),
        _row(
            "I",
            "I.budget",
            "budget-robot, detector boxes, unseen points ignored (ours)",
            LabelStatsRun(split="budget"),
        ),
        _row(
            "I",
            "I.budget_release",
            "budget-robot, detector boxes, unseen points negative (release)",
            LabelStatsRun(split="budget", unseen_negative=True),
        ),
        Row(
            id="II.pretrained.drow3",
            table="II",
            line="II.pretrained",
            label="Pre-trained on drow-like",
            run=PretrainedRun(split="jrdb"),
        ),
    ]
    rows += _offline_rows("drow3", robust_fine_tune=plan.robust_init == "pretrained")
    if plan.dr_spaam_epochs is not None:
        rows += _offline_rows("dr_spaam", robust_fine_tune=False)
    rows += [
        _row("V-D", "V-D.shuffle", "shuffled over the whole split", OnlineRun(order="shuffle")),
        _row("V-D", "V-D.sequence", "shuffled within each sequence", OnlineRun(order="sequence")),
        _row(
            "budget", "budget.pretrained", "Pre-trained on drow-like", PretrainedRun(split="budget")
        ),
        _row(
            "budget",
            "budget.pseudo_ft_lr1e-3",
            "Fine-tuned on pseudo-labels with DROW3's lr 1e-3 (the tables above)",
            TrainRun(split="budget", fine_tune=True),
        ),
        _row(
            "budget",
            "budget.pseudo_ft",
            "Fine-tuned on pseudo-labels, unseen points ignored (ours)",
            GENTLE_BUDGET_RUN,
        ),
        _row(
            "budget",
            "budget.pseudo_ft_release",
            "Fine-tuned on pseudo-labels, unseen points negative (release)",
            GENTLE_BUDGET_RUN.model_copy(update={"unseen_negative": True}),
        ),
        _row(
            "budget",
            "budget.gt_ft",
            "Fine-tuned on ground truth (upper bound)",
            GENTLE_BUDGET_RUN.model_copy(update={"labels": "gt"}),
        ),
    ]
    return rows


def split_data(plan: ExperimentPlan, split: Split) -> SplitData:
    return plan.jrdb if split == "jrdb" else plan.budget


# ---------------------------------------------------------------- running


@dataclass(frozen=True)
class RowResult:
    """What one row's run gave: metrics (percent), timings and where the run lives."""

    row: Row
    key: str
    metrics: dict[str, Any]
    wall_s: dict[str, float]
    directory: Path
    cached: bool
    seed: int  # the training seed (of the experiment, for a row that does not train)


def snapshot_model(model: torch.nn.Module, manifest: Manifest) -> LoadedModel:
    """A CPU copy of a network in training for the fast inference path (``manifest`` says
    how it is fed)."""
    network = copy.deepcopy(model).cpu().eval()
    dtype = inference_dtype("auto", torch.device("cpu"))
    runner = None if dtype is None else fast_runner(network, dtype)
    return loaded_model(network, manifest, version="snapshot", runner=runner)


def evaluate_model(model: LoadedModel, files: Sequence[Path]) -> dict[str, Any]:
    """AP0.3, AP0.5, peak F1, EER (percent) and AP0.5 by distance, as ``rangeteach eval``
    computes them: on the CPU, as the edge runs the model, whatever device trained it."""
    curves, bands, frames = evaluate_files(model, files)
    return {"frames": frames, **summary(curves, bands)}


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()


class Experiment:
    """One experiment directory: its data, its runs and their cached results.

    Data are simulated, and the pre-trained model trained, only when a row needs them.
    """

    def __init__(
        self,
        plan: ExperimentPlan,
        out: Path,
        *,
        pretrained: Path | None = None,
        device: str = "cpu",
        seed: int = 1,
        progress: bool = True,
    ) -> None:
        self.plan = plan
        self.out = out
        self.device = device
        self.seed = seed
        self.progress = progress
        self._given = pretrained
        self._given_sha256 = None if pretrained is None else load_weights(pretrained)[1].sha256
        self._recordings: dict[Data, list[Recording]] = {}
        self.stages: dict[str, float] = {}  # wall time of shared stages in this invocation

    # ------------------------------------------------------------ data and pre-training

    def simulated(self, spec: Data) -> bool:
        """Whether a simulated split's files are all there (a dataset's: False, it is read)."""
        return isinstance(spec, DataSpec) and all(f.exists() for f in spec.files(self.out / "data"))

    def data_files(self, spec: DataSpec) -> list[Path]:
        """The split's MCAP files, simulated first if any is missing."""
        files = spec.files(self.out / "data")
        if not self.simulated(spec):
            started = time.perf_counter()
            stats = run_config(spec.sim_config(self.out / "data"))
            stats_path = spec.directory(self.out / "data") / DATA_STATS_FILE
            replace_file(stats_path, json.dumps(stats.summary()).encode())
            self._add_stage("data", time.perf_counter() - started)
        return files

    def data_stats(self, spec: Data) -> dict[str, Any] | None:
        """The simulator's statistics of a split, once simulated (None for real data)."""
        if isinstance(spec, DatasetSpec):
            return None
        path = spec.directory(self.out / "data") / DATA_STATS_FILE
        return json.loads(path.read_text()) if path.exists() else None

    def recordings(self, spec: Data) -> list[Recording]:
        if spec not in self._recordings:
            self._recordings[spec] = (
                load_recordings(spec)
                if isinstance(spec, DatasetSpec)
                else [load_recording(f) for f in self.data_files(spec)]
            )
        return self._recordings[spec]

    def evaluate(
        self, model: LoadedModel, spec: Data, *, sequences: int | None = None
    ) -> dict[str, Any]:
        """``evaluate_model`` on a test split's first ``sequences`` sequences (all: None)."""
        if isinstance(spec, DataSpec):
            return evaluate_model(model, self.data_files(spec)[:sequences])
        streams = [r.frames for r in self.recordings(spec)[:sequences]]
        curves, bands, frames = evaluate_streams(model, streams)
        return {"frames": frames, **summary(curves, bands)}

    def lidar(self, spec: Data) -> LidarSpec:
        """The scanner of a split's recordings."""
        if isinstance(spec, DataSpec):
            return preset(spec.preset).rig.lidar
        return self.recordings(spec)[0].rig.lidar

    @property
    def pretrains(self) -> bool:
        """Whether this experiment trains its own pre-trained model."""
        return self._given is None

    def pretraining_pending(self) -> bool:
        return self.pretrains and not (self._pretrain_directory() / RESULT_FILE).exists()

    def pretrained_identity(self) -> str:
        """The pre-trained weights' sha256, or the key of the run that makes them."""
        return self._given_sha256 or f"pretrain:{self._pretrain_key()}"

    def pretrained_path(self) -> Path | None:
        """Where the pre-trained weights are, None while they are still to be trained."""
        if self._given is not None:
            return self._given
        return None if self.pretraining_pending() else self._pretrain_directory() / MODEL_DIR

    def pretrained_model(self) -> Path:
        """The pre-trained weights directory; trained on drow-like truth if none was given."""
        return self._given or self._pretrain()

    def _pretrain_key(self) -> str:
        plan = self.plan
        return _digest(
            {
                "format": CACHE_FORMAT,
                "data": plan.pretrain_data.model_dump(mode="json"),
                "epochs": plan.pretrain_epochs,
                "cutouts_per_scan": plan.pretrain_cutouts_per_scan,
                "max_steps": plan.max_steps,
                "seed": self.seed,
            }
        )

    def _pretrain_directory(self) -> Path:
        return self.out / "runs" / f"pretrain-{self._pretrain_key()[:16]}"

    def _pretrain(self) -> Path:
        directory = self._pretrain_directory()
        model_dir = directory / MODEL_DIR
        if (directory / RESULT_FILE).exists():
            return model_dir
        log.info("pre-training DROW3 on drow-like ground truth (no --pretrained given)")
        started = time.perf_counter()
        config = TrainConfig(
            labels="gt",
            epochs=self.plan.pretrain_epochs,
            max_steps=self.plan.max_steps,
            cutouts_per_scan=self.plan.pretrain_cutouts_per_scan,
            seed=self.seed,
            device=self.device,
            out=directory,
        )
        result = train(config, self.recordings(self.plan.pretrain_data), progress=self.progress)
        seconds = time.perf_counter() - started
        self._add_stage("pretraining", seconds)
        _write_json(directory / RESULT_FILE, {"sha256": result.manifest.sha256, "wall_s": seconds})
        return model_dir

    def _add_stage(self, stage: str, seconds: float) -> None:
        self.stages[stage] = self.stages.get(stage, 0.0) + seconds

    # ------------------------------------------------------------ rows

    def cache_key(self, run: RunSpec) -> str:
        """sha256 of everything that decides the run's result."""
        plan = self.plan
        fields = run.model_dump(mode="json")
        if isinstance(run, TrainRun):
            schedule = recipe_schedule(run)
            if schedule is None:
                del fields["recipe"]  # as before the field existed: those runs stay cached
            else:  # a named recipe is the schedule it names now
                fields["schedule"] = schedule.model_dump(mode="json")
        inputs: dict[str, Any] = {"format": CACHE_FORMAT, "run": fields}
        if isinstance(run, OnlineRun):
            inputs["data"] = plan.jrdb.model_dump(mode="json")
            inputs["online"] = plan.model_dump(
                mode="json",
                include={
                    "online_updates",
                    "online_eval_at",
                    "online_test_sequences",
                    "cutouts_per_scan",
                },
            )
        else:
            inputs["data"] = split_data(plan, run.split).model_dump(mode="json")
        if isinstance(run, TrainRun):
            inputs["budget"] = plan.model_dump(
                mode="json", include={"epochs", "dr_spaam_epochs", "max_steps", "cutouts_per_scan"}
            )
        if trains(run):
            inputs["seed"] = self.seed
        if isinstance(run, PretrainedRun | OnlineRun) or (
            isinstance(run, TrainRun) and run.fine_tune
        ):
            inputs["pretrained"] = self.pretrained_identity()
        return _digest(inputs)

    def run_directory(self, run: RunSpec) -> Path:
        return self.out / "runs" / f"{run.kind}-{self.cache_key(run)[:16]}"

    def cached(self, row: Row) -> RowResult | None:
        """The row's result from an earlier invocation, if its run finished."""
        directory = self.run_directory(row.run)
        path = directory / RESULT_FILE
        if not path.exists():
            return None
        stored = json.loads(path.read_text())
        if stored.get("key") != self.cache_key(row.run):
            return None
        metrics, wall_s = stored["metrics"], stored["wall_s"]
        return RowResult(row, stored["key"], metrics, wall_s, directory, True, self.seed)

    def run(self, row: Row) -> RowResult:
        """The row's result: cached, or computed and cached."""
        found = self.cached(row)
        if found is not None:
            log.info("%s: cached in %s", row.id, found.directory)
            return found
        directory = self.run_directory(row.run)
        directory.mkdir(parents=True, exist_ok=True)
        log.info("%s: %s -> %s", row.id, row.run.model_dump_json(), directory)
        metrics, wall = self._compute(row.run, directory)
        key = self.cache_key(row.run)
        stored = {"key": key, "run": row.run.model_dump(mode="json"), "metrics": metrics}
        _write_json(directory / RESULT_FILE, {**stored, "wall_s": wall})
        return RowResult(row, key, metrics, wall, directory, False, self.seed)

    def _compute(self, run: RunSpec, directory: Path) -> tuple[dict[str, Any], dict[str, float]]:
        started = time.perf_counter()
        if isinstance(run, LabelStatsRun):
            return self._label_stats(run), {"total": time.perf_counter() - started}
        if isinstance(run, PretrainedRun):
            model = load_model(self.pretrained_model())
            metrics = self.evaluate(model, split_data(self.plan, run.split).test)
            return metrics, {"eval": time.perf_counter() - started}
        if isinstance(run, TrainRun):
            return self._train_and_evaluate(run, directory)
        return self._online(run, directory)

    def _label_stats(self, run: LabelStatsRun) -> dict[str, Any]:
        recordings = self.recordings(split_data(self.plan, run.split).train)
        params = PseudoLabelParams(unseen_negative=run.unseen_negative)
        stats = label_stats(recordings, truth_boxes=run.truth_boxes, label_params=params)
        if run.figure is not None:
            title = f"distance distribution, {run.split} training split ({stats.frames} frames)"
            plot_distances(stats, self.out / run.figure, title=title)
        return dict(stats.summary())

    def train_config(self, run: TrainRun, directory: Path) -> TrainConfig:
        """The training run of a row (the pre-trained model is made if it is needed)."""
        plan = self.plan
        drow3 = run.arch == "drow3"
        lidar = self.lidar(split_data(plan, run.split).train)
        panoramic = StreamKey(lidar.beams, lidar.angle_min, lidar.angle_increment).is_full_circle
        return TrainConfig(
            arch=release_arch(run.arch, panoramic),
            labels=run.labels,
            loss=run.loss,
            mixup=run.mixup,
            schedule=recipe_schedule(run),
            init=self.pretrained_model() if run.fine_tune else None,
            seed=self.seed,
            device=self.device,
            epochs=plan.epochs if drow3 else plan.dr_spaam_epochs,
            max_steps=plan.max_steps,
            cutouts_per_scan=plan.cutouts_per_scan if drow3 else None,
            pseudo_labels=PseudoLabelParams(unseen_negative=run.unseen_negative),
            corrections=run.corrections,
            out=directory,
        )

    def _train_and_evaluate(
        self, run: TrainRun, directory: Path
    ) -> tuple[dict[str, Any], dict[str, float]]:
        split = split_data(self.plan, run.split)
        config = self.train_config(run, directory)
        started = time.perf_counter()
        result = train(config, self.recordings(split.train), progress=self.progress)
        trained = time.perf_counter()
        model = load_model(result.model_dir)
        metrics = self.evaluate(model, split.test)
        metrics["steps"] = result.manifest.training["steps"]
        wall = {"train": trained - started, "eval": time.perf_counter() - trained}
        return metrics, wall

    def _online(self, run: OnlineRun, directory: Path) -> tuple[dict[str, Any], dict[str, float]]:
        """AP after each of ``online_eval_at`` updates of one online fine-tuning pass."""
        plan = self.plan
        init = self.pretrained_model()
        manifest = load_weights(init)[1]
        test, sequences = plan.jrdb.test, plan.online_test_sequences
        # The curve needs the whole pass in this process: never resume half of one.
        (directory / RESUME_FILE).unlink(missing_ok=True)
        started = time.perf_counter()
        curve = [{"updates": 0, **self.evaluate(load_model(init), test, sequences=sequences)}]
        eval_s = time.perf_counter() - started

        def on_step(updates: int, model: torch.nn.Module) -> None:
            nonlocal eval_s
            if updates in plan.online_eval_at:
                t = time.perf_counter()
                metrics = self.evaluate(snapshot_model(model, manifest), test, sequences=sequences)
                curve.append({"updates": updates, **metrics})
                eval_s += time.perf_counter() - t

        config = TrainConfig(
            schedule=TrainSchedule.online_finetune(),
            labels="pseudo",
            init=init,
            order=run.order,
            seed=self.seed,
            device=self.device,
            max_steps=plan.online_updates,
            cutouts_per_scan=plan.cutouts_per_scan,
            checkpoint_every=plan.online_updates,
            out=directory,
        )
        train(config, self.recordings(plan.jrdb.train), progress=self.progress, on_step=on_step)
        total = time.perf_counter() - started
        return {"curve": curve}, {"train": total - eval_s, "eval": eval_s}

    def run_rows(
        self,
        rows: Sequence[Row],
        *,
        only: Sequence[str] | None = None,
        on_result: Callable[[RowResult], None] | None = None,
    ) -> list[RowResult | None]:
        """Each row's result, in order; rows outside ``only`` just reuse the cache (or None)."""
        check_row_ids(rows, only or ())
        results: list[RowResult | None] = []
        for row in rows:
            result = self.run(row) if only is None or row.id in only else self.cached(row)
            results.append(result)
            if result is not None and on_result is not None:
                on_result(result)
        return results


def check_row_ids(rows: Sequence[Row], ids: Sequence[str]) -> None:
    """ValueError naming the ids that are no row's."""
    unknown = set(ids) - {r.id for r in rows}
    if unknown:
        raise ValueError(f"no such rows: {sorted(unknown)}; rows: {[r.id for r in rows]}")


def _write_json(path: Path, value: Any) -> None:
    replace_file(path, json.dumps(value, indent=2).encode())
