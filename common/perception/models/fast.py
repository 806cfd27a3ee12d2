"""Fast inference for DROW3 and DR-SPAAM: one scan's cutouts as one batch (issue 3, item 7).

The plain networks run every Conv1d -> BatchNorm -> LeakyReLU as three passes over
(B, C, L) tensors. Here BatchNorm is folded into the convolution once, activations stay
channels-last (B, L, C) from the first layer to the heads, and each unit is one oneDNN
call with the LeakyReLU fused as a post-op: a direct convolution where cutouts are long
(L >= 14), an im2col GEMM where they are short or have one channel (measured faster there,
see bench/inference_speed.py). In bfloat16 these run on the CPU's AMX/AVX512-BF16 units.
A scan's cutouts go through the convolutions a few hundred at a time, so that activations
stay in cache between layers.

DR-SPAAM attends to 2h + 1 neighbours per cutout; the reference multiplies a dense (N, N)
masked matrix with the memory (4.3 G multiply-adds per 1091-beam scan, a fifth of the
network's), here a block-banded one does the same sum (0.3 G).

Inference only: parameters are copied at compile time, later changes to the module are not
seen, and results are inference tensors.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from common.perception.models.blocks import LEAKY_SLOPE, CutoutNet
from common.perception.models.dr_spaam import DRSPAAM, SpatialAttentionMemory
from common.perception.models.drow3 import DROW3

Kernel = Literal["conv", "gemm", "generic"]
# Shortest cutout length at which oneDNN's direct convolution beats im2col + GEMM.
MIN_CONV_LENGTH = 14
# Rows per block of the banded attention matmul: larger wastes work on zeros, smaller
# makes the matmuls too small to run at full speed.
BAND_BLOCK_ROWS = 64
# Cutouts per pass through the convolutions: a chunk's activations stay in the L2 caches
# (block 1 output: 256 x 56 x 128 bf16 = 3.7 MB) instead of streaming through memory.
CHUNK = 256


class FastStep(NamedTuple):
    cls_prob: torch.Tensor  # (N,) float32
    reg: torch.Tensor  # (N, 2) float32
    memory: torch.Tensor | None  # DR-SPAAM: (N, L/4, 256) channels-last, for the next scan


def fold_batchnorm(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight (C_out, C_in, K) and bias (C_out,) with eval-mode BN folded in, float32."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("BatchNorm without running statistics cannot be folded")
    scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)  # (C_out,)
    conv_bias = conv.bias.double() if conv.bias is not None else 0.0
    weight = conv.weight.double() * scale[:, None, None]
    bias = (conv_bias - bn.running_mean.double()) * scale + bn.bias.double()
    return weight.float(), bias.float()


def uses_onednn(device: torch.device, dtype: torch.dtype) -> bool:
    """oneDNN's fused kernels exist for CPU tensors in float32, and bfloat16 where supported."""
    if device.type != "cpu" or not torch._C._has_mkldnn:
        return False
    return dtype == torch.float32 or (
        dtype == torch.bfloat16 and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )


