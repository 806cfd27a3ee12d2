"""The student's inference path: one scan, channels-last, every unit one GEMM.

At one scan of ~1000 beams the student's convolutions are small (16-64 channels), and
PyTorch's generic Conv1d path for them (im2col in THNN, then BatchNorm and LeakyReLU as
passes of their own) costs more in overhead than in arithmetic. Here BatchNorm is folded
into each convolution once, activations stay (N, C) channels-last, each unit is an im2col
of three shifted slices and one GEMM (``F.linear``), and stride 2 is a strided slice of
the same im2col. oneDNN's fused ``_linear_pointwise`` (``models/fast.py``'s choice for
DROW3's thousands of cutouts) measured 1.3-2.5x slower at these sizes on one core: it
prepares its kernel on every call, which the big batches there amortise.

Inference only: the weights are copied at compile time.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from common.perception.models.blocks import LEAKY_SLOPE
from common.perception.models.fast import fold_batchnorm
from common.perception.models.student import Student, beam_features


class StudentStep(NamedTuple):
    cls_prob: torch.Tensor  # (N,) float32
    reg: torch.Tensor  # (N, 2) float32


class GemmUnit:
    """Conv1d(k=3, padding 1, stride 1 or 2) + folded BN + LeakyReLU on (L, C_in) ->
    (ceil(L / stride), C_out)."""

    def __init__(self, unit: nn.Module, dtype: torch.dtype) -> None:
        conv, bn, *_ = unit.children()
        if not (isinstance(conv, nn.Conv1d) and isinstance(bn, nn.BatchNorm1d)):
            raise TypeError(f"expected Conv1d -> BatchNorm1d -> LeakyReLU, got {unit}")
        weight, bias = fold_batchnorm(conv, bn)  # (C_out, C_in, 3), (C_out,)
        self.stride = int(conv.stride[0])
        # Columns ordered (tap, channel), as the im2col below lays them out.
        self.weight = weight.permute(0, 2, 1).reshape(weight.shape[0], -1).to(dtype).contiguous()
        self.bias = bias.to(dtype)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[0]
        out = -(-length // self.stride)  # ceil
        padded = F.pad(x, (0, 0, 1, 1))  # (L + 2, C), zero rows as Conv1d's padding
        span = self.stride * (out - 1) + 1
        cols = torch.cat(
            [padded[k : k + span : self.stride] for k in range(3)], dim=1
        )  # (L_out, 3C)
        return F.leaky_relu_(F.linear(cols, self.weight, self.bias), LEAKY_SLOPE)


class FastStudent:
    """``Student`` for one scan at a time: polar (2, N) -> StudentStep."""

    def __init__(self, student: Student, dtype: torch.dtype = torch.float32) -> None:
        student = student.eval()
        self.dtype = dtype
        self.context = student.context
        self.window = student.window
        self.depth_clip = student.depth_clip
        self.stem = [GemmUnit(u, dtype) for u in student.stem.children()]
        self.down = [
            [GemmUnit(u, dtype) for u in stage.children()] for stage in student.down.children()
        ]
        self.up = [GemmUnit(u, dtype) for u in student.up.children()]
        self.fuse = GemmUnit(student.fuse, dtype)
        head = student.head
        self.head_weight = head.weight.detach()[:, :, 0].to(dtype).clone()  # (3, w)
        self.head_bias = torch.zeros(3) if head.bias is None else head.bias.detach()
        self.head_bias = self.head_bias.to(dtype).clone()  # (3,)

    def features(self, polar: torch.Tensor) -> torch.Tensor:
        """(2, N) -> (N, 2 * context + 1): ``student.beam_features``, channels-last."""
        features = beam_features(polar[None], self.context, self.window, self.depth_clip)
        return features[0].T  # (N, F)

    def step(self, polar: torch.Tensor) -> StudentStep:
        """polar (2, N): a scan's ranges and bearings."""
        x = self.features(polar.float()).to(self.dtype)  # (N, F)
        for unit in self.stem:
            x = unit(x)
        levels = [x]  # (N, w)
        for stage in self.down:
            for unit in stage:
                x = unit(x)
            levels.append(x)  # (ceil(N / 2^i), c_i)
        out = levels[-1]
        for i in range(len(self.up) - 1, -1, -1):
            coarse = self.up[i](out).repeat_interleave(2, dim=0)  # (2 N_{i+1}, c_i)
            out = levels[i] + coarse[: levels[i].shape[0]]
        head = F.linear(self.fuse(out), self.head_weight, self.head_bias).float()  # (N, 3)
        return StudentStep(head[:, 0].sigmoid(), head[:, 1:])
