"""SPEC 6 losses against closed forms: BCE, partially Huberised BCE, regression, ignore codes."""

from __future__ import annotations

import math

import pytest
import torch

from trainer.losses import ClsLossKind, cls_loss, detection_loss, partially_huberised_bce, reg_loss

TAU = 5.0
LOG_TAU_PLUS_1 = math.log(TAU) + 1.0


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def one(value: float) -> torch.Tensor:
    return torch.tensor([[value]], dtype=torch.float64)


@pytest.mark.parametrize(
    ("p", "t", "expected"),
    [
        (0.1, 1.0, LOG_TAU_PLUS_1 - TAU * 0.1),  # positive, linear branch (p <= 1/tau)
        (0.5, 1.0, -math.log(0.5)),  # positive, log branch
        (0.9, 0.0, LOG_TAU_PLUS_1 - TAU * 0.1),  # negative: l+(1 - p) in its linear branch
        (0.3, 0.0, -math.log(0.7)),  # negative, log branch
        (0.1, 0.3, 0.3 * (LOG_TAU_PLUS_1 - TAU * 0.1) + 0.7 * -math.log(0.9)),  # soft target
    ],
)
def test_huberised_matches_closed_form(p: float, t: float, expected: float) -> None:
    got = cls_loss(one(logit(p)), one(t), kind="huber", tau=TAU)
    assert got.item() == pytest.approx(expected, rel=1e-12)


def test_huberised_is_continuous_at_one_over_tau() -> None:
    x = torch.tensor([[logit(1.0 / TAU) - 1e-7, logit(1.0 / TAU) + 1e-7]], dtype=torch.float64)
    x.requires_grad_(True)
    loss = partially_huberised_bce(x, torch.ones_like(x), TAU)
    assert loss[0, 0].item() == pytest.approx(math.log(TAU), abs=1e-6)
    assert loss[0, 1].item() == pytest.approx(math.log(TAU), abs=1e-6)
    (grad,) = torch.autograd.grad(loss.sum(), x)
    # The linear piece is the tangent of -log p, so the slope matches too.
    assert grad[0, 0].item() == pytest.approx(grad[0, 1].item(), abs=1e-5)


def test_bce_equals_cross_entropy_of_sigmoid() -> None:
    x = torch.linspace(-4.0, 4.0, 9, dtype=torch.float64).view(1, -1)
    t = torch.linspace(0.0, 1.0, 9, dtype=torch.float64).view(1, -1)
    p = torch.sigmoid(x)
    expected = -(t * p.log() + (1 - t) * (1 - p).log()).mean()
    assert cls_loss(x, t, kind="bce").item() == pytest.approx(expected.item(), rel=1e-12)


@pytest.mark.parametrize("kind", ["bce", "huber"])
def test_ignore_codes_take_no_part(kind: ClsLossKind) -> None:
    target = torch.tensor([[1.0, 0.0, -1.0, -2.0, 1.0]])
    logits = torch.tensor([[0.3, -1.2, 7.0, -9.0, 2.5]], requires_grad=True)
    loss = cls_loss(logits, target, kind=kind)
    kept = torch.tensor([0, 1, 4])
    alone = cls_loss(logits[:, kept].detach(), target[:, kept], kind=kind)
    assert loss.item() == pytest.approx(alone.item(), rel=1e-6)
    (grad,) = torch.autograd.grad(loss, logits)
    assert grad[0, 2] == 0 and grad[0, 3] == 0 and (grad[0, kept] != 0).all()


def test_integer_targets_are_accepted() -> None:
    logits = torch.tensor([[0.5, -0.5, 3.0]])
    hard = torch.tensor([[1, 0, -2]])
    assert cls_loss(logits, hard).item() == pytest.approx(cls_loss(logits, hard.float()).item())


