"""Optimiser, learning-rate schedule and the training recipes of SPEC 6 and paper V-D."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from trainer.losses import ClsLossKind
from trainer.mixup import MixupConfig

# A short run's weights average over about its last hundred updates (trainer.averaging).
GENTLE_WEIGHT_AVERAGE = 0.99


def make_optimizer(params: Iterable[torch.nn.Parameter], lr: float = 1e-3) -> torch.optim.Adam:
    """Adam with amsgrad, otherwise torch defaults, as the release trains."""
    return torch.optim.Adam(params, lr=lr, amsgrad=True)


def learning_rate(
    epoch: float, *, lr0: float = 1e-3, lr1: float = 1e-6, e0: float, e1: float
) -> float:
    """lr0 until epoch e0, then exponential decay reaching lr1 at e1, lr1 after that.

    epoch is fractional (see fractional_epoch) so the rate changes every iteration.
    """
    if e1 <= e0:
        raise ValueError(f"decay must end after it starts: e0={e0}, e1={e1}")
    if epoch < e0:
        return lr0
    if epoch >= e1:
        return lr1
    return lr0 * (lr1 / lr0) ** ((epoch - e0) / (e1 - e0))


def fractional_epoch(epoch: int, batch_index: int, batches_per_epoch: int) -> float:
    """Training progress in epochs at the start of a batch, as the release feeds its schedule."""
    return epoch + batch_index / batches_per_epoch


def set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


class TrainSchedule(BaseModel):
    """How long and how fast to train, with which loss; defaults are the DROW3 recipe.

    The decay ends at the last epoch (e1 = epochs), as in the release configs.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    epochs: int = Field(40, gt=0)
    batch_size: int = Field(8, gt=0)
    lr0: float = Field(1e-3, gt=0)
    lr1: float = Field(1e-6, gt=0)
    decay_start_epoch: float = Field(10, ge=0, description="e0; 0 when training on DROW")
    num_scans: int = Field(1, gt=0, description="T, scans per sample")
    crop_points: int | None = Field(
        None, gt=0, description="random crop of consecutive points per training sample"
    )
    cls_loss: ClsLossKind = "bce"
    huber_tau: float = Field(5.0, gt=1)
    mixup: MixupConfig | None = None
    weight_average: float | None = Field(
        None, gt=0, lt=1, description="decay of the weights' moving average (trainer.averaging)"
    )
    freeze_batchnorm: bool = Field(
        False,
        description="batch norms normalise with their running statistics and keep them "
        "(their scale and shift still learn): fine-tuning on a few places",
    )

    @model_validator(mode="after")
    def _decay_inside_training(self) -> TrainSchedule:
        if self.decay_start_epoch >= self.epochs:
            raise ValueError("decay_start_epoch must be before the last epoch")
        return self

    @classmethod
    def drow3(cls) -> TrainSchedule:
        return cls()

    @classmethod
    def dr_spaam(cls) -> TrainSchedule:
        return cls(epochs=20, batch_size=4, decay_start_epoch=5, num_scans=10, crop_points=1000)

    @classmethod
    def online_finetune(cls) -> TrainSchedule:
        """Paper V-D: one pass over new data from a pretrained DROW3, constant lr 5e-5."""
        return cls(epochs=1, lr0=5e-5, lr1=5e-5, decay_start_epoch=0, cls_loss="huber")

    @classmethod
    def gentle_finetune(cls, epochs: int = 1) -> TrainSchedule:
        """A pre-trained DROW3 fine-tuned on a few hundred pseudo-labels: lr 3e-4 decaying to
        1e-5 over ``epochs`` from the first update, BCE with mixup, as the demo's rounds
        (measured with bench.round_recipe; on the budget robot, DROW3's own lr 1e-3 lost half
        its AP0.5), and the weights' moving average at decay 0.99 as the result (on the
        budget robot, five seeds: 26.5 ± 5.1 AP0.5 from the last weights, 31.0 ± 3.0 from
        the average: README)."""
        return cls(
            epochs=epochs,
            lr0=3e-4,
            lr1=1e-5,
            decay_start_epoch=0,
            mixup=MixupConfig(),
            weight_average=GENTLE_WEIGHT_AVERAGE,
        )

    def learning_rate(self, epoch: float) -> float:
        return learning_rate(
            epoch, lr0=self.lr0, lr1=self.lr1, e0=self.decay_start_epoch, e1=self.epochs
        )
