"""One training step split over processes (DDP under torchrun), computing what one
process computes on the whole batch.

Every process builds the whole batch from the same generators (so the same samples, the
same mixup partners and lambdas), then runs the network on its own contiguous rows of it
(``Replica.rows``). Three things make the shards' sum the whole batch's step:

- loss means: a shard sums its own points and divides by the count over all shards,
  times the world size, because DDP averages the gradients (``Replica.masked_mean``);
- batch normalisation: statistics over all shards (``SyncedBatchNorm1d``; torch's
  ``SyncBatchNorm`` runs on GPUs only, and CPUs with gloo are what CI has);
- the logged losses are averaged over the shards (``Replica.average``).

What still differs from one process: the summation order (float noise), and dropout,
whose masks each process draws from its own generator (rank 0 from the one-process
stream; ``seed_dropout``), as in any DDP run. Every process prepares the whole batch,
so data preparation does not scale with processes; the network's forward and backward
passes do.

Nothing here is process-global: a ``Replica`` names its process group (a process may
take part in several runs), and its one-process default needs none.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from trainer.losses import masked_mean

if TYPE_CHECKING:
    from trainer.mixup import TrainBatch

# DDP's option not to broadcast rank 0's buffers before every forward: renamed in torch 2.13.
NO_BUFFER_BROADCAST = (
    "forward_sync_buffers"
    if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters
    else "broadcast_buffers"
)


@dataclass(frozen=True)
class Replica:
    """This process's part of a data-parallel run: rank ``rank`` of ``world_size``, talking
    over ``group`` (None: the default group torchrun's entry point made)."""

    rank: int = 0
    world_size: int = 1
    group: dist.ProcessGroup | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} is not in a world of {self.world_size}")

    @property
    def alone(self) -> bool:
        return self.world_size == 1

    @property
    def leads(self) -> bool:
        """Rank 0: the process that writes files and reports progress."""
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This shard's rows of a batch of ``batch_size``: contiguous, the first
        ``batch_size % world_size`` shards one row longer (possibly empty)."""
        base, extra = divmod(batch_size, self.world_size)
        start = self.rank * base + min(self.rank, extra)
        return slice(start, start + base + (self.rank < extra))

    def take(self, batch: TrainBatch) -> TrainBatch:
        """This shard's rows of every tensor of a batch."""
        if self.alone:
            return batch
        rows = self.rows(len(batch.cutouts))
        soft = batch.soft_target
        return batch._replace(
            cutouts=batch.cutouts[rows],
            cls_target=batch.cls_target[rows],
            reg_target=batch.reg_target[rows],
            soft_target=None if soft is None else soft[rows],
        )

    def masked_mean(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The shard's share of the whole batch's masked mean, scaled by the world size so
        that DDP's gradient average is the whole batch's gradient."""
        if self.alone:
            return masked_mean(values, mask)
        count = mask.sum()  # () this shard's points
        dist.all_reduce(count, group=self.group)  # () every shard's
        kept = torch.where(mask, values, 0.0).sum()
        return self.world_size * kept / count.clamp(min=1)

    def average(self, values: torch.Tensor) -> torch.Tensor:
        """The mean over shards of a detached per-shard value: a ``masked_mean`` loss
        becomes the whole batch's loss."""
        if self.alone:
            return values
        total = values.detach().clone()
        dist.all_reduce(total, group=self.group)
        return total / self.world_size

    def barrier(self) -> None:
        if not self.alone:
            dist.barrier(group=self.group)

    def wrap(self, model: nn.Module, device: torch.device) -> nn.Module:
        """The network each step runs: ``model`` itself alone; else ``model`` with its
        batch norms synchronised (in place) inside DDP, which starts every process from
        rank 0's parameters."""
        if self.alone:
            return model
        synchronise_batchnorm(model, self)
        # Synchronised batch norms keep every process's buffers equal.
        options: dict[str, Any] = {NO_BUFFER_BROADCAST: False}
        return DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            process_group=self.group,
            **options,
        )

    def seed_dropout(self, seed: int, step: int) -> None:
        """Give ranks other than 0 their own dropout stream from ``step`` on (rank 0 keeps
        the one-process stream, which resume files carry)."""
        if self.rank > 0:
            state = np.random.SeedSequence((seed, self.rank, step)).generate_state(2)
            torch.manual_seed(int(state[0]) << 32 | int(state[1]))


class SyncedBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d whose training statistics are over every shard of the batch.

    The same parameters and buffers as the module it replaces (a state dict loads either
    way), and the same formulas: normalised by the biased variance, running variance
    updated with the unbiased one, the variance in two passes. It rounds otherwise than
    torch's kernel, so in float32 a run through it drifts from a run through torch's as any
    two roundings of this chaotic training do (``bench.ddp`` measures it).
    """

    def __init__(self, like: nn.BatchNorm1d, replica: Replica) -> None:
        super().__init__(*_arguments(like))
        _take_over(like, self)
        self.replica = replica

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (M, C) or (M, C, L)."""
        if not self.training:
            return super().forward(x)
        group = self.replica.group or dist.GroupMember.WORLD
        assert group is not None, "no process group: torchrun's entry point makes one"
        channels = x.shape[1]
        weight = self.weight if self.affine else x.new_ones(channels)
        bias = self.bias if self.affine else x.new_zeros(channels)
        out, mean, variance, count = _SyncedNorm.apply(  # type: ignore[no-untyped-call]
            x, weight, bias, self.eps, group
        )
        if self.track_running_stats:
            self._track(mean, variance, count)
        return out

    def _track(self, mean: torch.Tensor, variance: torch.Tensor, count: torch.Tensor) -> None:
        assert self.running_mean is not None and self.running_var is not None
        assert self.num_batches_tracked is not None
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            momentum = self.momentum
            factor = 1.0 / float(self.num_batches_tracked) if momentum is None else momentum
            unbiased = variance * count / (count - 1).clamp(min=1)
            self.running_mean.lerp_(mean.to(self.running_mean.dtype), factor)
            self.running_var.lerp_(unbiased.to(self.running_var.dtype), factor)


