"""Training a detector (SPEC 6), one loop to read top to bottom: ``train``.

Randomness: numpy draws come from generators seeded by (seed, epoch) for the sample order
(``epoch_batches``: shuffled over all the data, or within each recording as a robot
fine-tuning on what it just recorded would) and by (seed, step) for sampling, augmentation
and mixup, so a resumed run draws exactly what the uninterrupted run would, with no numpy
state to carry. Torch draws the initial weights and dropout masks from its default
generator (dropout takes no generator argument): it is seeded once per process and its
state travels in the resume file. A DDP run (``trainer.parallel``) draws the same numpy
streams in every process; its processes other than rank 0 draw dropout masks of their own.

The resume file (``resume.safetensors`` in the output directory) holds the model and
optimizer tensors and torch's generator state as safetensors, and everything else (step,
optimizer hyper-parameters, a fingerprint of the run) as JSON in the file's metadata:
nothing is pickled, so a resume file from anywhere cannot run code. It is replaced
atomically every ``checkpoint_every`` steps and at the end.

Final weights go to ``out/model`` in the project format (``common.perception.weights``), with the
training data, labels, seeds and command line in the manifest and, given validation data,
AP0.3/AP0.5 measured through the detector facade as the edge will run the model.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from safetensors import safe_open
from safetensors.torch import save as safetensors_save
from tqdm import tqdm

from common.atomicfile import replace_file
from common.data.frame import GroundTruth
from common.perception.cutout import CutoutParams
from common.perception.detector import Detector, Precision, load_model, prepare_model
from common.perception.evaluation import ap_report
from common.perception.models import ArchConfig
from common.perception.models.checkpoints import ArchName, DRSPAAMParams
from common.perception.pseudo_labels import PseudoLabelParams
from common.perception.weights import (
    BeamOrder,
    Manifest,
    ModelInfo,
    ScanGeometry,
    load_weights,
    parse_manifest,
    read_manifest,
    save_weights,
    weights_to_bytes,
)
from trainer.averaging import WeightAverage
from trainer.corrections import LabelCorrections
from trainer.dataset import (
    LabelSource,
    Recording,
    SampleConfig,
    Stream,
    TrainingSet,
    prepare_stream,
)
from trainer.distillation import DistillConfig, teacher_outputs
from trainer.losses import ClsLossKind, cls_loss, detection_loss
from trainer.mixup import MixupConfig, TrainBatch, mixup_step
from trainer.parallel import Replica, local_batchnorm
from trainer.propagation import PropagationParams
from trainer.schedule import TrainSchedule, fractional_epoch, make_optimizer, set_learning_rate

log = logging.getLogger("rangeteach.train")

RESUME_FILE = "resume.safetensors"
MODEL_DIR = "model"
RESUME_FORMAT = 1
# Streams of the numpy seed sequence, one per purpose, so order and sampling never overlap.
SHUFFLE_STREAM = 0
STEP_STREAM = 1
# Config fields that do not change what a step computes: a resume may differ in them.
# The teacher enters by its weights' sha256, not its path.
RESUMABLE_CHANGES = {"out", "max_steps", "checkpoint_every", "device", "data", "val", "teacher"}

SampleOrder = Literal["shuffle", "sequence"]
# Called after every update with the number of updates done and the model (training mode).
StepCallback = Callable[[int, torch.nn.Module], None]
# Called after every update with the number of updates done and the number planned.
ProgressCallback = Callable[[int, int], None]


class TrainConfig(BaseModel):
    """One training run; ``None`` fields take the architecture's recipe (TrainSchedule)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    arch: ArchConfig = ArchConfig.of("drow3")
    labels: LabelSource = "gt"
    loss: ClsLossKind | None = Field(None, description="overrides the schedule's cls loss")
    mixup: bool | None = Field(None, description="overrides the schedule's mixup")
    schedule: TrainSchedule | None = None
    init: Path | None = Field(None, description="weights directory to start from")
    teacher: Path | None = Field(
        None, description="weights directory of a teacher to distil (trainer.distillation)"
    )
    distill: DistillConfig = DistillConfig()
    teacher_precision: Precision = Field("auto", description="how the teacher runs")
    seed: int = Field(0, ge=0)
    device: str = "cpu"
    epochs: int | None = Field(None, gt=0, description="stretches the schedule to this")
    max_steps: int | None = Field(None, gt=0, description="stop early (the schedule runs on)")
    cutouts_per_scan: int | None = Field(None, gt=0, description="see trainer.dataset")
    flip: bool = False
    order: SampleOrder = Field(
        "shuffle", description="shuffle over all data, or within each recording in turn"
    )
    pseudo_labels: PseudoLabelParams = PseudoLabelParams()
    corrections: LabelCorrections = Field(
        LabelCorrections(), description="pseudo-label errors corrected from the truth (ablation)"
    )
    propagate: bool = Field(
        False, description="tracks carry camera-confirmed people out of view (trainer.propagation)"
    )
    propagation: PropagationParams = PropagationParams()
    beam_order: BeamOrder = "cw"
    scan_geometry: ScanGeometry | None = Field(
        None, description="the one LiDAR the data (and the model) is for; None: not tied to one"
    )
    checkpoint_every: int = Field(500, gt=0, description="steps between resume files")
    out: Path = Path("out/train")
    data: tuple[Path, ...] = ()
    val: tuple[Path, ...] = ()

    @model_validator(mode="after")
    def _sampling_fits_arch(self) -> TrainConfig:
        if self.cutouts_per_scan is not None and isinstance(self.arch.root, DRSPAAMParams):
            raise ValueError("cutouts_per_scan needs DROW3: DR-SPAAM attends to neighbours")
        return self