class ConvUnit:
    """Conv1d (odd kernel, same padding), BN folded, LeakyReLU: (B, L, C_in) -> (B, L, C_out)."""

    def __init__(
        self, weight: torch.Tensor, bias: torch.Tensor, kernel: Kernel, dtype: torch.dtype
    ) -> None:
        self.c_out, self.c_in, self.size = weight.shape
        self.kernel = kernel
        self.bias = bias.to(dtype)
        if kernel == "gemm":
            # Columns ordered (tap, channel), as the im2col below lays them out.
            self.weight = weight.permute(0, 2, 1).reshape(self.c_out, -1).to(dtype).contiguous()
        else:
            self.weight = (
                weight.unsqueeze(2).to(dtype).contiguous(memory_format=torch.channels_last)
            )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        b, length, _ = x.shape
        if self.kernel == "gemm":
            return self._gemm(x).view(b, length, self.c_out)
        x4 = x.view(b, 1, length, self.c_in).permute(0, 3, 1, 2)  # (B, C, 1, L) channels-last
        pad = [0, self.size // 2]
        if self.kernel == "conv":
            y = torch.ops.mkldnn._convolution_pointwise(
                x4, self.weight, self.bias, pad, [1, 1], [1, 1], 1, "leaky_relu", [LEAKY_SLOPE], ""
            )
        else:
            y = F.leaky_relu_(F.conv2d(x4, self.weight, self.bias, padding=pad), LEAKY_SLOPE)
        return y.permute(0, 2, 3, 1).reshape(b, length, self.c_out)

    def _gemm(self, x: torch.Tensor) -> torch.Tensor:
        """im2col, then one GEMM: (B, L, C) -> (B*L, C_out)."""
        b, length, c = x.shape
        cols = x.new_empty(b, length, self.size, c)  # tap k of position l: x[l + k - K//2]
        for k in range(self.size):
            shift = k - self.size // 2
            start, stop = max(0, -shift), length - max(0, shift)  # where x[l + shift] exists
            cols[:, start:stop, k] = x[:, start + shift : stop + shift]
            cols[:, :start, k] = 0.0  # the zero padding
            cols[:, stop:, k] = 0.0
        return torch.ops.mkldnn._linear_pointwise(
            cols.view(b * length, -1), self.weight, self.bias, "leaky_relu", [LEAKY_SLOPE], ""
        )


class DenseUnit:
    """Linear with BN folded, then LeakyReLU: (M, D) -> (M, E); DR-SPAAM's embedding."""

    def __init__(
        self, weight: torch.Tensor, bias: torch.Tensor, onednn: bool, dtype: torch.dtype
    ) -> None:
        self.weight = weight.to(dtype).contiguous()
        self.bias = bias.to(dtype)
        self.onednn = onednn

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.onednn:
            return torch.ops.mkldnn._linear_pointwise(
                x, self.weight, self.bias, "leaky_relu", [LEAKY_SLOPE], ""
            )
        return F.leaky_relu_(F.linear(x, self.weight, self.bias), LEAKY_SLOPE)


def max_pool_2(x: torch.Tensor) -> torch.Tensor:
    """Max-pool by 2 along the length, floor as in max_pool1d: (B, L, C) -> (B, L // 2, C)."""
    even = 2 * (x.shape[1] // 2)
    return torch.maximum(x[:, 0:even:2], x[:, 1:even:2])


def choose_kernel(length: int, c_in: int, onednn: bool) -> Kernel:
    if not onednn:
        return "generic"
    return "conv" if length >= MIN_CONV_LENGTH and c_in > 1 else "gemm"


def conv_and_bn(unit: nn.Module) -> tuple[nn.Conv1d, nn.BatchNorm1d]:
    """The Conv1d and BatchNorm1d of a conv_unit (or of DR-SPAAM's gate)."""
    conv, bn = (unit[0], unit[1]) if isinstance(unit, nn.Sequential) else (None, None)
    if not (isinstance(conv, nn.Conv1d) and isinstance(bn, nn.BatchNorm1d)):
        raise TypeError(f"expected Conv1d -> BatchNorm1d -> LeakyReLU, got {unit}")
    return conv, bn


def compile_block(
    block: nn.Module, length: int, onednn: bool, dtype: torch.dtype
) -> list[ConvUnit]:
    """A conv_block's units, for inputs of the given length."""
    units = []
    for unit in block.children():
        conv, bn = conv_and_bn(unit)
        weight, bias = fold_batchnorm(conv, bn)
        units.append(ConvUnit(weight, bias, choose_kernel(length, conv.in_channels, onednn), dtype))
    return units


def head_weights(net: CutoutNet) -> tuple[torch.Tensor, torch.Tensor]:
    """Both 1x1 heads as one (128 -> 3) float32 linear map: cls logit, then dx, dy."""
    heads = (net.conv_cls, net.conv_reg)
    if any(h.bias is None for h in heads):
        raise ValueError("the heads must have biases, as the release's do")
    weight = torch.cat([h.weight for h in heads])[:, :, 0].float()  # (3, 128)
    bias = torch.cat([h.bias for h in heads if h.bias is not None]).float()
    return weight, bias


class FastCutoutNet:
    """Blocks 1-4 and the heads of a CutoutNet, channels-last, in `dtype`."""

    def __init__(self, net: CutoutNet, num_pts: int, dtype: torch.dtype) -> None:
        device = net.conv_cls.weight.device
        onednn = uses_onednn(device, dtype)
        lengths = [num_pts // 2**i for i in range(4)]  # before blocks 1-4
        blocks = [net.conv_block_1, net.conv_block_2, net.conv_block_3, net.conv_block_4]
        self.blocks = [
            compile_block(block, length, onednn, dtype)
            for block, length in zip(blocks, lengths, strict=True)
        ]
        self.dtype = dtype
        self.onednn = onednn
        self.head_weight, self.head_bias = head_weights(net)

    def low_features(self, cutouts: torch.Tensor) -> torch.Tensor:
        """Blocks 1-2: (M, L) -> (M, L/4, 256)."""
        x = cutouts.to(self.dtype).unsqueeze(2)  # (M, L, 1)
        for block in self.blocks[:2]:
            x = max_pool_2(run_units(block, x))
        return x

    def pooled_features(self, features: torch.Tensor) -> torch.Tensor:
        """Blocks 3-4 and the average pool: (M, L/4, 256) -> (M, 128) float32."""
        x = max_pool_2(run_units(self.blocks[2], features))
        return run_units(self.blocks[3], x).float().mean(dim=1)

    def heads(self, pooled: torch.Tensor) -> FastStep:
        """(M, 128) -> probabilities and offsets."""
        out = torch.addmm(self.head_bias, pooled, self.head_weight.t())  # (M, 3)
        return FastStep(out[:, 0].sigmoid(), out[:, 1:].contiguous(), None)


def in_chunks(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """fn over CHUNK cutouts at a time, the results concatenated."""
    return torch.cat([fn(chunk) for chunk in torch.split(x, CHUNK)])


def run_units(units: list[ConvUnit], x: torch.Tensor) -> torch.Tensor:
    for unit in units:
        x = unit(x)
    return x


def as_sequence(cutouts: torch.Tensor) -> torch.Tensor:
    """(N, L) or (N, T, L) -> (N, T, L)."""
    if cutouts.dim() == 2:
        return cutouts.unsqueeze(1)
    if cutouts.dim() != 3:
        raise ValueError(f"cutouts must be (N, L) or (N, T, L), got {tuple(cutouts.shape)}")
    return cutouts


class FastDROW3:
    """DROW3 on one scan's cutouts (N, L) or T scans' (N, T, L) -> cls_prob (N,), reg (N, 2)."""

    def __init__(self, model: DROW3, dtype: torch.dtype = torch.bfloat16) -> None:
        # DROW3 has no cutout length of its own: the release's 56 only picks the kernels.
        self.net = FastCutoutNet(model, num_pts=56, dtype=dtype)

    @torch.inference_mode()
    def __call__(self, cutouts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net.heads(in_chunks(self.pooled_features, as_sequence(cutouts)))
        return out.cls_prob, out.reg

    def pooled_features(self, cutouts: torch.Tensor) -> torch.Tensor:
        """All blocks, the T scans' features summed after block 2: (M, T, L) -> (M, 128)."""
        m, t, length = cutouts.shape
        feats = self.net.low_features(cutouts.reshape(m * t, length))  # (M*T, L/4, 256)
        feats = feats.view(m, t, *feats.shape[1:]).sum(dim=1) if t > 1 else feats
        return self.net.pooled_features(feats)

    def step(self, cutouts: torch.Tensor, memory: torch.Tensor | None = None) -> FastStep:
        """The streaming interface DR-SPAAM has; DROW3 keeps no state."""
        prob, reg = self(cutouts)
        return FastStep(prob, reg, None)


def neighbour_weights(
    queries: torch.Tensor, keys: torch.Tensor, half: int, panoramic: bool
) -> torch.Tensor:
    """Softmax over each cutout's neighbours i-h..i+h: embeddings (N, E) -> weights (N, 2h+1).

    Column k is neighbour i + k - h, wrapped modulo N on a panorama; a neighbour outside the
    scan, or one a panorama of fewer than 2h + 1 cutouts already counted, gets weight 0,
    as in the reference's boolean mask.
    """
    n, width = queries.shape[0], 2 * half + 1
    device = queries.device
    extended = keys[(torch.arange(n + 2 * half, device=device) - half) % n]  # (N + 2h, E)
    # One offset at a time: N x W dot products without an (N, W, E) gather.
    sim = torch.stack([(queries * extended[k : k + n]).sum(1) for k in range(width)], 1)
    offsets = torch.arange(-half, half + 1, device=device)  # (W,)
    if panoramic:
        valid = (offsets + half < n).expand(n, width)
    else:
        neighbours = torch.arange(n, device=device).unsqueeze(1) + offsets  # (N, W)
        valid = (neighbours >= 0) & (neighbours < n)
    return sim.masked_fill(~valid, float("-inf")).softmax(dim=1)


def banded_attend(weights: torch.Tensor, values: torch.Tensor, half: int) -> torch.Tensor:
    """sum_k weights[i, k] * values[(i + k - h) mod N]: (N, W), (N, D) -> (N, D).

    Rows go in blocks of R: block b needs value rows b*R - h .. b*R + R + h - 1, a slice of
    the values themselves except where it wraps (first and last blocks), so the band is a
    series of dense (R, R + W - 1) x (R + W - 1, D) matmuls that copy no values.
    """
    n, width = weights.shape
    rows = BAND_BLOCK_ROWS
    blocks = math.ceil(n / rows)
    span = rows + width - 1
    band = weights.new_zeros(blocks, rows, span)
    # band[b, r, r + k] = weights[b*R + r, k]: a strided view of the band's diagonals.
    diagonals = band.as_strided((blocks, rows, width), (rows * span, span + 1, 1))
    diagonals.copy_(F.pad(weights, (0, 0, 0, blocks * rows - n)).view(blocks, rows, width))
    band = band.to(values.dtype)
    out = values.new_empty(blocks * rows, values.shape[1])
    for b in range(blocks):
        lo, hi = b * rows - half, b * rows + span - half
        window = values[lo:hi] if lo >= 0 and hi <= n else values[wrapped(lo, hi, n, values)]
        torch.mm(band[b], window, out=out[b * rows : (b + 1) * rows])
    return out[:n]


def wrapped(lo: int, hi: int, n: int, like: torch.Tensor) -> torch.Tensor:
    """Row indices lo .. hi - 1 modulo n."""
    return torch.arange(lo, hi, device=like.device) % n


class FastDRSPAAM:
    """DR-SPAAM: `step` runs one scan and carries the memory; calling runs (N, T, L) from empty."""

    def __init__(self, model: DRSPAAM, dtype: torch.dtype = torch.bfloat16) -> None:
        gate: SpatialAttentionMemory = model.gate
        conv, bn = conv_and_bn(gate.conv)
        num_pts = 4 * conv.kernel_size[0]
        self.net = FastCutoutNet(model, num_pts=num_pts, dtype=dtype)
        weight, bias = fold_batchnorm(conv, bn)  # (E, C, P)
        # Flattened in the channels-last order (P, C) of the memory.
        flat = weight.permute(0, 2, 1).reshape(weight.shape[0], -1)
        self.embed = DenseUnit(flat, bias, self.net.onednn, dtype)
        self.alpha = gate.alpha
        self.half = gate.window_size // 2
        self.panoramic = gate.panoramic_scan

    def attend(self, feats: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """New features and memory, both (N, P, C) -> new memory (N, P, C)."""
        n, p, c = feats.shape
        queries = self.embed(feats.reshape(n, p * c)).float()  # (N, E)
        keys = self.embed(memory.reshape(n, p * c)).float()
        weights = neighbour_weights(queries, keys, self.half, self.panoramic)  # (N, W)
        attended = banded_attend(weights, memory.reshape(n, p * c), self.half).view(n, p, c)
        return attended.lerp_(feats, self.alpha)  # in place: a fresh 8 MB output costs page faults

    @torch.inference_mode()
    def step(self, cutouts: torch.Tensor, memory: torch.Tensor | None = None) -> FastStep:
        """One scan's cutouts (N, L) and the previous step's memory (None: empty)."""
        if cutouts.dim() != 2:
            raise ValueError(f"step takes one scan's cutouts (N, L), got {tuple(cutouts.shape)}")
        feats = in_chunks(self.net.low_features, cutouts)  # (N, P, C)
        if memory is not None:
            if memory.shape != feats.shape:
                raise ValueError(
                    f"memory {tuple(memory.shape)} is not of this scan's {feats.shape}"
                )
            feats = self.attend(feats, memory.to(feats.dtype))
        out = self.net.heads(in_chunks(self.net.pooled_features, feats))
        return FastStep(out.cls_prob, out.reg, feats)

    def __call__(self, cutouts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, L) or (N, T, L), oldest scan first, from an empty memory."""
        x = as_sequence(cutouts)
        memory = None
        for t in range(x.shape[1]):
            out = self.step(x[:, t], memory)
            memory = out.memory
        return out.cls_prob, out.reg


FastNetwork = FastDROW3 | FastDRSPAAM


def compile_for_inference(
    model: DROW3 | DRSPAAM, dtype: torch.dtype = torch.bfloat16
) -> FastNetwork:
    """The fast path of an eval-mode network, on the network's device, computing in `dtype`.

    bfloat16 needs a CPU with AVX512-BF16 (or a GPU) to be fast; float32 gives the same
    numbers as the plain network to float rounding.
    """
    if model.training:
        raise ValueError("compile_for_inference needs an eval-mode network (BN statistics)")
    if isinstance(model, DRSPAAM):
        return FastDRSPAAM(model, dtype)
    return FastDROW3(model, dtype)