@pytest.mark.parametrize("kind", ["bce", "huber"])
def test_gradients_finite_at_extreme_logits(kind: ClsLossKind) -> None:
    logits = torch.tensor([[50.0, -50.0, 50.0, -50.0]], requires_grad=True)
    target = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    loss = cls_loss(logits, target, kind=kind)
    torch.autograd.backward(loss)
    assert torch.isfinite(loss)
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


def test_huberised_is_bounded_for_confident_mistakes_bce_is_not() -> None:
    confidently_wrong = one(-50.0)
    label = one(1.0)
    assert cls_loss(confidently_wrong, label, kind="huber").item() <= LOG_TAU_PLUS_1
    assert cls_loss(confidently_wrong, label, kind="bce").item() == pytest.approx(50.0)


def test_no_valid_points_gives_zero_with_a_graph() -> None:
    logits = torch.randn(2, 3, requires_grad=True)
    loss = cls_loss(logits, torch.full((2, 3), -2.0), kind="huber")
    torch.autograd.backward(loss)
    assert loss.item() == 0.0 and logits.grad is not None and (logits.grad == 0).all()


def test_shape_mismatch_is_refused_rather_than_broadcast() -> None:
    with pytest.raises(ValueError, match="shape"):
        cls_loss(torch.zeros(2, 5, 1), torch.zeros(2, 5))


def test_tau_must_exceed_one() -> None:
    with pytest.raises(ValueError, match="tau"):
        cls_loss(torch.zeros(1, 1), torch.ones(1, 1), kind="huber", tau=1.0)


def test_unknown_kind_is_refused() -> None:
    with pytest.raises(ValueError, match="kind"):
        cls_loss(torch.zeros(1, 1), torch.ones(1, 1), kind="focal")  # type: ignore[arg-type]


def test_reg_loss_is_mean_norm_over_points_near_people() -> None:
    cls_target = torch.tensor([[1.0, -1.0, 0.0, -2.0]])
    target = torch.zeros(1, 4, 2)
    pred = torch.tensor([[[3.0, 4.0], [0.0, 1.0], [9.0, 9.0], [7.0, 7.0]]])
    # Norms 5 and 1 for the supervised points; the 0 and -2 points are not supervised.
    assert reg_loss(pred, target, cls_target).item() == pytest.approx(3.0)


def test_reg_loss_ignores_garbage_targets_and_has_finite_gradients_at_zero_error() -> None:
    cls_target = torch.tensor([[1.0, 0.0, -2.0]])
    target = torch.tensor([[[1.0, 2.0], [math.nan, math.nan], [math.inf, 0.0]]])
    pred = torch.tensor([[[1.0, 2.0], [0.0, 0.0], [0.0, 0.0]]], requires_grad=True)
    loss = reg_loss(pred, target, cls_target)
    torch.autograd.backward(loss)
    assert loss.item() == 0.0
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_reg_loss_without_people_is_zero_and_differentiable() -> None:
    pred = torch.randn(2, 6, 2, requires_grad=True)
    loss = reg_loss(pred, torch.zeros(2, 6, 2), torch.zeros(2, 6))
    torch.autograd.backward(loss)
    assert loss.item() == 0.0 and pred.grad is not None and (pred.grad == 0).all()


def test_detection_loss_sums_weighted_parts() -> None:
    gen = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 7, 1, generator=gen)
    reg = torch.randn(2, 7, 2, generator=gen)
    cls_target = torch.tensor([[1.0, 0.0, -1.0, -2.0, 0.0, 1.0, 0.0]]).repeat(2, 1)
    reg_target = torch.randn(2, 7, 2, generator=gen)
    parts = detection_loss(logits, reg, cls_target, reg_target, kind="huber", cls_weight=0.3)
    assert parts.cls.item() == pytest.approx(
        cls_loss(logits.squeeze(-1), cls_target, kind="huber").item()
    )
    assert parts.reg.item() == pytest.approx(reg_loss(reg, reg_target, cls_target).item())
    assert parts.total.item() == pytest.approx(parts.reg.item() + 0.3 * parts.cls.item())
