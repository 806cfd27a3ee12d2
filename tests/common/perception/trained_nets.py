"""Networks that look trained, for tests of saving and loading weights."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from common.perception.models.checkpoints import Network, build_model

JRDB_SPAAM = {"window_size": 17, "panoramic_scan": True}  # the release's DR-SPAAM on JRDB


def trained_like(arch: str, seed: int, **kwargs: Any) -> Network:
    """A network whose BatchNorm statistics are not the defaults, so buffers must load too."""
    torch.manual_seed(seed)
    net = build_model(arch, **kwargs)
    for module in net.modules():
        if isinstance(module, nn.BatchNorm1d):
            assert module.running_mean is not None and module.running_var is not None
            module.running_mean.normal_(0.0, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
    return net.eval()
