"""The fast path (common.perception.models.fast) computes what the plain networks compute."""

from __future__ import annotations

from typing import TypeVar

import pytest
import torch
from torch import nn

from common.perception.models import DROW3, DRSPAAM
from common.perception.models.fast import (
    ConvUnit,
    Kernel,
    banded_attend,
    compile_for_inference,
    fold_batchnorm,
    neighbour_weights,
)

N, L = 40, 56
BF16_PROB_ATOL = 2e-2
M = TypeVar("M", bound=nn.Module)


def randomise_batchnorm(model: M, seed: int) -> M:
    """Non-trivial BN statistics and affine parameters, so that folding them is tested."""
    gen = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm1d):
            assert m.running_mean is not None and m.running_var is not None
            size = m.num_features
            m.running_mean.copy_(torch.rand(size, generator=gen) - 0.5)
            m.running_var.copy_(0.5 + 1.5 * torch.rand(size, generator=gen))
            m.weight.data.copy_(0.5 + torch.rand(size, generator=gen))
            m.bias.data.copy_(0.4 * torch.rand(size, generator=gen) - 0.2)
    return model.eval()


def cutouts(seed: int, *shape: int) -> torch.Tensor:
    """Cutout-like values: normalised ranges in [-1, 1], many at the clip limits."""
    gen = torch.Generator().manual_seed(seed)
    return (1.5 * torch.randn(*shape, generator=gen)).clamp(-1.0, 1.0)


def eager(model: DROW3 | DRSPAAM, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plain network on one scan's cutouts (N, T, L) -> prob (N,), reg (N, 2)."""
    with torch.no_grad():
        out = model(x.unsqueeze(0))
    return out.cls_logits[0, :, 0].sigmoid(), out.reg[0]


def test_folded_batchnorm_equals_conv_then_bn() -> None:
    torch.manual_seed(0)
    conv, bn = nn.Conv1d(8, 16, 3, padding=1), nn.BatchNorm1d(16)
    randomise_batchnorm(bn, 1)
    x = torch.randn(5, 8, 20)
    weight, bias = fold_batchnorm(conv, bn)
    with torch.no_grad():
        torch.testing.assert_close(
            nn.functional.conv1d(x, weight, bias, padding=1), bn(conv(x)), atol=1e-5, rtol=1e-5
        )


@pytest.mark.parametrize("c_in", [1, 24])
def test_conv_kernels_agree_with_conv1d(c_in: int) -> None:
    torch.manual_seed(2)
    weight, bias = torch.randn(32, c_in, 3), torch.randn(32)
    x = torch.randn(6, 14, c_in)  # (B, L, C) channels-last
    expected = nn.functional.leaky_relu(
        nn.functional.conv1d(x.transpose(1, 2), weight, bias, padding=1), 0.1
    ).transpose(1, 2)
    kernels: list[Kernel] = ["gemm", "generic", "conv"] if c_in > 1 else ["gemm", "generic"]
    for kernel in kernels:
        got = ConvUnit(weight, bias, kernel, torch.float32)(x.contiguous())
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5, msg=kernel)


