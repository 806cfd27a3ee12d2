"""DR-SPAAM (Jia et al., IROS 2020): DROW3 with a spatial-attention memory over time."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from common.perception.models.blocks import LEAKY_SLOPE, CutoutNet, DetectorOutput, init_weights


class StreamOutput(NamedTuple):
    cls_logits: torch.Tensor  # (B, N, 1)
    reg: torch.Tensor  # (B, N, 2)
    memory: torch.Tensor  # (B, N, 256, L/4), the state to pass to the next scan


class SpatialAttentionMemory(nn.Module):
    """Merges each new scan's features into a memory by attention over nearby cutouts.

    Stateless: the memory is an argument and a result, never an attribute.
    """

    def __init__(
        self,
        n_pts: int,
        n_channel: int = 256,
        embedding_length: int = 128,
        alpha: float = 0.5,
        window_size: int = 7,
        panoramic_scan: bool = False,
    ) -> None:
        super().__init__()
        self.alpha = alpha
        self.window_size = window_size
        self.panoramic_scan = panoramic_scan
        self.embedding_length = embedding_length
        self.conv = nn.Sequential(
            nn.Conv1d(n_channel, embedding_length, kernel_size=n_pts, padding=0),
            nn.BatchNorm1d(embedding_length),
            nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
        )

    def embed(self, features: torch.Tensor) -> torch.Tensor:
        """(B, N, C, P) -> (B, N, E)."""
        b, n, c, p = features.shape
        return self.conv(features.reshape(b * n, c, p)).view(b, n, self.embedding_length)

    def neighbour_mask(self, n: int, device: torch.device) -> torch.Tensor:
        """(N, N) bool: j is within i-h..i+h (wrapped on a panorama at inference, else clamped)."""
        h = self.window_size // 2
        idx = torch.arange(n, device=device).unsqueeze(1) + torch.arange(-h, h + 1, device=device)
        idx = idx % n if self.panoramic_scan and not self.training else idx.clamp(0, n - 1)
        mask = torch.zeros(n, n, dtype=torch.bool, device=device)
        return mask.scatter_(1, idx, True)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """New features x and memory, both (B, N, C, P) -> new memory (B, N, C, P)."""
        b, n, c, p = x.shape
        sim = self.embed(x) @ self.embed(memory).transpose(1, 2)  # (B, N, N)
        sim = sim.masked_fill(~self.neighbour_mask(n, x.device), float("-inf")).softmax(-1)
        attended = (sim @ memory.reshape(b, n, c * p)).view(b, n, c, p)
        return self.alpha * x + (1.0 - self.alpha) * attended


class DRSPAAM(CutoutNet):
    """Per scan blocks 1-2; memory over the scans; blocks 3-4 and heads on the memory."""

    def __init__(
        self,
        dropout: float = 0.5,
        num_pts: int = 56,
        alpha: float = 0.5,
        embedding_length: int = 128,
        window_size: int = 7,
        panoramic_scan: bool = False,
    ) -> None:
        super().__init__(dropout)
        self.gate = SpatialAttentionMemory(
            n_pts=math.ceil(num_pts / 4),
            n_channel=256,
            embedding_length=embedding_length,
            alpha=alpha,
            window_size=window_size,
            panoramic_scan=panoramic_scan,
        )
        init_weights(self)

    def forward(self, x: torch.Tensor) -> DetectorOutput:
        """x (B, N, T, L), oldest scan first, from an empty memory -> outputs after scan T."""
        if x.shape[2] == 0:
            raise ValueError("DR-SPAAM needs at least one scan, got T = 0")
        memory = self.update_memory(x[:, :, 0, :], None)
        for t in range(1, x.shape[2]):
            memory = self.update_memory(x[:, :, t, :], memory)
        b, n = x.shape[:2]
        return self.heads(memory.flatten(0, 1), b, n)

    def update_memory(self, scan: torch.Tensor, memory: torch.Tensor | None) -> torch.Tensor:
        """One scan's cutouts (B, N, L) merged into the memory (None = empty)."""
        b, n, length = scan.shape
        feats = self.low_features(scan.reshape(b * n, length))
        feats = feats.view(b, n, *feats.shape[-2:])  # (B, N, 256, L/4)
        return feats if memory is None else self.gate(feats, memory)

    def step(self, scan: torch.Tensor, memory: torch.Tensor | None) -> StreamOutput:
        """Streaming inference: one scan (B, N, L) and the previous state -> outputs and state."""
        new_memory = self.update_memory(scan, memory)
        b, n = scan.shape[:2]
        out = self.heads(new_memory.flatten(0, 1), b, n)
        return StreamOutput(out.cls_logits, out.reg, new_memory)