def release_arch(name: ArchName, panoramic: bool) -> ArchConfig:
    """The release's arguments for data like these (SPEC 3: attention window 17 on
    360-degree scans, wrapping at the seam; 11 otherwise); the student's defaults."""
    if name in ("drow3", "student"):
        return ArchConfig.of(name)
    return ArchConfig.of("dr_spaam", window_size=17 if panoramic else 11, panoramic_scan=panoramic)


def resolve_schedule(config: TrainConfig) -> TrainSchedule:
    """The recipe with the config's overrides; ``epochs`` keeps the decay's share of it."""
    arch = config.arch.name
    base = config.schedule or (
        TrainSchedule.dr_spaam() if arch == "dr_spaam" else TrainSchedule.drow3()
    )
    updates: dict[str, Any] = {}
    if config.loss is not None:
        updates["cls_loss"] = config.loss
    if config.mixup is not None:
        updates["mixup"] = MixupConfig() if config.mixup else None
    if config.epochs is not None:
        updates["epochs"] = config.epochs
        updates["decay_start_epoch"] = base.decay_start_epoch * config.epochs / base.epochs
    return TrainSchedule.model_validate({**base.model_dump(), **updates})


def sample_config(config: TrainConfig, schedule: TrainSchedule) -> SampleConfig:
    return SampleConfig(
        network_input=config.arch.network_input,
        labels=config.labels,
        beam_order=config.beam_order,
        num_scans=schedule.num_scans,
        crop_points=schedule.crop_points,
        cutouts_per_scan=config.cutouts_per_scan,
        flip=config.flip,
        pseudo_labels=config.pseudo_labels,
        corrections=config.corrections,
        propagate=config.propagate,
        propagation=config.propagation,
    )


def initial_model(config: TrainConfig) -> tuple[torch.nn.Module, str | None]:
    """A fresh network (drawing from torch's generator) or the init weights, and the
    parent's sha256."""
    if config.init is None:
        return config.arch.build(), None
    network, manifest = load_weights(config.init)
    if manifest.arch != config.arch:
        raise ValueError(
            f"{config.init} is {manifest.arch.model_dump()}, not {config.arch.model_dump()}"
        )
    if manifest.cutout != CutoutParams():
        raise ValueError(f"{config.init} takes other cutouts than the release's: {manifest.cutout}")
    if manifest.beam_order != config.beam_order:
        raise ValueError(
            f"{config.init} was trained on {manifest.beam_order!r} beams, this run feeds "
            f"{config.beam_order!r}"
        )
    check_model_lidar(config.init, manifest, config.scan_geometry)
    return network, manifest.sha256


