"""Distillation: a student learns from a teacher's per-beam outputs as well as from labels.

The teacher (DROW3 or DR-SPAAM, adapted on the robot's pseudo-labels) is run once over
every training frame as the edge runs it (``Detector.frame_outputs``: its person
probability and canonical offsets for every beam, before NMS; a multi-scan teacher sees a
keyframe after its history, a frame without one after the recording's frames before
it). Those become the student's targets beside the labels (``distilled_targets``):

- classification, a soft target for every beam: where a label says person or background,
  ``label_weight`` of the label plus the rest of the teacher's probability; everywhere
  else (outside the cameras' views, where pseudo-labels know nothing) the teacher's
  probability alone. The student so learns the teacher's view of the whole scan and the
  labels' correction of it where they exist.
- regression: the label's offsets where a label supervises them; where none does and the
  teacher is confident (probability >= ``reg_threshold``), the teacher's offsets.

A labelled background beam the teacher scores high stays background for the regression:
the label, not the teacher, decides where people are not.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import Frame
from common.perception.detector import BeamOutputs, Detector, LoadedModel
from common.perception.weights import BeamOrder
from trainer.targets import IGNORED, NEGATIVE, POSITIVE, REGRESSION_ONLY, mirrored_offsets


class DistillConfig(BaseModel):
    """How a teacher's outputs join the labels (``distilled_targets``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    label_weight: float = Field(
        0.5, ge=0.0, le=1.0, description="a label's share of a labelled beam's cls target"
    )
    reg_threshold: float = Field(
        0.5, gt=0.0, le=1.0, description="teacher probability from which its offsets teach"
    )


class TeacherOutputs(NamedTuple):
    """A teacher's outputs for every frame of one recording, in the student's beam order."""

    prob: np.ndarray  # (F, N) float32
    reg: np.ndarray  # (F, N, 2) float32


class DistilledTargets(NamedTuple):
    cls: np.ndarray  # (..., N) int8 codes; REGRESSION_ONLY where the teacher's offsets teach
    soft: np.ndarray  # (..., N) float32 cls target in [0, 1] for every beam
    reg: np.ndarray  # (..., N, 2) float32


def to_beam_order(out: BeamOutputs, order: BeamOrder) -> tuple[np.ndarray, np.ndarray]:
    """The outputs' probabilities (N,) and offsets (N, 2) in ``order``: the other order is
    the scene mirrored, which reverses the beams and flips the offset across the ray."""
    if out.beam_order == order:
        return out.prob, out.reg
    return out.prob[::-1].copy(), mirrored_offsets(out.reg)


def teacher_outputs(
    teacher: LoadedModel,
    frames: Iterable[Frame],
    order: BeamOrder,
    *,
    device: str = "cpu",
    check: Callable[[], None] = lambda: None,
) -> TeacherOutputs:
    """The teacher on one recording's frames in time order (one detector): a multi-scan
    teacher sees each keyframe after its history, T inferences a keyframe for DR-SPAAM
    (``Detector.frame_outputs``), and frames without one after those before them.
    ``check`` runs before each frame; what it raises ends the run."""
    detector = Detector(teacher, device=device)
    probs, regs = [], []
    for frame in frames:
        check()
        prob, reg = to_beam_order(detector.frame_outputs(frame), order)
        probs.append(prob)
        regs.append(reg)
    return TeacherOutputs(np.stack(probs).astype(np.float32), np.stack(regs).astype(np.float32))


def distilled_targets(
    cls: np.ndarray,
    reg: np.ndarray,
    teacher_prob: np.ndarray,
    teacher_reg: np.ndarray,
    config: DistillConfig,
) -> DistilledTargets:
    """Label targets (codes (..., N), offsets (..., N, 2): one frame or a recording's
    frames) joined with the teacher's probabilities (..., N) and offsets (..., N, 2) (pure)."""
    if teacher_prob.shape != cls.shape or teacher_reg.shape != reg.shape:
        raise ValueError(
            f"teacher outputs {teacher_prob.shape}/{teacher_reg.shape} do not fit the "
            f"labels' {cls.shape}"
        )
    labelled = (cls == POSITIVE) | (cls == NEGATIVE)  # (..., N)
    w = config.label_weight
    soft = np.where(labelled, w * (cls == POSITIVE) + (1.0 - w) * teacher_prob, teacher_prob)
    teaches_reg = (cls == IGNORED) & (teacher_prob >= config.reg_threshold)  # (..., N)
    codes = np.where(teaches_reg, REGRESSION_ONLY, cls).astype(np.int8)
    offsets = np.where(teaches_reg[..., None], teacher_reg, reg).astype(np.float32)
    return DistilledTargets(codes, soft.astype(np.float32), offsets)
