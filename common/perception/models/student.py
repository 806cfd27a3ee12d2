"""The student: a light detector over the whole scan in polar form (no cutouts).

DROW3 cuts a 56-point window out of the scan around every beam and runs a 48-GFLOP
network over the 1091 windows of a 360-degree scan. The student runs one 1D U-Net
over the scan's beams instead, so the work per beam is shared with its neighbours
(about 1000x fewer multiply-adds at width 32), and returns what DROW3 returns for
every beam: a person logit and the canonical offsets (dx across the ray, dy along
it) to the person, so ``common.perception.detection.postprocess`` applies unchanged.

Input: the scan in polar form (B, 2, N), its padded ranges and their bearings. Features
per beam (``beam_features``): the depth, relative to the beam, of ``2 * context`` points
sampled at fixed metric offsets across the ray (``window`` m wide, DROW's cutout width),
clipped to +-``depth_clip`` m as DROW's cutouts clip depth (a wall 20 m behind a leg must
not weigh more than one 1 m behind it), and the beam's own range. Metric, not beam,
offsets because a person 0.5 m wide spans ~90 beams at 1 m and ~6 at 15 m on a
0.33-degree scanner: with neighbours a fixed number of beams away, a beam 1 m from the
sensor saw nothing but its own leg's surface, and the student trailed its teacher at
close range by 30 points (README, "The curve"); sampled across the same 1 m at every
range, a leg looks alike near and far, and on LiDARs of other beam spacings. The
bearings give the spacing that turns metres into beams, so one network serves any LiDAR.
The encoder's ``stages`` stride-2 levels then give a receptive field of a few hundred
beams. Samples beyond the scan's ends take its end beam; a 360-degree scan is not wrapped
at its seam (training crops have no seam to wrap either).
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from common.perception.models.blocks import LEAKY_SLOPE, DetectorOutput, init_weights

# Channels of each encoder level relative to the width: deeper levels hold fewer beams,
# so more channels there cost little.
LEVEL_MULTIPLIERS = (1, 2, 2, 4, 4, 4)
MAX_STAGES = len(LEVEL_MULTIPLIERS) - 1
RANGE_SCALE = 10.0  # m: the range channel is r / RANGE_SCALE, ~0-3 like the depth channels
MIN_RANGE = 0.05  # m: a beam's offsets turn by at most ~90 degrees, even at a zero range


def conv_bn(c_in: int, c_out: int, *, stride: int = 1) -> nn.Sequential:
    """Conv1d(k=3) -> BN -> LeakyReLU(0.1); stride 2 halves the beams (rounding up)."""
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm1d(c_out),
        nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
    )


def beam_features(
    polar: torch.Tensor, context: int, window: float, depth_clip: float
) -> torch.Tensor:
    """A scan (B, 2, N), ranges then bearings (uniform steps), -> features
    (B, 2 * context + 1, N): each beam's clipped relative depths at ``2 * context`` metric
    offsets across its ray, evenly over ``window`` m (scaled to +-1), then its range /
    RANGE_SCALE.

    The beams' indices and counts come from cumulative sums, not from ``N``, so an ONNX
    export keeps the beam count dynamic.
    """
    ranges, bearings = polar[:, 0], polar[:, 1]  # (B, N), (B, N)
    index = torch.ones_like(ranges).cumsum(-1) - 1.0  # (B, N): 0 .. N - 1
    last = index[:, -1:]  # (B, 1): N - 1
    step = (bearings[:, -1:] - bearings[:, :1]) / last.clamp(min=1.0)  # (B, 1) rad a beam
    offsets = metric_offsets(context, window).to(ranges)  # (2c,) m
    # atan(u / r): the bearing of a point u m across the ray at the beam's range.
    turn = torch.atan(offsets[None, :, None] / ranges.clamp(min=MIN_RANGE)[:, None, :])
    at = (index[:, None, :] + turn / step[:, :, None]).clamp(min=0.0)  # (B, 2c, N) beams
    at = torch.minimum(at, last[:, :, None])
    below = at.floor()
    frac = at - below
    below_i = below.long()
    above_i = torch.minimum(below + 1.0, last[:, :, None]).long()
    source = ranges[:, None, :].expand_as(at)  # (B, 2c, N)
    sampled = source.gather(2, below_i) * (1.0 - frac) + source.gather(2, above_i) * frac
    centre = ranges.unsqueeze(1)  # (B, 1, N)
    depth = (sampled - centre).clamp(-depth_clip, depth_clip) / depth_clip  # (B, 2c, N)
    return torch.cat([depth, centre / RANGE_SCALE], dim=1)


def metric_offsets(context: int, window: float) -> torch.Tensor:
    """(2 * context,) m across the ray: ``context`` on each side, evenly to +-window / 2,
    the beam itself (offset 0) left out."""
    side = torch.arange(1, context + 1, dtype=torch.float32) * (window / (2 * context))
    return torch.cat([-side.flip(0), side])


class Student(nn.Module):
    """A 1D U-Net over a scan's beams: ``stages`` stride-2 levels down, back up by
    upsampled sums with the skip of each level, per-beam heads at full resolution."""

    def __init__(
        self,
        width: int = 16,
        context: int = 8,
        stages: int = 4,
        depth_clip: float = 1.0,
        window: float = 1.0,
    ) -> None:
        super().__init__()
        if not 1 <= stages <= MAX_STAGES:
            raise ValueError(f"stages must be 1-{MAX_STAGES}, got {stages}")
        self.context = context
        self.depth_clip = depth_clip
        self.window = window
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

    def forward(self, polar: torch.Tensor) -> DetectorOutput:
        """polar (B, 2, N): ranges (no-returns padded), bearings -> cls_logits (B, N, 1),
        reg (B, N, 2)."""
        features = beam_features(polar, self.context, self.window, self.depth_clip)
        levels = [self.stem(features)]  # (B, w, N)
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