def check_model_lidar(directory: Path, manifest: Manifest, run_for: ScanGeometry | None) -> None:
    """ValueError if the model in ``directory`` is for another LiDAR than the run's (None,
    or a model not tied to one: any)."""
    trained_for = manifest.scan_geometry
    if trained_for is not None and run_for is not None and not trained_for.fits(run_for):
        raise ValueError(
            f"{directory} is for another LiDAR ({trained_for.describe()}) than this run "
            f"({run_for.describe()})"
        )


def teacher_of(config: TrainConfig) -> Manifest | None:
    """The teacher's manifest (None without one); ValueError for a teacher of another
    LiDAR than the run's."""
    if config.teacher is None:
        return None
    manifest = read_manifest(config.teacher)  # the weights are read, and verified, to run it
    check_model_lidar(config.teacher, manifest, config.scan_geometry)
    return manifest


def training_streams(
    config: TrainConfig,
    samples: SampleConfig,
    data: Sequence[Recording],
    teacher: Manifest | None,
    *,
    progress: bool = False,
) -> list[Stream]:
    """Every recording's targets; with a teacher, its outputs on every frame joined in
    (``progress``: a bar over the teacher's frames)."""
    if config.teacher is None or teacher is None:
        return [prepare_stream(r, samples) for r in data]
    model = load_model(
        config.teacher,
        expected_sha256=teacher.sha256,
        precision=config.teacher_precision,
        device=config.device,
    )
    log.info("distilling %s (sha256 %s)", config.teacher, teacher.sha256[:12])
    return [
        prepare_stream(
            r,
            samples,
            teacher_outputs(
                model,
                tqdm(r.frames, desc=f"teacher on {r.name}", disable=not progress, leave=False),
                config.beam_order,
                device=config.device,
            ),
            config.distill,
        )
        for r in data
    ]


def check_lidar(data: Sequence[Recording], geometry: ScanGeometry | None) -> None:
    """ValueError naming the recordings of another LiDAR than ``geometry`` (None: any)."""
    if geometry is None:
        return
    others = [r.name for r in data if not geometry.fits(r.rig.lidar)]
    if others:
        raise ValueError(
            f"{len(others)} recordings are not of the run's LiDAR ({geometry.describe()}): "
            f"{', '.join(others[:5])}"
        )


def epoch_order(seed: int, epoch: int, size: int) -> np.ndarray:
    """The sample order (size,) of one epoch."""
    return np.random.default_rng((seed, SHUFFLE_STREAM, epoch)).permutation(size)


def epoch_batches(
    order: SampleOrder, seed: int, epoch: int, streams: np.ndarray, batch_size: int
) -> list[np.ndarray]:
    """The batches of one epoch over samples whose streams are ``streams`` (S,).

    "shuffle": one permutation of all samples cut into batches. "sequence": the streams one
    after another in their given order, each shuffled within itself and cut into its own
    batches, so no batch mixes streams (the paper's V-D: a robot in a new place).
    """
    permutation = epoch_order(seed, epoch, len(streams))  # (S,)
    if order == "shuffle":
        return [permutation[i : i + batch_size] for i in range(0, len(permutation), batch_size)]
    # A stable sort of a permutation by stream: each stream's samples in random order.
    grouped = permutation[np.argsort(streams[permutation], kind="stable")]
    runs = np.split(grouped, np.flatnonzero(np.diff(streams[grouped])) + 1)
    return [run[i : i + batch_size] for run in runs for i in range(0, len(run), batch_size)]


def step_generator(seed: int, step: int) -> np.random.Generator:
    """The generator of one step's sampling, augmentation and mixup."""
    return np.random.default_rng((seed, STEP_STREAM, step))


class StepLosses(NamedTuple):
    total: torch.Tensor  # () reg + cls on the clean batch, detached
    cls: torch.Tensor  # ()
    reg: torch.Tensor  # ()


