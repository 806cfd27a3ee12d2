"""One DDP training step, run by torchrun from tests/trainer/test_parallel.py.

Every process trains a copy of the same network for a mixup step (two updates) in
float64, once as one process on the whole batch and once as its replica of the DDP run,
and rank 0 writes the largest difference of the two results' parameters and buffers to
``OUT``. ``--per-shard-batchnorm`` leaves torch's BatchNorm1d in the DDP network: the bad
case the test shows the comparison catches.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from common.perception.models import ArchConfig
from trainer.mixup import TrainBatch
from trainer.parallel import Replica
from trainer.schedule import TrainSchedule, make_optimizer
from trainer.train import train_step

BATCH = 5  # uneven shards: 3 and 2 rows


def batch() -> TrainBatch:
    g = torch.Generator().manual_seed(1)
    return TrainBatch(
        torch.randn(BATCH, 16, 5, 48, generator=g, dtype=torch.float64),
        torch.randint(-2, 2, (BATCH, 16), generator=g),
        torch.randn(BATCH, 16, 2, generator=g, dtype=torch.float64),
    )


def stepped(network: torch.nn.Module, model: torch.nn.Module, replica: Replica) -> list[float]:
    """``model`` after one mixup step of ``network`` (the model, or DDP around it)."""
    schedule = TrainSchedule.drow3()
    optimizer = make_optimizer(model.parameters(), 1e-3)
    losses = train_step(
        network, optimizer, batch(), 1e-3, schedule, np.random.default_rng(7), replica
    )
    return [float(x) for x in losses]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--per-shard-batchnorm", action="store_true")
    args = parser.parse_args()
    dist.init_process_group("gloo")
    replica = Replica(dist.get_rank(), dist.get_world_size(), dist.GroupMember.WORLD)
    torch.manual_seed(0)
    model = ArchConfig.of("drow3", dropout=0.0).build().double().train()
    alone = copy.deepcopy(model)
    alone_losses = stepped(alone, alone, Replica())
    if args.per_shard_batchnorm:
        network: torch.nn.Module = DistributedDataParallel(model)
    else:
        network = replica.wrap(model, torch.device("cpu"))
    replica_losses = stepped(network, model, replica)
    expected, got = alone.state_dict(), model.state_dict()
    difference = max(float((expected[k].double() - got[k].double()).abs().max()) for k in got)
    if replica.leads:
        result = {
            "difference": difference,
            "alone_losses": alone_losses,
            "replica_losses": replica_losses,
            "keys_match": sorted(expected) == sorted(got),
        }
        args.out.write_text(json.dumps(result))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
