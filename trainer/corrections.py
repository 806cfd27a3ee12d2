"""Pseudo-label targets corrected with the ground truth: the label-noise ablation (Table III).

The paper asks how much of the gap between pseudo-label and annotation training is label
noise. It trains on pseudo-label targets with the wrong points taken out, point by point
against the targets the annotations give, as the release's ``pl_correction_level`` does:

- false positives: points the pseudo-labels make positive (or regression-only) whose true
  class differs -> ignored;
- false negatives: pseudo negatives whose true class is not negative (a person the camera
  missed, or the ring around a person) -> ignored;
- regression: the offsets of the remaining positive and regression-only points become the
  true ones, i.e. the labels move onto the matched true people.

Nothing is added: a person without a pseudo-label stays unlabelled (ignored), so the
corrected targets are a clean subset of the pseudo-label ones.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

from trainer.targets import IGNORED, NEGATIVE, POSITIVE, REGRESSION_ONLY, Targets


class LabelCorrections(BaseModel):
    """Which kinds of pseudo-label error to correct from the truth (none by default)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    remove_false_positives: bool = False
    remove_false_negatives: bool = False
    correct_regression: bool = False

    @model_validator(mode="after")
    def _regression_needs_matching_classes(self) -> LabelCorrections:
        # The true offsets point at the right person only where the true class agrees.
        if self.correct_regression and not self.remove_false_positives:
            raise ValueError("correct_regression needs remove_false_positives")
        return self

    @property
    def any(self) -> bool:
        return self.remove_false_positives or self.remove_false_negatives


def false_positives(pseudo_cls: np.ndarray, truth_cls: np.ndarray) -> np.ndarray:
    """(N,) True where the pseudo class is positive or regression-only and the true one differs."""
    regressed = (pseudo_cls == POSITIVE) | (pseudo_cls == REGRESSION_ONLY)
    return regressed & (pseudo_cls != truth_cls)


def false_negatives(pseudo_cls: np.ndarray, truth_cls: np.ndarray) -> np.ndarray:
    """(N,) True where the pseudo class is negative and the true one is not."""
    return (pseudo_cls == NEGATIVE) & (truth_cls != NEGATIVE)


def correct_targets(pseudo: Targets, truth: Targets, corrections: LabelCorrections) -> Targets:
    """Pseudo-label targets (N,) with the chosen errors corrected from truth targets (N,)."""
    if pseudo.cls.shape != truth.cls.shape or pseudo.reg.shape != truth.reg.shape:
        raise ValueError(
            f"pseudo targets {pseudo.cls.shape} and true targets {truth.cls.shape} differ in size"
        )
    wrong = np.zeros(pseudo.cls.shape, dtype=bool)
    if corrections.remove_false_positives:
        wrong |= false_positives(pseudo.cls, truth.cls)
    if corrections.remove_false_negatives:
        wrong |= false_negatives(pseudo.cls, truth.cls)
    cls = np.where(wrong, IGNORED, pseudo.cls).astype(np.int8)
    regressed = (cls == POSITIVE) | (cls == REGRESSION_ONLY)  # (N,)
    reg = truth.reg if corrections.correct_regression else pseudo.reg
    return Targets(cls, np.where(regressed[:, None], reg, 0.0).astype(np.float32))