def train_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TrainBatch,
    lr: float,
    schedule: TrainSchedule,
    rng: np.random.Generator,
    replica: Replica | None = None,
) -> StepLosses:
    """One iteration at learning rate lr: forward, loss, backward, update (two updates with
    mixup). Everything it depends on is an argument, bar torch's dropout generator. With a
    ``replica`` of a DDP run, ``model`` is the DDP network and ``batch`` the whole batch,
    of which this process runs its rows; the losses are the whole batch's."""
    replica = replica or Replica()
    set_learning_rate(optimizer, lr)
    if schedule.mixup is not None:
        cls_fn = partial(
            cls_loss, kind=schedule.cls_loss, tau=schedule.huber_tau, mean=replica.masked_mean
        )
        mixed = mixup_step(model, batch, optimizer, cls_fn, rng, schedule.mixup, replica)
        parts = torch.stack([mixed.reg + mixed.cls, mixed.cls, mixed.reg])
        return StepLosses(*replica.average(parts))
    clean = replica.take(batch)
    output = model(clean.cutouts)
    loss = detection_loss(
        output.cls_logits,
        output.reg,
        clean.cls_target,
        clean.reg_target,
        schedule.cls_loss,
        schedule.huber_tau,
        soft_target=clean.soft_target,
        mean=replica.masked_mean,
    )
    optimizer.zero_grad(set_to_none=True)
    torch.autograd.backward(loss.total)
    optimizer.step()
    parts = torch.stack([loss.total.detach(), loss.cls.detach(), loss.reg.detach()])
    return StepLosses(*replica.average(parts))


class StepLog(NamedTuple):
    step: int
    lr: float
    loss: float
    cls: float
    reg: float


@dataclass(frozen=True)
class TrainResult:
    manifest: Manifest
    model_dir: Path
    first_step: int  # 0, or where a resume file let this call start
    history: list[StepLog]  # the steps this call ran


def hold_batchnorm(model: torch.nn.Module) -> None:
    """Put ``model``'s batch norms in eval mode (in place): they normalise with the running
    statistics they came with and leave them as they are, while the rest trains."""
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.eval()


