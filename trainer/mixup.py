"""Mixup for detection (SPEC 6; Zhang et al., ICLR 2018) and the paper's two-step update.

Randomness comes from an explicit ``np.random.Generator``, as everywhere in the project:
torch.distributions samples only from the global torch generator, and the B partners and
B lambdas per batch are too few for sampling on the host to cost anything. Under DDP every
process draws the same partners and lambdas for the whole batch and mixes its own rows
(``trainer.parallel``), so a scan's partner may be another process's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from trainer.losses import reg_loss
from trainer.parallel import Replica

IGNORED = -2.0  # SPEC 5 code for "no cls and no reg loss", as the release marks mixed points

ClsLossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(logits (B, N), target (B, N)) -> scalar, e.g. functools.partial(cls_loss, kind="huber")."""

DetectorFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""cutouts (B, N, T, L) -> (cls_logits (B, N, 1), reg (B, N, 2)); any network or DDP wrapper."""


class MixupConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    alpha: float = Field(0.2, gt=0.0, description="lambda ~ Beta(alpha, alpha)")
    w: float = Field(0.7, ge=0.0, le=1.0, description="weight of the mixed cls loss")


class TrainBatch(NamedTuple):
    cutouts: torch.Tensor  # (B, N, T, L); a network over the polar scan (the student): (B, 2, N)
    cls_target: torch.Tensor  # (B, N) codes 1, 0, -1, -2
    reg_target: torch.Tensor  # (B, N, 2)
    # (B, N) soft cls targets in [0, 1] or IGNORED, distilled from a teacher: the cls loss
    # takes them instead of cls_target, whose codes still decide the regression.
    soft_target: torch.Tensor | None = None

    @property
    def cls_loss_target(self) -> torch.Tensor:
        return self.cls_target if self.soft_target is None else self.soft_target


class MixedBatch(NamedTuple):
    cutouts: torch.Tensor  # (B, N, T, L) or (B, 2, N): lam * own + (1 - lam) * partner's
    cls_target: torch.Tensor  # (B, N) soft in [0, 1], IGNORED where invalid
    valid: torch.Tensor  # (B, N) bool, cls target >= 0 in both scans
    lam: torch.Tensor  # (B,) weight of each scan's own data
    partner: torch.Tensor  # (B,) index of the scan each one is mixed with


class MixupStepLosses(NamedTuple):
    cls: torch.Tensor  # () clean, unweighted; detached
    reg: torch.Tensor  # ()
    mixed_cls: torch.Tensor  # () mixed, unweighted


def partner_indices(batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """Each scan's partner: the next one along a random cycle through the batch, (B,) int.

    A permutation without fixed points for batch_size > 1. A lone scan (batch_size 1,
    e.g. the last incomplete batch of an epoch) is its own partner, so its mixed copy is
    the clean scan and the mixed step only re-weights the clean cls loss.
    """
    order = rng.permutation(batch_size)
    partner = np.empty_like(order)
    partner[order] = np.roll(order, -1)
    return partner


def mix_batch(
    cutouts: torch.Tensor, cls_target: torch.Tensor, rng: np.random.Generator, alpha: float = 0.2
) -> MixedBatch:
    """Mix every scan of the batch with another one, one lambda ~ Beta(alpha, alpha) per scan.

    cutouts (B, N, T, L), cls_target (B, N). A point invalid (< 0) in either scan is
    IGNORED: mixing a person with "unknown" gives no usable soft label.
    """
    device = cutouts.device
    partner = torch.as_tensor(partner_indices(cutouts.shape[0], rng), device=device)  # (B,)
    lam = torch.as_tensor(
        rng.beta(alpha, alpha, size=cutouts.shape[0]), dtype=cutouts.dtype, device=device
    )  # (B,)
    # (B, 1, 1, 1), or (B, 1, 1) for polar scans: of one LiDAR, their bearings mix to themselves
    lam_x = lam.view(-1, *(1,) * (cutouts.ndim - 1))
    mixed_cutouts = lam_x * cutouts + (1.0 - lam_x) * cutouts.index_select(0, partner)
    target = cls_target.to(cutouts.dtype)  # (B, N)
    lam_t = lam.view(-1, 1)
    soft = lam_t * target + (1.0 - lam_t) * target[partner]  # (B, N)
    valid = (cls_target >= 0) & (cls_target[partner] >= 0)  # (B, N)
    return MixedBatch(
        cutouts=mixed_cutouts,
        cls_target=torch.where(valid, soft, IGNORED),
        valid=valid,
        lam=lam,
        partner=partner,
    )


def mixup_step(
    model: DetectorFn,
    batch: TrainBatch,
    optimizer: torch.optim.Optimizer,
    cls_loss_fn: ClsLossFn,
    rng: np.random.Generator,
    config: MixupConfig | None = None,
    replica: Replica | None = None,
) -> MixupStepLosses:
    """One training iteration of the paper: two optimizer steps, in this order.

    l1 = reg + (1 - w) cls on the clean batch, then l2 = w cls on a mixed copy of it
    (two steps rather than one sum so only one batch's activations are alive at a time).
    The learning rate is the caller's to set before the call. With a ``replica``, the
    network runs on its rows of the whole ``batch``, and ``cls_loss_fn`` must take the
    replica's mean (``trainer.parallel``).
    """
    config = config or MixupConfig()
    replica = replica or Replica()
    clean = replica.take(batch)
    logits, reg = model(clean.cutouts)  # (b, N, 1), (b, N, 2): this process's b rows
    cls = cls_loss_fn(logits.squeeze(-1), clean.cls_loss_target)
    regression = reg_loss(reg, clean.reg_target, clean.cls_target, replica.masked_mean)
    _descend(optimizer, regression + (1.0 - config.w) * cls)

    # The whole batch is mixed: a scan's partner may be in another process's rows.
    mixed = mix_batch(batch.cutouts, batch.cls_loss_target, rng, config.alpha)
    rows = replica.rows(len(batch.cutouts))
    mixed_logits, mixed_reg = model(mixed.cutouts[rows])
    mixed_cls = cls_loss_fn(mixed_logits.squeeze(-1), mixed.cls_target[rows])
    # The zero term keeps the reg head in the graph: DDP requires every parameter to get a
    # gradient, and a zero gradient (not None) is also what the release's optimizer saw.
    _descend(optimizer, config.w * mixed_cls + 0.0 * mixed_reg.sum())
    return MixupStepLosses(cls.detach(), regression.detach(), mixed_cls.detach())


def _descend(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimizer.zero_grad()
    torch.autograd.backward(loss)
    optimizer.step()
