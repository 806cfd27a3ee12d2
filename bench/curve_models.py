"""The curve's models after one round on jrdb-like pseudo-labels, trained once and cached.

A round, offline and in one process: DROW3 fine-tunes the shipped drow-like DROW3 on
pseudo-labels of jrdb-like places (the trainer's round recipe, ``bench.round_recipe``);
DR-SPAAM starts from the shipped DROW3's layers (the two share their convolutions and
heads; the attention starts fresh) and fine-tunes on the same pseudo-labels; each student
width trains on them distilled from the adapted DROW3 (``trainer.distillation``), starting
from the shipped student where its width is the shipped one's (16, as a student channel
starts from it; gently: its batch norms frozen, lr 1e-4, no mixup) and from scratch
otherwise: ``student_config`` is the one place that decides how.

Every model lands in ``CACHE/<role>-<key>/model`` where ``key`` hashes the training
config, the data's description and the code that trains and simulates
(``code_fingerprint``): a changed recipe or changed code trains anew, never a stale model
by its name.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.round_recipe import places
from common.perception.cutout import CutoutParams
from common.perception.models import DRSPAAM, ArchConfig
from common.perception.models.checkpoints import ArchName
from common.perception.weights import ModelInfo, load_weights, save_weights
from trainer.dataset import Recording
from trainer.distillation import DistillConfig
from trainer.schedule import TrainSchedule
from trainer.train import MODEL_DIR, TrainConfig, release_arch, train

SHIPPED_DROW3 = Path("models/drow3-drow-like/model")
SHIPPED_STUDENT = Path("models/student-drow-like/model")
REPO = Path(__file__).resolve().parents[1]
CODE_ROOTS = ("common/perception", "common/sim", "trainer", "bench/curve_models.py")
TRAIN_SEED = 7  # the demo robot's places
BATCH = 8


@dataclass(frozen=True)
class RoundSize:
    """How much a round trains: places of jrdb-like pseudo-labels and updates per model."""

    places: int
    place_seconds: float
    every: int
    drow3_steps: int
    dr_spaam_steps: int
    dr_spaam_crop: int
    student_steps: int

    @staticmethod
    def full() -> RoundSize:
        return RoundSize(6, 8.0, 2, 85, 30, 160, 300)

    @staticmethod
    def quick() -> RoundSize:
        return RoundSize(2, 4.0, 2, 6, 3, 64, 20)


def code_fingerprint(roots: tuple[str, ...] = CODE_ROOTS) -> str:
    """sha256 over the Python sources that train, simulate and run the models."""
    digest = hashlib.sha256()
    for root in roots:
        path = REPO / root
        for file in sorted(path.rglob("*.py") if path.is_dir() else [path]):
            digest.update(str(file.relative_to(REPO)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()


def cache_key(config: TrainConfig, data: dict[str, Any], code: str) -> str:
    """16 hex digits of what made a model: its config (bar where it is written), the data
    and the code."""
    identity = {
        "config": config.model_dump(mode="json", exclude={"out"}),
        "data": data,
        "code": code,
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def passes(steps: int, frames: int, batch: int) -> int:
    """Epochs of ``frames`` samples that hold ``steps`` updates of ``batch``."""
    return max(1, math.ceil(steps * batch / frames))


def finetune_config(
    arch: ArchName, schedule: TrainSchedule, init: Path, seed: int, steps: int, **extra: Any
) -> TrainConfig:
    """A fine-tuning run of ``steps`` updates on the round's pseudo-labels (BCE, as the
    trainer's round recipe)."""
    return TrainConfig(
        arch=release_arch(arch, panoramic=True),
        labels="pseudo",
        loss="bce",
        schedule=schedule,
        init=init,
        seed=seed,
        max_steps=steps,
        checkpoint_every=10**9,
        **extra,
    )


def drow3_config(init: Path, steps: int, frames: int) -> TrainConfig:
    """The trainer's round recipe (``bench.round_recipe``'s defaults), the result the weights'
    moving average (``TrainSchedule.gentle_finetune``; rounds average only when configured)."""
    schedule = TrainSchedule.gentle_finetune(passes(steps, frames, BATCH))
    return finetune_config(
        "drow3", schedule, init, TRAIN_SEED + 1, steps, mixup=True, cutouts_per_scan=16
    )


def dr_spaam_config(init: Path, steps: int, crop: int, frames: int) -> TrainConfig:
    """DR-SPAAM's recipe on crops of ``crop`` beams (its attention needs neighbours, so no
    per-scan cutout sample), fine-tuning as DROW3's round does."""
    base = TrainSchedule.dr_spaam()
    update = {"lr0": 3e-4, "lr1": 1e-5, "decay_start_epoch": 0, "crop_points": crop}
    schedule = base.model_copy(update={**update, "epochs": passes(steps, frames, base.batch_size)})
    return finetune_config("dr_spaam", schedule, init, TRAIN_SEED + 2, steps)


def shipped_student(width: int) -> Path | None:
    """The shipped student if it is of ``width``."""
    shipped = load_weights(SHIPPED_STUDENT)[1].arch
    return SHIPPED_STUDENT if shipped == ArchConfig.of("student", width=width) else None