def train(
    config: TrainConfig,
    data: Sequence[Recording],
    val: Sequence[Recording] = (),
    *,
    command: str = "",
    progress: bool = True,
    on_step: StepCallback | None = None,
    on_progress: ProgressCallback | None = None,
    replica: Replica | None = None,
) -> TrainResult:
    """Train on ``data``, resuming from ``config.out`` when it holds this run's resume file.

    ``on_step`` sees the model after every update (to evaluate it as it learns; copy the
    model before changing it); ``on_progress`` gets (updates done, updates planned).
    ``replica``: this process's part of a DDP run (``trainer.parallel``; every process
    calls ``train`` with the same arguments). Rank 0 alone writes the resume file and the
    weights, validates and shows progress; every rank returns the written weights' manifest.
    """
    replica = replica or Replica()
    check_lidar(data, config.scan_geometry)
    schedule = resolve_schedule(config)
    samples = sample_config(config, schedule)
    teacher = teacher_of(config)
    prepared = training_streams(config, samples, data, teacher, progress=progress)
    dataset = TrainingSet(prepared, samples)
    device = torch.device(config.device)
    log.info("training on %d samples: %s", len(dataset), json.dumps(dataset.summary()))

    torch.manual_seed(config.seed)
    model, parent = initial_model(config)
    model.to(device).train()
    optimizer = make_optimizer(model.parameters(), schedule.lr0)

    streams = dataset.sample_streams()  # (S,)
    batches_per_epoch = len(
        epoch_batches(config.order, config.seed, 0, streams, schedule.batch_size)
    )
    total_steps = schedule.epochs * batches_per_epoch
    last_step = min(total_steps, config.max_steps or total_steps)
    resume_path = config.out / RESUME_FILE
    fingerprint = run_fingerprint(config, dataset, teacher.sha256 if teacher else None)
    first_step = 0
    average = (
        None if schedule.weight_average is None else WeightAverage(model, schedule.weight_average)
    )
    if resume_path.exists():
        first_step = load_resume(resume_path, model, optimizer, fingerprint, average)
        log.info("resuming at step %d from %s", first_step, resume_path)
    network = replica.wrap(model, device)  # (B, N, T, L) rows of this process -> outputs
    if schedule.freeze_batchnorm:
        hold_batchnorm(model)
    replica.seed_dropout(config.seed, first_step)

    history: list[StepLog] = []
    bar = tqdm(
        range(first_step, last_step),
        initial=first_step,
        total=last_step,
        disable=not progress or not replica.leads,
    )
    for step in bar:
        epoch, batch_index = divmod(step, batches_per_epoch)
        lr = schedule.learning_rate(fractional_epoch(epoch, batch_index, batches_per_epoch))
        rng = step_generator(config.seed, step)
        indices = epoch_batches(config.order, config.seed, epoch, streams, schedule.batch_size)
        batch = dataset.batch(indices[batch_index], rng, device)  # the whole batch, every rank
        losses = train_step(network, optimizer, batch, lr, schedule, rng, replica)
        if average is not None:
            average.update(model)

        record = StepLog(step, lr, *(float(x) for x in losses))
        history.append(record)
        bar.set_postfix(loss=f"{record.loss:.4f}", lr=f"{lr:.2e}", epoch=epoch)
        checkpoint = (step + 1) % config.checkpoint_every == 0 or step + 1 == last_step
        if checkpoint and replica.leads:
            save_resume(
                resume_path,
                model,
                optimizer,
                step + 1,
                fingerprint,
                cuda=device.type == "cuda",
                average=average,
            )
        if on_step is not None:
            on_step(step + 1, model)
        if on_progress is not None:
            on_progress(step + 1, last_step)
    bar.close()
    if average is not None:
        average.load_into(model)  # the run's weights are the average
    local_batchnorm(model)

    model_dir = config.out / MODEL_DIR
    if replica.leads:
        info = model_info(config, schedule, dataset, parent, last_step, command, val, teacher)
        if val:
            metrics = validation_metrics(model, info, val, device)
            info = info.model_copy(update={"metrics": metrics})
        manifest = save_weights(model_dir, model, info, overwrite=True)
        log.info("wrote %s (sha256 %s) %s", model_dir, manifest.sha256[:12], manifest.metrics)
    replica.barrier()
    if not replica.leads:
        manifest = read_manifest(model_dir)
    return TrainResult(manifest, model_dir, first_step, history)


# ---------------------------------------------------------------- manifest and validation


def model_info(
    config: TrainConfig,
    schedule: TrainSchedule,
    dataset: TrainingSet,
    parent: str | None,
    steps: int,
    command: str,
    val: Sequence[Recording],
    teacher: Manifest | None = None,
) -> ModelInfo:
    """What the manifest says about the run: enough to repeat it (the teacher by its
    weights' sha256, architecture and own parent)."""
    training = {
        "data": dataset.summary(),
        "labels": config.labels,
        "seed": config.seed,
        "steps": steps,
        "schedule": schedule.model_dump(mode="json"),
        "cutouts_per_scan": config.cutouts_per_scan,
        "flip": config.flip,
        "order": config.order,
        "pseudo_labels": config.pseudo_labels.model_dump(mode="json"),
        "corrections": config.corrections.model_dump(mode="json"),
        "propagation": config.propagation.model_dump(mode="json") if config.propagate else None,
        "init": None if config.init is None else str(config.init),
        "val": [r.name for r in val],
        "command": command,
    }
    if teacher is not None:
        training["teacher"] = {
            "path": str(config.teacher),
            "sha256": teacher.sha256,
            "arch": teacher.arch.model_dump(mode="json"),
            "parent": teacher.parent,
            "distill": config.distill.model_dump(mode="json"),
            "precision": config.teacher_precision,
        }
    return ModelInfo(
        arch=config.arch,
        cutout=dataset.config.cutout,
        num_scans=schedule.num_scans,
        beam_order=config.beam_order,
        scan_geometry=config.scan_geometry,
        training=json.loads(json.dumps(training)),
        parent=parent,
    )