class _SyncedNorm(torch.autograd.Function):
    """x normalised by the statistics of every shard, scaled and shifted: (y, mean,
    variance, count), the last three (C,) without gradient. The mean and the variance are
    two passes, each a local sum and an all-reduce; the backward pass's two sums are over
    every shard too (each shard's x moved every shard's statistics). The weight's and the
    bias's gradients are this shard's, for DDP to average."""

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        eps: float,
        group: dist.ProcessGroup,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        dims, shape = _batch_dims(x), _channel_shape(x)
        total = x.sum(dims)  # (C,)
        sums = torch.stack([torch.full_like(total, x.numel() / x.shape[1]), total])
        dist.all_reduce(sums, group=group)  # (2, C): values per channel and their sum
        count = sums[0].clamp(min=1)
        mean = sums[1] / count
        centred = x - mean.view(shape)
        variance = torch.square(centred).sum(dims)  # (C,)
        dist.all_reduce(variance, group=group)
        variance /= count  # biased, as batch norm normalises
        inverse_std = torch.rsqrt(variance + eps)
        y = torch.addcmul(bias.view(shape), centred, (inverse_std * weight).view(shape))
        ctx.save_for_backward(centred, weight, inverse_std, count)
        ctx.group = group
        ctx.mark_non_differentiable(mean, variance, count)
        return y, mean, variance, count

    @staticmethod
    def backward(
        ctx: Any, grad: torch.Tensor, *_: Any
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None, None]:
        centred, weight, inverse_std, count = ctx.saved_tensors
        dims, shape = _batch_dims(grad), _channel_shape(grad)
        local = torch.stack([grad.sum(dims), (grad * centred).sum(dims)])  # (2, C)
        sums = local.clone()
        dist.all_reduce(sums, group=ctx.group)  # (2, C) over every shard
        mean_grad, mean_dot = sums / count
        gain = inverse_std * weight
        # dx = gain * (grad - mean_grad - centred * inverse_std^2 * mean_dot)
        dx = torch.addcmul(
            (-gain * mean_grad).view(shape),
            centred,
            (-gain * inverse_std * inverse_std * mean_dot).view(shape),
        )
        dx = torch.addcmul(dx, grad, gain.view(shape))
        return dx, local[1] * inverse_std, local[0], None, None


def _batch_dims(x: torch.Tensor) -> list[int]:
    """Every dim but the channels'."""
    return [0, *range(2, x.ndim)]


def _channel_shape(x: torch.Tensor) -> tuple[int, ...]:
    """(1, C) or (1, C, 1): a (C,) statistic broadcast over x."""
    return (1, -1, *(1,) * (x.ndim - 2))


def _arguments(module: nn.BatchNorm1d) -> tuple[int, float, float | None, bool, bool]:
    """What a batch norm was built with."""
    return (
        module.num_features,
        module.eps,
        module.momentum,
        module.affine,
        module.track_running_stats,
    )


def _take_over(old: nn.BatchNorm1d, new: nn.BatchNorm1d) -> nn.BatchNorm1d:
    """``new``, built with ``old``'s arguments, with its tensors, device, dtype and mode."""
    tensor = old.weight if old.affine else old.running_mean
    if tensor is not None:
        new.to(device=tensor.device, dtype=tensor.dtype)
    new.load_state_dict(old.state_dict())
    new.train(old.training)
    return new


def _swap(model: nn.Module, kind: type[nn.Module], make: Callable[[Any], nn.Module]) -> None:
    """Replace every module of exactly the type ``kind`` in ``model`` by ``make(it)``."""
    for name, child in model.named_children():
        if type(child) is kind:
            setattr(model, name, make(child))
        else:
            _swap(child, kind, make)


def synchronise_batchnorm(model: nn.Module, replica: Replica) -> None:
    """Replace every BatchNorm1d of ``model`` by a ``SyncedBatchNorm1d`` (in place)."""
    _swap(model, nn.BatchNorm1d, lambda plain: SyncedBatchNorm1d(plain, replica))


def local_batchnorm(model: nn.Module) -> None:
    """Undo ``synchronise_batchnorm`` (in place): plain modules to save, copy and fold."""
    _swap(model, SyncedBatchNorm1d, _plain)


def _plain(synced: SyncedBatchNorm1d) -> nn.BatchNorm1d:
    return _take_over(synced, nn.BatchNorm1d(*_arguments(synced)))
