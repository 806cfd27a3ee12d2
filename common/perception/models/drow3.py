"""DROW3 (Beyer et al., RA-L 2018, as released with Jia et al.)."""

from __future__ import annotations

import torch

from common.perception.models.blocks import CutoutNet, DetectorOutput, init_weights


class DROW3(CutoutNet):
    """Cutouts of T scans through blocks 1-2, summed over T, then blocks 3-4 and heads."""

    def __init__(self, dropout: float = 0.5) -> None:
        super().__init__(dropout)
        init_weights(self)

    def forward(self, x: torch.Tensor) -> DetectorOutput:
        """x (B, N, T, L) cutouts -> cls_logits (B, N, 1), reg (B, N, 2)."""
        b, n, t, length = x.shape
        feats = self.low_features(x.reshape(b * n * t, length))  # (B*N*T, 256, L/4)
        feats = feats.view(b, n, t, *feats.shape[-2:]).sum(dim=2)  # (B, N, 256, L/4)
        return self.heads(feats.flatten(0, 1), b, n)
