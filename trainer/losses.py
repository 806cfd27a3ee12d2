"""Detection losses of SPEC 6: per-point classification and canonical-offset regression.

Target codes (SPEC 5): cls 1 person, 0 background, -1 near a person (regression only),
-2 ignored by both losses; mixup adds soft cls targets in [0, 1]. Means are taken over
the points a loss applies to, and are 0 (with a graph, so backward still works) when a
batch has none of them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)

ClsLossKind = Literal["bce", "huber"]

MaskedMean = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(per-point values, mask of the points that count) -> scalar mean: ``masked_mean``, or
a data-parallel shard's mean over the whole batch (``trainer.parallel``)."""


class DetectionLoss(NamedTuple):
    total: torch.Tensor  # () reg + cls_weight * cls, the value to differentiate
    cls: torch.Tensor  # () unweighted, for logging
    reg: torch.Tensor  # ()


def partially_huberised_bce(
    logits: torch.Tensor, target: torch.Tensor, tau: float = 5.0
) -> torch.Tensor:
    """Per-element loss of Menon et al. (ICLR 2020) on p = sigmoid(logits), soft targets allowed.

    t l+(p) + (1 - t) l+(1 - p), where l+ is -log p with its tail below p = 1/tau
    replaced by the tangent there: the gradient in p is bounded by tau, so a confidently
    wrong (noisy) label costs at most log(tau) + 1 instead of growing without bound.
    """
    if tau <= 1.0:
        raise ValueError(f"tau must be > 1, got {tau}")
    # 1 - sigmoid(x) == sigmoid(-x): l-(p) is l+ of the negated logits, still in log-space.
    return target * _huberised_nll(logits, tau) + (1.0 - target) * _huberised_nll(-logits, tau)


def _huberised_nll(logits: torch.Tensor, tau: float) -> torch.Tensor:
    p = torch.sigmoid(logits)
    tangent = math.log(tau) + 1.0 - tau * p
    # Both branches are finite for every logit, so torch.where leaks no NaN gradient.
    return torch.where(p > 1.0 / tau, -F.logsigmoid(logits), tangent)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (with a graph) where nothing is."""
    # Sum over a count clamped to 1 instead of boolean indexing: no host sync, and 0 for
    # an empty mask where indexing would give NaN.
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp(min=1)


def cls_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    kind: ClsLossKind = "bce",
    tau: float = 5.0,
    mean: MaskedMean = masked_mean,
) -> torch.Tensor:
    """Mean classification loss over points with target >= 0.

    logits (B, N), target (B, N) hard codes or soft values (int or float); tau is used by
    "huber" only.
    """
    _check_same_shape(logits, target, "logits", "cls target")
    valid = target >= 0  # (B, N)
    # Ignore codes must not enter the formulas: -2 as a BCE target is a valid but wrong number.
    soft = torch.where(valid, target, 0).to(logits.dtype)  # (B, N)
    if kind == "bce":
        per_point = F.binary_cross_entropy_with_logits(logits, soft, reduction="none")
    elif kind == "huber":
        per_point = partially_huberised_bce(logits, soft, tau)
    else:
        raise ValueError(f"unknown cls loss kind {kind!r}; expected 'bce' or 'huber'")
    return mean(per_point, valid)


def reg_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    cls_target: torch.Tensor,
    mean: MaskedMean = masked_mean,
) -> torch.Tensor:
    """Mean Euclidean error of the canonical offsets over points with cls target 1 or -1.

    pred, target (B, N, 2); cls_target (B, N).
    """
    _check_same_shape(pred, target, "reg prediction", "reg target")
    _check_same_shape(pred[..., 0], cls_target, "reg prediction", "cls target")
    supervised = (cls_target == 1) | (cls_target == -1)  # (B, N)
    # Targets of unsupervised points are arbitrary (even NaN); zero them before the norm,
    # whose backward is 0 (not NaN) at a zero error.
    error = torch.where(supervised.unsqueeze(-1), pred - target, 0.0)  # (B, N, 2)
    return mean(torch.linalg.vector_norm(error, dim=-1), supervised)


def detection_loss(
    cls_logits: torch.Tensor,
    reg: torch.Tensor,
    cls_target: torch.Tensor,
    reg_target: torch.Tensor,
    kind: ClsLossKind = "bce",
    tau: float = 5.0,
    cls_weight: float = 1.0,
    soft_target: torch.Tensor | None = None,
    mean: MaskedMean = masked_mean,
) -> DetectionLoss:
    """SPEC 6 total loss: reg + cls_weight * cls (cls_weight 1 - w for mixup's clean step).

    cls_logits (B, N, 1) as the networks return them, reg (B, N, 2), cls_target (B, N),
    reg_target (B, N, 2); soft_target (B, N), a teacher's distilled cls targets, replaces
    cls_target in the cls loss (whose codes still decide the regression).
    """
    target = cls_target if soft_target is None else soft_target
    cls = cls_loss(cls_logits.squeeze(-1), target, kind, tau, mean)
    regression = reg_loss(reg, reg_target, cls_target, mean)
    return DetectionLoss(total=regression + cls_weight * cls, cls=cls, reg=regression)


def _check_same_shape(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str) -> None:
    # Broadcasting (B, N, 1) against (B, N) would silently build a (B, N, N) loss.
    if a.shape != b.shape:
        raise ValueError(f"{name_a} shape {tuple(a.shape)} != {name_b} shape {tuple(b.shape)}")
