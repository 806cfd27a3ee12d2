"""Fine-tuning rounds of one model channel: when, on what, and whether to publish.

A round is due after ``min_new_frames`` new keyframes, or after ``max_interval_s`` when at
least ``min_frames`` new ones came (``round_due``). It fine-tunes the channel's active
version on pseudo-labels (the loss and mixup of ``RoundConfig``) over the newest
``window_frames`` spooled frames, minus what validates: the newest segment of each robot's
frames, held-out robots and the channel's canary recordings (``trainer.gate``). Candidate
and active version are run on each evidence set as the edge runs them (the detector
facade), and the candidate is published (new version, activation) only if the gate passes
on every set; the verdict, with each set's AP difference and interval, is the round's reason
and the activation's audit entry. With a staged rollout configured (``trainer.rollout``),
publishing stages the version on canary robots instead of activating it. A candidate
refused only because the gate could not tell is where the next round starts
(``trainer.carry``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from common.perception.detector import Precision
from common.perception.models.checkpoints import DRSPAAMParams
from common.perception.weights import Manifest, ScanGeometry
from common.wire.messages import AuditEntry, RoundPhase, RoundProgress
from trainer.canary import load_canary
from trainer.carry import Carried, CarryStore, next_carry
from trainer.dataset import Recording
from trainer.distillation import DistillConfig
from trainer.gate import (
    GATE_METRIC,
    EvidenceSet,
    GateConfig,
    Split,
    Verdict,
    compare,
    detect,
    judge,
    metrics_of,
    scored_detections,
    split_window,
)
from trainer.losses import ClsLossKind
from trainer.registry import ActiveChangedError, ChannelRegistry, DataWindow, ModelRegistry
from trainer.rollout import RolloutConfig, choose_canaries
from trainer.round_job import train_in_job
from trainer.schedule import TrainSchedule
from trainer.spool import SpooledFrame, recordings
from trainer.train import StepLog, TrainConfig, train

_log = logging.getLogger(__name__)

CPU_CUTOUTS_PER_SCAN = 16

_AUDIT = TypeAdapter(AuditEntry)

# superseded: passed the gate, but the active version changed (an operator) while training
Outcome = Literal["published", "rejected", "superseded", "failed"]
EventSink = Callable[[str, Mapping[str, Any]], None]
ProgressSink = Callable[[RoundProgress], None]
VERSIONS_PER_SET = 2  # the candidate, then the active version


class RoundConfig(BaseModel):
    """When rounds run and how they train, validate and gate."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_new_frames: int = Field(600, ge=1, description="new keyframes that trigger a round")
    max_interval_s: float = Field(600.0, gt=0.0, description="a round at least this often...")
    min_frames: int = Field(100, ge=1, description="...if at least this many new keyframes")
    window_frames: int | None = Field(
        5000, ge=1, description="train on the newest this many; None: all in memory"
    )
    max_steps: int | None = Field(
        None, ge=1, description="updates per round; None: one pass over the window"
    )
    lr: float | None = Field(None, gt=0.0, description="None: the online schedule's 5e-5")
    lr_final: float | None = Field(
        None, gt=0.0, description="decay lr exponentially to this over the round; None: constant"
    )
    passes: int = Field(1, ge=1, description="passes over the window (max_steps caps them)")
    batch_size: int | None = Field(None, ge=1, description="None: the schedule's 8")
    weight_average: float | None = Field(
        None,
        gt=0.0,
        lt=1.0,
        description="the candidate is the moving average of the round's weights with this "
        "decay (trainer.averaging); None: its last weights",
    )
    cutouts_per_scan: int | Literal["auto"] | None = Field(
        "auto", description="DROW3 cutouts per scan; auto: 16 on CPU, all on CUDA"
    )
    # BCE, not the paper's partially Huberised loss: on a new LiDAR the people the active
    # version scores low are the ones to learn, and that loss bounds exactly their gradient
    # (README: Table IV at small scale, bench.round_recipe, the demo).
    loss: ClsLossKind = Field("bce", description="cls loss: bce, or the paper's huber")
    mixup: bool = True
    freeze_batchnorm: bool = Field(
        False, description="batch norms keep the active version's statistics (TrainSchedule)"
    )
    propagate: bool = Field(
        False, description="tracks carry camera-confirmed people out of view (trainer.propagation)"
    )
    gate: GateConfig = GateConfig()
    carry_rounds: int = Field(
        2,
        ge=0,
        description="an unsure candidate starts the next round, at most this many "
        "rounds in a row (trainer.carry); 0: every round starts from the active version",
    )
    precision: Precision = Field(
        "auto", description="validation runs as the edge does; so does a teacher's inference"
    )
    distill: DistillConfig = Field(
        DistillConfig(), description="how a student channel's teacher teaches (channel_teacher)"
    )
    seed: int = Field(0, ge=0)
    processes: int = Field(
        1,
        ge=1,
        description="training processes per round; more than 1: a torchrun job of DDP "
        "processes (trainer.round_job), gloo on the CPU, nccl with one GPU each on CUDA",
    )
    threads_per_process: int | None = Field(
        None, ge=1, description="torch threads of each process; None: the CPU cores shared out"
    )

    def threads(self) -> int:
        """Torch threads of each training process of a torchrun job."""
        if self.threads_per_process is not None:
            return self.threads_per_process
        return max(1, (os.cpu_count() or 1) // self.processes)


class InsufficientDataError(Exception):
    """Too little data for a round yet (not an error: the round waits)."""


def round_due(config: RoundConfig, new_frames: int, seconds_since_last: float) -> bool:
    """Whether the new frames, or the time since the last round with enough of them, call
    for a round."""
    if new_frames >= config.min_new_frames:
        return True
    return seconds_since_last >= config.max_interval_s and new_frames >= config.min_frames


def resolve_device(device: str) -> str:
    """``auto``: CUDA when present, else the CPU."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def check_processes(config: RoundConfig, device: str) -> None:
    """ValueError if a round's processes cannot run on ``device``: on CUDA each needs a GPU."""
    if config.processes > 1 and torch.device(device).type == "cuda":
        if torch.device(device).index is not None:
            raise ValueError(
                f"rounds.processes {config.processes} take GPUs 0..{config.processes - 1}: "
                f"set device to cuda or auto, not {device}"
            )
        gpus = torch.cuda.device_count()
        if config.processes > gpus:
            raise ValueError(f"rounds.processes {config.processes} needs as many GPUs, not {gpus}")


@dataclass(frozen=True)
class RoundPlan:
    """The data of one round."""

    train: list[SpooledFrame]  # in the window's order
    evidence: list[EvidenceSet]
    window: DataWindow
    left_out: list[str]


def plan_round(
    frames: Sequence[SpooledFrame], config: RoundConfig, canary: Sequence[Recording] = ()
) -> RoundPlan:
    """Split the newest window into training frames and evidence sets (pure)."""
    window = list(frames)[-config.window_frames :] if config.window_frames else list(frames)
    split: Split = split_window(window, config.gate, canary)
    if not split.train:
        raise InsufficientDataError("no training frames yet")
    if not split.evidence:
        raise InsufficientDataError(
            "not enough evidence to validate on: " + "; ".join(split.left_out)
        )
    stamps = [f.frame.scan.stamp_ns for f in split.train]
    data_window = DataWindow(
        robots=tuple(sorted({f.robot for f in split.train})),
        frames=len(split.train),
        first_stamp_ns=min(stamps),
        last_stamp_ns=max(stamps),
        val_frames=sum(len(s.frames) for s in split.evidence),
        val_source=split.evidence[0].source,
        val_sets=tuple(s.name for s in split.evidence),
    )
    return RoundPlan(list(split.train), split.evidence, data_window, split.left_out)


@dataclass(frozen=True)
class RoundResult:
    """What a round did."""

    channel: str
    outcome: Outcome
    parent: int
    version: int | None  # the stored candidate (active when published)
    window: DataWindow
    candidate: dict[str, float] = field(default_factory=dict)
    active: dict[str, float] = field(default_factory=dict)
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    reason: str = ""

    def event(self) -> dict[str, Any]:
        """The round as an /events payload."""
        return {
            "channel": self.channel,
            "outcome": self.outcome,
            "parent": self.parent,
            "version": self.version,
            "candidate": self.candidate,
            "active": self.active,
            "data_window": self.window.model_dump(mode="json"),
            "losses": self.losses,
            "seconds": round(self.seconds, 3),
            "reason": self.reason,
        }


@dataclass
class RoundReporter:
    """One round's ``RoundProgress`` messages: every phase change, and training steps at
    most every ``interval_s`` (the first and the last always)."""

    sink: ProgressSink
    channel: str
    trainer: str
    round: int
    parent: int
    interval_s: float
    _last_step_report: float = -float("inf")
    _validation_runs: int = VERSIONS_PER_SET  # a version per evidence set

    def training(self, step: int, steps: int) -> None:
        now = time.monotonic()
        if 1 < step < steps and now - self._last_step_report < self.interval_s:
            return
        self._last_step_report = now
        self._send("training", step, steps)

    def validating(self, done: int, runs: int) -> None:
        self._validation_runs = runs
        self._send("validating", done, runs)

    def finished(self, outcome: Outcome, version: int | None, reason: str) -> None:
        runs = self._validation_runs
        self._send(outcome, runs, runs, version, reason)

    def _send(
        self,
        phase: RoundPhase,
        step: int,
        steps: int,
        version: int | None = None,
        reason: str = "",
    ) -> None:
        message = RoundProgress(
            self.channel,
            self.trainer,
            self.round,
            self.parent,
            phase,
            step,
            steps,
            version,
            time.time_ns(),
            reason,
        )
        try:
            self.sink(message)
        except Exception:  # a progress report must never end a round
            _log.exception("could not report %s progress", self.channel)


class TeacherVersion(NamedTuple):
    """The version a student channel's round distils: its teacher channel's active one."""

    channel: str
    version: int
    directory: Path

    def describe(self) -> str:
        return f"{self.channel} v{self.version}"


def active_teacher(registry: ModelRegistry, channel: str | None) -> TeacherVersion | None:
    """The active version of the teacher channel ``channel`` as it stands now (None: no
    teacher)."""
    if channel is None:
        return None
    teacher = registry.channel(channel)
    version = teacher.active()
    return TeacherVersion(channel, version, teacher.version_dir(version))


class RoundAbandonedError(Exception):
    """The service is stopping, or gave the channel up: the round ends at a step boundary,
    nothing is published."""


class ChannelTrainer:
    """Runs one channel's rounds: train from the active version, validate, gate, publish."""

    def __init__(
        self,
        registry: ChannelRegistry,
        config: RoundConfig,
        *,
        workdir: Path,
        trainer: str,
        device: str = "auto",
        events: EventSink | None = None,
        progress: ProgressSink | None = None,
        progress_interval_s: float = 2.0,
        rollout: RolloutConfig | None = None,
        fleet: Callable[[], Collection[str]] = frozenset,
        teacher: Callable[[], TeacherVersion | None] = lambda: None,
    ) -> None:
        """``rollout``: stage published versions on canaries (off: activate them);
        ``fleet``: the channel's robots the trainer knows besides those it trained on;
        ``teacher``: the version each round distils (a student channel's teacher)."""
        self.registry = registry
        self.config = config
        self.workdir = Path(workdir)
        self.trainer = trainer
        self.device = resolve_device(device)
        check_processes(config, self.device)
        self._events = events or (lambda kind, payload: None)
        self._progress = progress or (lambda message: None)
        self._progress_interval_s = progress_interval_s
        self.rollout = rollout or RolloutConfig()
        self._fleet = fleet
        self._teacher = teacher
        self.rounds_started = 0

    def run(
        self, frames: Sequence[SpooledFrame], should_stop: Callable[[], bool] = lambda: False
    ) -> RoundResult:
        """One round on ``frames``: InsufficientDataError if they do not suffice,
        RoundAbandonedError once ``should_stop`` turns true."""
        plan = plan_round(frames, self.config, load_canary(self.registry.directory))
        channel = self.registry.channel
        parent = self.registry.active()
        started = time.monotonic()
        self.rounds_started += 1
        report = RoundReporter(
            self._progress,
            channel,
            self.trainer,
            self.rounds_started,
            parent,
            self._progress_interval_s,
        )
        carry = CarryStore(self.workdir / channel / "carried")
        carried = carry.load(parent) if self.config.carry_rounds else None
        teacher = self._teacher()
        self._events(
            "round_started",
            {
                "channel": channel,
                "parent": parent,
                "carried_rounds": carried.state.rounds if carried else 0,
                "teacher": None if teacher is None else teacher.describe(),
                "data_window": plan.window.model_dump(mode="json"),
            },
        )
        out = self.workdir / channel / "round"
        shutil.rmtree(out, ignore_errors=True)  # a crashed round's files: never resumed
        try:
            history, candidate_dir, candidate_manifest = self._train(
                plan, parent, carried, teacher, out, should_stop, report
            )
        except ValueError as err:  # data it cannot train on (no pseudo-labels, mixed beams)
            result = RoundResult(channel, "failed", parent, None, plan.window, reason=str(err))
            self._events("round_failed", result.event())
            report.finished("failed", None, str(err))
            return result
        losses = [s.loss for s in history]
        active_dir = self.registry.version_dir(parent)

        def check_stop() -> None:
            if should_stop():
                raise RoundAbandonedError(f"stopping while validating a {channel} candidate")

        judged, candidate, active = self._validate(
            plan, candidate_dir, active_dir, report, check_stop
        )
        check_stop()
        passed, verdict = judged.passed, judged.reason
        if carried is not None:
            verdict = f"{verdict}; {carried_note(carried)}"
        version: int | None = None
        outcome: Outcome = "published" if passed else "rejected"
        if passed:
            version = self._store(
                candidate_dir, candidate_manifest, plan, parent, carried, candidate, active, losses
            )
            try:
                verdict += self._publish(version, parent, verdict, plan.window.robots)
            except ActiveChangedError as err:
                outcome, verdict = "superseded", f"{verdict}; stored, not activated: {err}"
        handed_on = next_carry(
            carried.state if carried else None,
            judged,
            parent,
            len(losses),
            self.config.carry_rounds,
        )
        if handed_on is None:
            carry.discard()
        else:
            carry.keep(candidate_dir, handed_on)
            verdict = (
                f"{verdict}; the next round trains on from this candidate "
                f"({handed_on.rounds} of at most {self.config.carry_rounds} rounds)"
            )
        result = RoundResult(
            channel,
            outcome,
            parent,
            version,
            plan.window,
            candidate,
            active,
            losses,
            time.monotonic() - started,
            verdict,
        )
        self._events(f"candidate_{result.outcome}", result.event())
        report.finished(result.outcome, version, verdict)
        _log.info("%s round: %s (%s)", channel, result.outcome, verdict)
        shutil.rmtree(out, ignore_errors=True)
        return result

    def _validate(
        self,
        plan: RoundPlan,
        candidate_dir: Path,
        active_dir: Path,
        report: RoundReporter,
        check_stop: Callable[[], None],
    ) -> tuple[Verdict, dict[str, float], dict[str, float]]:
        """Both versions on every evidence set; the verdict, and each version's metrics
        (the first set's report, and every set's gate figures)."""
        runs = VERSIONS_PER_SET * len(plan.evidence)
        comparisons = {}
        metrics: tuple[dict[str, float], dict[str, float]] = ({}, {})
        for n, evidence in enumerate(plan.evidence):
            found = []
            for k, model_dir in enumerate((candidate_dir, active_dir)):
                report.validating(VERSIONS_PER_SET * n + k, runs)
                detections = detect(
                    model_dir,
                    evidence.frames,
                    device=self.device,
                    precision=self.config.precision,
                    check=check_stop,
                )
                found.append(scored_detections(evidence, detections))
                if n == 0:
                    metrics[k].update(metrics_of(evidence, found[-1]))
            c = compare(evidence, found[0], found[1], self.config.gate)
            comparisons[evidence.name] = (evidence.source, c)
            metrics[0].update(
                {
                    f"gate_{evidence.name}_difference": c.difference,
                    f"gate_{evidence.name}_low": c.low,
                    f"gate_{evidence.name}_high": c.high,
                }
            )
        verdict = judge(comparisons, self.config.gate)
        if plan.left_out:
            reason = f"{verdict.reason}; left out: {'; '.join(plan.left_out)}"
            verdict = dataclasses.replace(verdict, reason=reason)
        return verdict, metrics[0], metrics[1]

    def _train(
        self,
        plan: RoundPlan,
        parent: int,
        carried: Carried | None,
        teacher: TeacherVersion | None,
        out: Path,
        should_stop: Callable[[], bool],
        report: RoundReporter,
    ) -> tuple[list[StepLog], Path, Manifest]:
        def check_stop(where: str) -> None:
            if should_stop():
                raise RoundAbandonedError(f"stopping {where} of a {self.registry.channel} round")

        init = carried.model_dir if carried else self.registry.version_dir(parent)
        # The candidate is for the LiDAR of its frames (train() refuses others).
        lidar = ScanGeometry.of_lidar(plan.train[0].rig.lidar)
        rounds_before = carried.state.rounds if carried else 0
        config = self._train_config(
            self.registry.manifest(parent), init, out, lidar, rounds_before, teacher
        )
        carrying = f", carrying {rounds_before} refused round(s)" if carried else ""
        distilling = f", distilling {teacher.describe()}" if teacher else ""
        command = (
            f"trainer-service {self.trainer}: round on {self.registry.channel} "
            f"from version {parent}{carrying}{distilling}"
        )
        if self.config.processes > 1:
            result = train_in_job(
                config,
                plan.train,
                processes=self.config.processes,
                threads=self.config.threads(),
                command=f"{command}, {self.config.processes} DDP processes",
                check_stop=lambda: check_stop("in the training job"),
                on_progress=report.training,
            )
        else:
            result = train(
                config,
                recordings(plan.train),
                command=command,
                progress=False,
                on_step=lambda step, model: check_stop(f"at step {step}"),
                on_progress=report.training,
            )
        manifest = result.manifest
        if teacher is not None:
            training = dict(manifest.training)
            described = training.get("teacher")
            if isinstance(described, dict):
                training["teacher"] = {
                    **described,
                    "channel": teacher.channel,
                    "version": teacher.version,
                }
            manifest = manifest.model_copy(update={"training": training})
        return result.history, result.model_dir, manifest

    def _train_config(
        self,
        active: Manifest,
        init: Path,
        out: Path,
        lidar: ScanGeometry,
        rounds_before: int,
        teacher: TeacherVersion | None = None,
    ) -> TrainConfig:
        """``init``: the active version's weights, or the carried candidate's; ``teacher``:
        the version to distil, whose outputs teach every beam (so no cutout sample)."""
        c = self.config
        base = TrainSchedule.online_finetune()
        updates: dict[str, Any] = {"num_scans": active.num_scans}
        if c.lr is not None:
            updates |= {"lr0": c.lr, "lr1": c.lr}
        if c.lr_final is not None:
            updates["lr1"] = c.lr_final
        updates["epochs"] = c.passes
        if c.batch_size is not None:
            updates["batch_size"] = c.batch_size
        updates["weight_average"] = c.weight_average
        updates["freeze_batchnorm"] = c.freeze_batchnorm
        schedule = TrainSchedule.model_validate({**base.model_dump(), **updates})
        drow3 = not isinstance(active.arch.root, DRSPAAMParams)
        cutouts = c.cutouts_per_scan
        if cutouts == "auto":
            cutouts = CPU_CUTOUTS_PER_SCAN if self.device == "cpu" else None
        if teacher is not None and active.arch.network_input == "polar":
            cutouts = None  # a whole-scan network costs the same for every beam it learns
        return TrainConfig(
            arch=active.arch,
            labels="pseudo",
            loss=c.loss,
            mixup=c.mixup,
            propagate=c.propagate,
            schedule=schedule,
            init=init,
            # A carried round draws afresh: the version number has not moved.
            seed=c.seed + self.registry.state.next_version + rounds_before,
            device=self.device,
            max_steps=c.max_steps,
            cutouts_per_scan=cutouts if drow3 else None,
            beam_order=active.beam_order,
            scan_geometry=lidar,
            checkpoint_every=10**9,  # a round is never resumed
            out=out,
            teacher=None if teacher is None else teacher.directory,
            distill=c.distill,
            teacher_precision=c.precision,
        )

    def _store(
        self,
        model_dir: Path,
        manifest: Manifest,
        plan: RoundPlan,
        parent: int,
        carried: Carried | None,
        candidate: Mapping[str, float],
        active: Mapping[str, float],
        losses: Sequence[float],
    ) -> int:
        """The candidate as a new (not yet active) version, with its lineage and metrics:
        its parent is the active version, and the refused rounds it carries are named."""
        metrics = {
            **candidate,
            **{f"parent_{k}": v for k, v in active.items() if k.endswith(GATE_METRIC)},
            "train_frames": float(plan.window.frames),
            "val_frames": float(plan.window.val_frames),
            "steps": float(len(losses)),
        }
        if losses:
            metrics["final_loss"] = float(np.mean(losses[-10:]))
        training = dict(manifest.training)
        if carried is not None:
            metrics["carried_rounds"] = float(carried.state.rounds)
            metrics["carried_steps"] = float(carried.state.steps)
            training["carried_verdicts"] = list(carried.state.reasons)
        update = {"parent": str(parent), "metrics": metrics, "training": training}
        registry_manifest = manifest.model_copy(update=update)
        return self.registry.add_version(model_dir, registry_manifest, plan.window)

    def _publish(self, version: int, parent: int, verdict: str, trained_on: Sequence[str]) -> str:
        """Activate a stored candidate, or stage it on canary robots when a rollout is on,
        unless someone changed the active version meanwhile; what to add to the verdict."""
        reason = f"round from {parent}: {verdict}"
        canaries = choose_canaries(self.rollout, {*self._fleet(), *trained_on})
        if canaries:
            entry = self.registry.stage(
                version, canaries, by=self.trainer, reason=reason, replacing=parent
            )
            note = f"; staged on canary robots {', '.join(canaries)}"
        else:
            entry = self.registry.activate(
                version, by=self.trainer, reason=reason, replacing=parent
            )
            note = ""
        if entry is not None:
            self._events("activation", {"channel": self.registry.channel, **_audit_json(entry)})
        return note


def carried_note(carried: Carried) -> str:
    """How a round that trains on from a carried candidate says so in its verdict."""
    s = carried.state
    whose = "the previous round's" if s.rounds == 1 else f"the previous {s.rounds} rounds'"
    return f"trained on from {whose} candidate, refused as unsure ({s.steps} updates)"


def _audit_json(entry: AuditEntry) -> dict[str, Any]:
    return dict(_AUDIT.dump_python(entry, mode="json"))


def replay_rounds(
    trainer: ChannelTrainer, frames: Sequence[SpooledFrame], config: RoundConfig
) -> list[RoundResult]:
    """Rounds over recorded frames as if they arrived live: one per ``min_new_frames``, and
    one for the rest if at least ``min_frames`` are left."""
    ends = list(range(config.min_new_frames, len(frames) + 1, config.min_new_frames))
    if len(frames) - (ends[-1] if ends else 0) >= config.min_frames:
        ends.append(len(frames))
    results = []
    for end in ends:
        try:
            results.append(trainer.run(frames[:end]))
        except InsufficientDataError as err:
            _log.info("%s: no round after %d frames: %s", trainer.registry.channel, end, err)
    return results
