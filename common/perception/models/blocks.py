"""The convolution blocks DROW3 and DR-SPAAM share."""

from __future__ import annotations

import itertools
from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

LEAKY_SLOPE = 0.1


class DetectorOutput(NamedTuple):
    cls_logits: torch.Tensor  # (B, N, 1)
    reg: torch.Tensor  # (B, N, 2) canonical offsets (dx across the ray, dy along it)


def conv_unit(c_in: int, c_out: int) -> nn.Sequential:
    """Conv1d(k=3, same) -> BN -> LeakyReLU(0.1); indices 0 and 1 are the release's names."""
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel_size=3, padding=1),
        nn.BatchNorm1d(c_out),
        nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
    )


def conv_block(*channels: int) -> nn.Sequential:
    """Units chaining channels[0] -> channels[1] -> ..."""
    return nn.Sequential(*(conv_unit(a, b) for a, b in itertools.pairwise(channels)))


class CutoutNet(nn.Module):
    """Blocks 1-4 and the two heads as direct children: the release's parameter names."""

    def __init__(self, dropout: float) -> None:
        super().__init__()
        self.dropout = dropout
        self.conv_block_1 = conv_block(1, 64, 64, 128)
        self.conv_block_2 = conv_block(128, 128, 128, 256)
        self.conv_block_3 = conv_block(256, 256, 256, 512)
        self.conv_block_4 = conv_block(512, 256, 128)
        self.conv_cls = nn.Conv1d(128, 1, kernel_size=1)
        self.conv_reg = nn.Conv1d(128, 2, kernel_size=1)

    def conv_and_pool(self, x: torch.Tensor, block: nn.Module) -> torch.Tensor:
        """block -> max-pool 2 -> dropout (training only): (M, C, L) -> (M, C', L/2)."""
        out = F.max_pool1d(block(x), kernel_size=2)
        if self.dropout > 0:
            out = F.dropout(out, p=self.dropout, training=self.training)
        return out

    def low_features(self, cutouts: torch.Tensor) -> torch.Tensor:
        """Blocks 1-2: (M, L) -> (M, 256, L/4)."""
        out = self.conv_and_pool(cutouts.unsqueeze(1), self.conv_block_1)
        return self.conv_and_pool(out, self.conv_block_2)

    def heads(self, features: torch.Tensor, batch: int, cutouts: int) -> DetectorOutput:
        """Blocks 3-4, average pool and heads: (B*N, 256, L/4) -> DetectorOutput."""
        out = self.conv_and_pool(features, self.conv_block_3)
        out = self.conv_block_4(out)
        out = out.mean(dim=-1, keepdim=True)  # (B*N, 128, 1), the release's full avg-pool
        cls = self.conv_cls(out).view(batch, cutouts, 1)
        reg = self.conv_reg(out).view(batch, cutouts, 2)
        return DetectorOutput(cls, reg)


def init_weights(module: nn.Module) -> None:
    """Kaiming normal (a=0.1, leaky_relu) for convolutions; BN weight 1, bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv1d):
            nn.init.kaiming_normal_(m.weight, a=LEAKY_SLOPE, nonlinearity="leaky_relu")
        elif isinstance(m, nn.BatchNorm1d):
            nn.init.constant_(m.weight, 1.0)
            nn.init.constant_(m.bias, 0.0)