@pytest.mark.parametrize("n", [5, 64, 70])
@pytest.mark.parametrize("panoramic", [True, False])
def test_banded_attention_equals_dense_masked_softmax(n: int, panoramic: bool) -> None:
    torch.manual_seed(3)
    half, dim = 3, 10
    queries, keys, values = torch.randn(n, 4), torch.randn(n, 4), torch.randn(n, dim)
    weights = neighbour_weights(queries, keys, half, panoramic)
    got = banded_attend(weights, values, half)

    idx = torch.arange(n).unsqueeze(1) + torch.arange(-half, half + 1)  # the reference mask
    idx = idx % n if panoramic else idx.clamp(0, n - 1)
    mask = torch.zeros(n, n, dtype=torch.bool).scatter_(1, idx, True)
    dense = (queries @ keys.T).masked_fill(~mask, float("-inf")).softmax(-1)
    torch.testing.assert_close(got, dense @ values, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("time_steps", [1, 2])
def test_drow3_fast_matches_eager(time_steps: int) -> None:
    torch.manual_seed(4)
    model = randomise_batchnorm(DROW3(), 5)
    x = cutouts(6, N, time_steps, L)
    prob, reg = eager(model, x)
    fast_prob, fast_reg = compile_for_inference(model, torch.float32)(x)
    torch.testing.assert_close(fast_prob, prob, atol=1e-4, rtol=0)
    torch.testing.assert_close(fast_reg, reg, atol=1e-4, rtol=1e-4)
    bf_prob, bf_reg = compile_for_inference(model, torch.bfloat16)(x)
    assert bf_prob.dtype == torch.float32 and bf_reg.shape == (N, 2)
    assert (bf_prob - prob).abs().max() < BF16_PROB_ATOL
    assert (bf_reg - reg).abs().max() < 2e-2 * (1.0 + reg.abs().max())


def test_drow3_accepts_one_scan_without_time_axis() -> None:
    model = randomise_batchnorm(DROW3(), 7)
    fast = compile_for_inference(model, torch.float32)
    x = cutouts(8, N, L)
    torch.testing.assert_close(fast(x)[0], fast(x.unsqueeze(1))[0])
    with pytest.raises(ValueError, match="cutouts must be"):
        fast(x[0])


@pytest.mark.parametrize(
    ("n", "window", "panoramic"), [(N, 17, True), (10, 17, True), (N, 7, False)]
)
def test_dr_spaam_streaming_fast_matches_eager_step(n: int, window: int, panoramic: bool) -> None:
    """Across scans, memory and outputs follow the plain step (10 < 17: the window wraps over)."""
    torch.manual_seed(9)
    model = randomise_batchnorm(DRSPAAM(window_size=window, panoramic_scan=panoramic), 10)
    fp32, bf16 = (compile_for_inference(model, dt) for dt in (torch.float32, torch.bfloat16))
    scans = cutouts(11, 3, n, L)
    memory = fast_memory = bf_memory = None
    for scan in scans:
        with torch.no_grad():
            ref = model.step(scan.unsqueeze(0), memory)
        memory = ref.memory
        fast = fp32.step(scan, fast_memory)
        bf = bf16.step(scan, bf_memory)
        fast_memory, bf_memory = fast.memory, bf.memory
        assert fast_memory is not None
        torch.testing.assert_close(fast_memory, memory[0].transpose(1, 2), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(
            fast.cls_prob, ref.cls_logits[0, :, 0].sigmoid(), atol=1e-4, rtol=0
        )
        torch.testing.assert_close(fast.reg, ref.reg[0], atol=1e-4, rtol=1e-4)
        assert (bf.cls_prob - ref.cls_logits[0, :, 0].sigmoid()).abs().max() < BF16_PROB_ATOL


def test_dr_spaam_call_runs_a_sequence_from_empty_memory() -> None:
    model = randomise_batchnorm(DRSPAAM(window_size=17, panoramic_scan=True), 12)
    x = cutouts(13, N, 3, L)
    prob, reg = eager(model, x)
    fast_prob, fast_reg = compile_for_inference(model, torch.float32)(x)
    torch.testing.assert_close(fast_prob, prob, atol=1e-4, rtol=0)
    torch.testing.assert_close(fast_reg, reg, atol=1e-4, rtol=1e-4)


def test_misuse_is_refused() -> None:
    with pytest.raises(ValueError, match="eval-mode"):
        compile_for_inference(DROW3().train())
    fast = compile_for_inference(randomise_batchnorm(DRSPAAM(), 14), torch.float32)
    memory = fast.step(cutouts(15, N, L)).memory
    with pytest.raises(ValueError, match="memory"):
        fast.step(cutouts(16, N + 1, L), memory)
    with pytest.raises(ValueError, match="one scan"):
        fast.step(cutouts(17, N, 2, L), None)
