"""DROW3 and DR-SPAAM: shapes, release parameter names, gradients, streaming == batched."""

from __future__ import annotations

import pytest
import torch

from common.perception.models import DROW3, DRSPAAM

B, N, T, L = 2, 40, 3, 56


def test_release_parameter_counts_and_names() -> None:
    drow, spaam = DROW3().state_dict(), DRSPAAM().state_dict()
    assert sum(v.numel() for v in drow.values()) == 1_522_894
    assert sum(v.numel() for v in spaam.values()) == 1_982_287
    assert "conv_block_4.1.1.running_var" in drow and "conv_cls.weight" in drow
    assert spaam["gate.conv.0.weight"].shape == (128, 256, 14)
    assert set(spaam) - set(drow) == {k for k in spaam if k.startswith("gate.")}


@pytest.mark.parametrize("net", [DROW3(), DRSPAAM()])
def test_output_shapes(net: torch.nn.Module) -> None:
    out = net.eval()(torch.randn(B, N, T, L))
    assert out.cls_logits.shape == (B, N, 1) and out.reg.shape == (B, N, 2)
    assert out[0] is out.cls_logits


@pytest.mark.parametrize("net", [DROW3(), DRSPAAM()])
def test_gradients_reach_every_parameter(net: torch.nn.Module) -> None:
    net.train()
    out = net(torch.randn(B, N, T, L))
    (out.cls_logits.sum() + out.reg.square().sum()).backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_dr_spaam_streaming_equals_batched_call() -> None:
    torch.manual_seed(0)
    net = DRSPAAM(window_size=17, panoramic_scan=True).eval()
    x = torch.randn(1, N, 5, L)
    with torch.no_grad():
        batched = net(x)
        memory = None
        for t in range(x.shape[2]):
            streamed = net.step(x[:, :, t, :], memory)
            memory = streamed.memory
    torch.testing.assert_close(streamed.cls_logits, batched.cls_logits)
    torch.testing.assert_close(streamed.reg, batched.reg)


def test_dr_spaam_memory_matters_and_window_limits_it() -> None:
    torch.manual_seed(1)
    net = DRSPAAM(window_size=3).eval()
    x = torch.randn(1, N, 2, L)
    with torch.no_grad():
        two = net(x).cls_logits
        one = net(x[:, :, 1:, :]).cls_logits
        changed = x.clone()
        changed[:, 0, 0, :] += 5.0  # an old cutout far from cutout 20
        moved = net(changed).cls_logits
    assert not torch.allclose(one, two)
    assert torch.equal(moved[:, 20], two[:, 20])  # outside its 3-cutout window
    assert not torch.equal(moved[:, 1], two[:, 1])


def test_panoramic_window_wraps_only_at_inference() -> None:
    net = DRSPAAM(window_size=5, panoramic_scan=True)
    mask_eval = net.eval().gate.neighbour_mask(10, torch.device("cpu"))
    mask_train = net.train().gate.neighbour_mask(10, torch.device("cpu"))
    assert mask_eval[0].nonzero().flatten().tolist() == [0, 1, 2, 8, 9]
    assert mask_train[0].nonzero().flatten().tolist() == [0, 1, 2]


def test_dr_spaam_rejects_empty_sequence() -> None:
    with pytest.raises(ValueError, match="at least one scan"):
        DRSPAAM().eval()(torch.zeros(1, N, 0, L))