def validation_metrics(
    model: torch.nn.Module,
    info: ModelInfo,
    recordings: Sequence[Recording],
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """AP0.3, AP0.5, peak F1 and EER of ``model`` as the edge would run it (a copy through
    the project format and the detector facade, a fresh detector per recording, a keyframe
    seen after its history)."""
    manifest = parse_manifest(weights_to_bytes(model, info).manifest)
    # The fast path the edge runs: validation is ~6x cheaper and measures what deploys.
    loaded = prepare_model(copy.deepcopy(model), manifest, version="validation", device=device)
    detections: list[tuple[np.ndarray, np.ndarray]] = []
    truths: list[GroundTruth] = []
    for recording in recordings:
        detector = Detector(loaded, device=device)
        for frame in recording.frames:
            found = detector.detect_frame(frame)
            if frame.truth is not None:
                detections.append((found.xy, found.scores))
                truths.append(frame.truth)
    if not truths:
        raise ValueError("no validation frame has ground truth")
    report = ap_report(detections, truths)
    return {key: value for key, value in report.items() if math.isfinite(value)}


# ---------------------------------------------------------------- resume files


def run_fingerprint(
    config: TrainConfig, dataset: TrainingSet, teacher_sha256: str | None = None
) -> str:
    """sha256 of what decides every step: the config (bar RESUMABLE_CHANGES), the data and
    the teacher's weights."""
    identity = {
        "config": config.model_dump(mode="json", exclude=RESUMABLE_CHANGES),
        "data": dataset.summary(),
        "teacher": teacher_sha256,
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def save_resume(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    fingerprint: str,
    *,
    cuda: bool = False,
    average: WeightAverage | None = None,
) -> None:
    """Write the resume file atomically: a crash leaves the previous one intact."""
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if average is not None:
        tensors.update(average.tensors())
    optim = optimizer.state_dict()
    scalars: dict[str, dict[str, Any]] = {}
    for param, state in optim["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer/{param}/{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(param), {})[name] = value
    tensors["rng/torch"] = torch.get_rng_state()
    if cuda:
        for i, state in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda/{i}"] = state
    meta = {
        "format": RESUME_FORMAT,
        "step": step,
        "fingerprint": fingerprint,
        "param_groups": optim["param_groups"],
        "optimizer_scalars": scalars,
    }
    data = safetensors_save(tensors, metadata={"resume": json.dumps(meta)})
    replace_file(path, data)


def load_resume(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    fingerprint: str,
    average: WeightAverage | None = None,
) -> int:
    """Restore model, optimizer, the weight average and torch's generators from a resume
    file; its step."""
    with safe_open(str(path), framework="pt", device="cpu") as f:
        meta = json.loads((f.metadata() or {}).get("resume", "{}"))
        tensors = {key: f.get_tensor(key) for key in f.keys()}  # noqa: SIM118 (not a dict)
    if meta.get("format") != RESUME_FORMAT:
        raise ValueError(f"{path} is not a resume file this version reads")
    if meta["fingerprint"] != fingerprint:
        raise ValueError(
            f"{path} belongs to another run (config or data differ): delete it or train into "
            "another output directory"
        )
    model.load_state_dict(_with_prefix(tensors, "model/"), strict=True)
    if average is not None:
        average.restore(tensors)
    state: dict[int, dict[str, Any]] = {}
    for key, value in _with_prefix(tensors, "optimizer/").items():
        param, name = key.split("/", 1)
        state.setdefault(int(param), {})[name] = value
    for param, values in meta["optimizer_scalars"].items():
        state.setdefault(int(param), {}).update(values)
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    torch.set_rng_state(tensors["rng/torch"])
    cuda_states = _with_prefix(tensors, "rng/cuda/")
    if cuda_states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([cuda_states[str(i)] for i in range(len(cuda_states))])
    return int(meta["step"])


def _with_prefix(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
