"""The student: a light detector over the whole scan in polar form (no cutouts).

DROW3 cuts a 56-point window out of the scan around every beam and runs a 48-GFLOP
network over the 1091 windows of a 360-degree scan. The student runs one 1D U-Net
over the scan's beams instead, so the work per beam is shared with its neighbours
(about 1000x fewer multiply-adds at width 32), and returns what DROW3 returns for
every beam: a person logit and the canonical offsets (dx across the ray, dy along
it) to the person, so ``common.perception.detection.postprocess`` applies unchanged.

Input features per beam (``beam_features``): the depth of its ``context`` neighbours
on each side relative to the beam, clipped to +-``depth_clip`` m as DROW's cutouts
clip depth (a wall 20 m behind a leg must not weigh more than one 1 m behind it), and
the beam's own range, which tells the network how many beams a person spans there.
A person 0.5 m wide spans ~90 beams at 1 m and ~6 at 15 m on a 0.33-degree scanner:
the encoder's ``stages`` stride-2 levels give a receptive field of a few hundred beams.
The scan ends are padded by repeating the last beam (depth 0, not a fake edge); a
360-degree scan is not wrapped at its seam, so the two beams' neighbourhoods there are
one-sided (training crops have no seam to wrap either).
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from common.perception.models.blocks import LEAKY_SLOPE, DetectorOutput, init_weights

# Channels of each encoder level relative to the width: deeper levels hold fewer beams,
# so more channels there cost little.
LEVEL_MULTIPLIERS = (1, 2, 2, 4, 4, 4)
MAX_STAGES = len(LEVEL_MULTIPLIERS) - 1
RANGE_SCALE = 10.0  # m: the range channel is r / RANGE_SCALE, ~0-3 like the depth channels


def conv_bn(c_in: int, c_out: int, *, stride: int = 1) -> nn.Sequential:
    """Conv1d(k=3) -> BN -> LeakyReLU(0.1); stride 2 halves the beams (rounding up)."""
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm1d(c_out),
        nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
    )


def beam_features(ranges: torch.Tensor, context: int, depth_clip: float) -> torch.Tensor:
    """Ranges (B, N) -> features (B, 2 * context + 1, N): clipped relative depths of the
    neighbours (scaled to +-1), then the range itself / RANGE_SCALE.

    Slices with constant bounds (not ``N``-dependent ones), so an ONNX export keeps the
    beam count dynamic.
    """
    padded = F.pad(ranges.unsqueeze(1), (context, context), mode="replicate")  # (B, 1, N + 2c)
    width = 2 * context
    neighbours = [
        padded[:, :, k : (k - width) or None]  # (B, 1, N): beam i + k - context
        for k in range(width + 1)
        if k != context
    ]
    centre = ranges.unsqueeze(1)  # (B, 1, N)
    depth = torch.cat(neighbours, dim=1) - centre  # (B, 2c, N)
    depth = depth.clamp(-depth_clip, depth_clip) / depth_clip
    return torch.cat([depth, centre / RANGE_SCALE], dim=1)


class Student(nn.Module):
    """A 1D U-Net over a scan's beams: ``stages`` stride-2 levels down, back up by
    upsampled sums with the skip of each level, per-beam heads at full resolution."""

    def __init__(
        self, width: int = 16, context: int = 8, stages: int = 4, depth_clip: float = 1.0
    ) -> None:
        super().__init__()
        if not 1 <= stages <= MAX_STAGES:
            raise ValueError(f"stages must be 1-{MAX_STAGES}, got {stages}")
        self.context = context
        self.depth_clip = depth_clip
        channels = [width * m for m in LEVEL_MULTIPLIERS[: stages + 1]]
        self.stem = nn.Sequential(conv_bn(2 * context + 1, width), conv_bn(width, width))
        self.down = nn.ModuleList(
            nn.Sequential(conv_bn(a, b, stride=2), conv_bn(b, b))
            for a, b in itertools.pairwise(channels)
        )
        # Each level's way up maps its channels to the finer level's at its own (coarse)
        # resolution, where a convolution costs half as much, before the upsampled sum.
        self.up = nn.ModuleList(conv_bn(b, a) for a, b in itertools.pairwise(channels))
        self.fuse = conv_bn(width, width)
        self.head = nn.Conv1d(width, 3, kernel_size=1)  # channel 0: cls logit, 1-2: offsets
        init_weights(self)

    def forward(self, ranges: torch.Tensor) -> DetectorOutput:
        """ranges (B, N), no-returns padded -> cls_logits (B, N, 1), reg (B, N, 2)."""
        levels = [self.stem(beam_features(ranges, self.context, self.depth_clip))]  # (B, w, N)
        for down in self.down:
            levels.append(down(levels[-1]))  # (B, c_i, ceil(N / 2^i))
        out = levels[-1]
        for i in range(len(self.up) - 1, -1, -1):
            out = levels[i] + upsample_to(self.up[i](out), levels[i])  # (B, c_i, N_i)
        head = self.head(self.fuse(out)).transpose(1, 2)  # (B, N, 3)
        return DetectorOutput(head[..., :1], head[..., 1:])


def upsample_to(coarse: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
    """(B, C, M) -> (B, C, N) by repeating each beam twice and dropping the extra one of
    an odd N (the inverse of a stride-2 conv's ceil(N / 2))."""
    # stack + flatten, not repeat_interleave: the ONNX exporter mis-handles that one on
    # the last axis of a (B, C, M) tensor (wrong values under onnxruntime).
    doubled = torch.stack([coarse, coarse], dim=-1).flatten(-2)  # (B, C, 2M)
    return doubled[..., : fine.shape[-1]]