# The round's recipe for the shipped student (bench.curve_models probes, README "The curve").
STUDENT_ROUND = {"lr0": 1e-4, "lr1": 1e-5, "freeze_batchnorm": True}
STUDENT_LABEL_WEIGHT = 0.75


def student_config(width: int, teacher: Path | None, steps: int, frames: int) -> TrainConfig:
    """A student of ``width`` on the round's pseudo-labels, distilled from ``teacher``
    (``None``: the pseudo-labels alone): from the shipped student of that width (every
    beam, BCE, lr 1e-4 decaying to 1e-5, no mixup, its batch norms frozen, a labelled
    beam's target three quarters the label), otherwise from scratch on the release's
    schedule. The one place the students are made.

    Frozen batch norms because six places of a new LiDAR estimate the statistics of the
    metric-context student worse than its drow-like pre-training did: on the curve's 110
    held-out frames they alone (lr 1e-8) take it from 18.3 to 14.1 AP0.5, and frozen the
    round scores 20.6 where it scored 17.3 (on 20 other held-out places 29.7 against
    27.6). Not the demo's round recipe (lr 1e-3 with mixup, deploy/demo-trainer.yaml),
    which gains on the demo's hundreds of places but overfits these six (README).
    """
    init = shipped_student(width)
    if init is not None:
        schedule = TrainSchedule.online_finetune().model_copy(
            update={**STUDENT_ROUND, "epochs": passes(steps, frames, BATCH)}
        )
        return finetune_config(
            "student",
            schedule,
            init,
            TRAIN_SEED + 3,
            steps,
            mixup=False,
            teacher=teacher,
            distill=DistillConfig(label_weight=STUDENT_LABEL_WEIGHT),
        ).model_copy(update={"arch": ArchConfig.of("student", width=width)})
    return TrainConfig(
        arch=ArchConfig.of("student", width=width),
        labels="pseudo",
        teacher=teacher,
        epochs=passes(steps, frames, BATCH),
        max_steps=steps,
        flip=True,
        seed=TRAIN_SEED + 3,
        checkpoint_every=10**9,
    )


def seed_dr_spaam(drow3: Path, out: Path) -> Path:
    """A DR-SPAAM whose convolutions and heads are ``drow3``'s (attention fresh)."""
    if (out / "manifest.json").exists():
        return out
    source, manifest = load_weights(drow3)
    arch = release_arch("dr_spaam", panoramic=True)
    network = arch.build()
    assert isinstance(network, DRSPAAM)
    missing, unexpected = network.load_state_dict(source.state_dict(), strict=False)
    if unexpected or any(not key.startswith("gate.") for key in missing):
        raise ValueError(f"DROW3 and DR-SPAAM layers differ: {missing} {unexpected}")
    info = ModelInfo(
        arch=arch,
        cutout=CutoutParams(),
        num_scans=TrainSchedule.dr_spaam().num_scans,
        beam_order=manifest.beam_order,
        training={"seeded_from": manifest.sha256},
        parent=manifest.sha256,
    )
    save_weights(out, network, info, overwrite=True)
    return out


def trained(
    role: str,
    config: TrainConfig,
    data: list[Recording],
    spec: dict[str, Any],
    code: str,
    cache: Path,
) -> Path:
    """The model ``config`` makes on ``data`` (described by ``spec``), from the cache when
    the same config, data and ``code`` (``code_fingerprint``) made it before."""
    out = cache / f"{role}-{cache_key(config, spec, code)}"
    model = out / MODEL_DIR
    if not (model / "manifest.json").exists():
        print(f"training {role} into {out}", flush=True)
        train(config.model_copy(update={"out": out}), data, progress=False)
    return model


def round_models(
    size: RoundSize, widths: tuple[int, ...], cache: Path
) -> tuple[Path, Path, dict[int, Path]]:
    """DROW3, DR-SPAAM and a student per width after the round, trained or from the cache."""
    data = places(0, size.places, size.place_seconds, size.every, TRAIN_SEED)
    frames = sum(len(r.frames) for r in data)
    code = code_fingerprint()  # once: the code this process runs, not files edited since
    spec = {
        "preset": "jrdb-like",
        "seed": TRAIN_SEED,
        "places": size.places,
        "seconds": size.place_seconds,
        "every": size.every,
        "init": load_weights(SHIPPED_DROW3)[1].sha256,
    }
    drow3 = trained(
        "drow3", drow3_config(SHIPPED_DROW3, size.drow3_steps, frames), data, spec, code, cache
    )
    seed_key = hashlib.sha256(f"{spec['init']} {code}".encode()).hexdigest()[:16]
    seeded = seed_dr_spaam(SHIPPED_DROW3, cache / f"dr_spaam-seed-{seed_key}")
    dr_spaam = trained(
        "dr_spaam",
        dr_spaam_config(seeded, size.dr_spaam_steps, size.dr_spaam_crop, frames),
        data,
        spec,
        code,
        cache,
    )
    teacher_spec = {
        **spec,
        "teacher": load_weights(drow3)[1].sha256,
        "student_init": load_weights(SHIPPED_STUDENT)[1].sha256,
    }
    students = {
        w: trained(
            f"student-w{w}",
            student_config(w, drow3, size.student_steps, frames),
            data,
            teacher_spec,
            code,
            cache,
        )
        for w in widths
    }
    return drow3, dr_spaam, students
