"""Mixup pairing, lambdas and ignore rule; the two-step update; the learning-rate schedule."""

from __future__ import annotations

import copy
from functools import partial

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from trainer.losses import cls_loss, reg_loss
from trainer.mixup import (
    IGNORED,
    MixupConfig,
    TrainBatch,
    mix_batch,
    mixup_step,
    partner_indices,
)
from trainer.schedule import (
    TrainSchedule,
    fractional_epoch,
    learning_rate,
    make_optimizer,
    set_learning_rate,
)

B, N, T, L = 5, 12, 2, 4


def random_batch(seed: int) -> TrainBatch:
    gen = torch.Generator().manual_seed(seed)
    codes = torch.tensor([1.0, 0.0, -1.0, -2.0])
    cls_target = codes[torch.randint(0, 4, (B, N), generator=gen)]  # (B, N)
    return TrainBatch(
        cutouts=torch.rand(B, N, T, L, generator=gen) * 2 - 1,
        cls_target=cls_target,
        reg_target=torch.randn(B, N, 2, generator=gen) * 0.3,
    )


# --- mixing a batch ---


def test_shapes_dtype_and_lambda_mix_of_cutouts_and_targets() -> None:
    batch = random_batch(0)
    mixed = mix_batch(batch.cutouts, batch.cls_target, np.random.default_rng(1))
    assert mixed.cutouts.shape == (B, N, T, L) and mixed.cutouts.dtype == torch.float32
    assert mixed.cls_target.shape == mixed.valid.shape == (B, N)
    lam, partner = mixed.lam, mixed.partner
    expected_x = (
        lam.view(-1, 1, 1, 1) * batch.cutouts + (1 - lam.view(-1, 1, 1, 1)) * batch.cutouts[partner]
    )
    torch.testing.assert_close(mixed.cutouts, expected_x)
    t = batch.cls_target
    expected_t = lam.view(-1, 1) * t + (1 - lam.view(-1, 1)) * t[partner]
    torch.testing.assert_close(mixed.cls_target[mixed.valid], expected_t[mixed.valid])
    assert ((mixed.cls_target[mixed.valid] >= 0) & (mixed.cls_target[mixed.valid] <= 1)).all()


def test_point_invalid_in_either_scan_is_ignored() -> None:
    batch = random_batch(2)
    mixed = mix_batch(batch.cutouts, batch.cls_target, np.random.default_rng(3))
    t = batch.cls_target
    expected_valid = (t >= 0) & (t[mixed.partner] >= 0)
    assert torch.equal(mixed.valid, expected_valid)
    assert (mixed.cls_target[~expected_valid] == IGNORED).all()
    # Both a -1 and a -2 occur, and some invalid points are valid in their own scan.
    assert (t == -1).any() and (t == -2).any() and ((t >= 0) & ~expected_valid).any()


def test_ignored_mixed_points_take_no_part_in_the_cls_loss() -> None:
    batch = random_batch(4)
    mixed = mix_batch(batch.cutouts, batch.cls_target, np.random.default_rng(5))
    logits = torch.randn(B, N)
    soft_only = cls_loss(logits[mixed.valid].view(1, -1), mixed.cls_target[mixed.valid].view(1, -1))
    assert cls_loss(logits, mixed.cls_target).item() == pytest.approx(soft_only.item())


@pytest.mark.parametrize("batch_size", range(2, 9))
def test_partners_form_a_permutation_without_fixed_points(batch_size: int) -> None:
    rng = np.random.default_rng(batch_size)
    for _ in range(50):
        partner = partner_indices(batch_size, rng)
        assert sorted(partner.tolist()) == list(range(batch_size))
        assert (partner != np.arange(batch_size)).all()


def test_lone_scan_is_its_own_partner_and_stays_clean() -> None:
    batch = random_batch(6)
    x, t = batch.cutouts[:1], batch.cls_target[:1]
    mixed = mix_batch(x, t, np.random.default_rng(0))
    assert mixed.partner.tolist() == [0]
    torch.testing.assert_close(mixed.cutouts, x)
    assert torch.equal(mixed.valid, t >= 0)
    torch.testing.assert_close(mixed.cls_target, torch.where(t >= 0, t, IGNORED))


def test_same_seed_same_mix_other_seed_other_mix() -> None:
    batch = random_batch(7)
    first, again, other = (
        mix_batch(batch.cutouts, batch.cls_target, np.random.default_rng(seed))
        for seed in (11, 11, 12)
    )
    assert torch.equal(first.cutouts, again.cutouts)
    assert torch.equal(first.cls_target, again.cls_target)
    assert not torch.equal(first.lam, other.lam)


def test_lambdas_follow_beta_alpha_alpha() -> None:
    many = 20_000
    # float64 cutouts keep lambda in float64: in float32 about 2% of the draws round to 1.0,
    # a harmless quantisation for mixing that would blur the tail checked here.
    cutouts = torch.zeros(many, 1, 1, 1, dtype=torch.float64)
    lam = mix_batch(cutouts, torch.zeros(many, 1), np.random.default_rng(0), alpha=0.2).lam
    lam64 = lam.numpy()
    assert lam64.mean() == pytest.approx(0.5, abs=0.01)
    assert lam64.var() == pytest.approx(1 / (4 * (2 * 0.2 + 1)), abs=0.005)  # Beta(a, a)
    # U-shaped: most mass near 0 and 1, little in the middle. Reference masses from
    # scipy.stats.beta(0.2, 0.2): cdf(0.05) = 0.2910, cdf(0.6) - cdf(0.4) = 0.0645.
    assert np.mean(lam64 < 0.05) == pytest.approx(0.2910, abs=0.015)
    assert np.mean(lam64 > 0.95) == pytest.approx(0.2910, abs=0.015)
    assert np.mean((lam64 > 0.4) & (lam64 < 0.6)) == pytest.approx(0.0645, abs=0.008)


def test_mixup_config_validates() -> None:
    assert MixupConfig() == MixupConfig(alpha=0.2, w=0.7)
    with pytest.raises(ValidationError):
        MixupConfig(w=1.5)
    with pytest.raises(ValidationError):
        MixupConfig(alpha=0.0)


# --- the two-step update ---


class TinyDetector(torch.nn.Module):
    """Linear cls and reg heads over each flattened cutout: (B, N, T, L) -> (B, N, 1), (B, N, 2)."""

    def __init__(self) -> None:
        super().__init__()
        self.cls_head = torch.nn.Linear(T * L, 1)
        self.reg_head = torch.nn.Linear(T * L, 2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = x.flatten(2)  # (B, N, T*L)
        return self.cls_head(flat), self.reg_head(flat)


Params = dict[str, torch.Tensor]


def sgd_update(params: Params, loss: torch.Tensor, lr: float) -> Params:
    grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return {
        name: (p - lr * g if g is not None else p).detach().requires_grad_()
        for (name, p), g in zip(params.items(), grads, strict=True)
    }


def test_mixup_step_is_two_sgd_steps_with_the_paper_weights() -> None:
    torch.manual_seed(0)
    model = TinyDetector()
    reference = copy.deepcopy(model)
    batch, lr, w = random_batch(8), 0.5, 0.7
    huber = partial(cls_loss, kind="huber")
    optimizer = torch.optim.SGD(model.parameters(), lr=lr)

    losses = mixup_step(model, batch, optimizer, huber, np.random.default_rng(9), MixupConfig(w=w))

    def forward(params: Params, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out: tuple[torch.Tensor, torch.Tensor] = torch.func.functional_call(reference, params, x)
        return out

    theta0 = {name: p.detach().clone().requires_grad_() for name, p in reference.named_parameters()}
    logits, reg = forward(theta0, batch.cutouts)
    cls0 = huber(logits.squeeze(-1), batch.cls_target)
    reg0 = reg_loss(reg, batch.reg_target, batch.cls_target)
    theta1 = sgd_update(theta0, reg0 + (1 - w) * cls0, lr)

    mixed = mix_batch(batch.cutouts, batch.cls_target, np.random.default_rng(9))
    mixed_cls = huber(forward(theta1, mixed.cutouts)[0].squeeze(-1), mixed.cls_target)
    theta2 = sgd_update(theta1, w * mixed_cls, lr)

    for name, p in model.named_parameters():
        torch.testing.assert_close(p.detach(), theta2[name].detach())
    # The second step moves only the cls head; the first moved everything.
    assert torch.equal(theta2["reg_head.weight"], theta1["reg_head.weight"])
    assert not torch.equal(theta2["cls_head.weight"], theta1["cls_head.weight"])
    assert not torch.equal(theta1["reg_head.weight"], theta0["reg_head.weight"])
    assert losses.cls.item() == pytest.approx(cls0.item())
    assert losses.reg.item() == pytest.approx(reg0.item())
    assert losses.mixed_cls.item() == pytest.approx(mixed_cls.item())


def test_mixup_step_steps_every_parameter_twice_with_adam() -> None:
    torch.manual_seed(1)
    model = TinyDetector()
    optimizer = make_optimizer(model.parameters())
    before = [p.detach().clone() for p in model.parameters()]
    mixup_step(model, random_batch(10), optimizer, cls_loss, np.random.default_rng(0))
    for p, old in zip(model.parameters(), before, strict=True):
        assert optimizer.state[p]["step"].item() == 2
        assert not torch.equal(p.detach(), old)


# --- optimiser and learning-rate schedule ---


def test_optimizer_is_adam_with_amsgrad() -> None:
    optimizer = make_optimizer(TinyDetector().parameters())
    assert isinstance(optimizer, torch.optim.Adam)
    assert optimizer.defaults["amsgrad"] is True and optimizer.defaults["lr"] == 1e-3


def test_learning_rate_holds_then_decays_exponentially() -> None:
    schedule = partial(learning_rate, lr0=1e-3, lr1=1e-6, e0=10, e1=40)
    assert schedule(0.0) == schedule(9.99) == schedule(10.0) == 1e-3
    assert schedule(25.0) == pytest.approx(np.sqrt(1e-3 * 1e-6), rel=1e-12)
    assert schedule(40.0) == pytest.approx(1e-6, rel=1e-12) and schedule(45.0) == 1e-6
    decay = [schedule(e) for e in np.linspace(10, 40, 31)]
    ratios = np.array(decay[1:]) / np.array(decay[:-1])
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-9)  # a constant factor per epoch
    assert ratios[0] < 1


def test_learning_rate_needs_a_decay_interval() -> None:
    with pytest.raises(ValueError, match="decay"):
        learning_rate(1.0, e0=5, e1=5)


def test_fractional_epoch_and_setting_the_rate() -> None:
    assert fractional_epoch(3, 25, 100) == 3.25
    model = TinyDetector()
    optimizer = torch.optim.Adam(
        [{"params": model.cls_head.parameters()}, {"params": model.reg_head.parameters()}]
    )
    set_learning_rate(optimizer, 2.5e-4)
    assert [group["lr"] for group in optimizer.param_groups] == [2.5e-4, 2.5e-4]


def test_release_recipes() -> None:
    drow3, spaam, online = (
        TrainSchedule.drow3(),
        TrainSchedule.dr_spaam(),
        TrainSchedule.online_finetune(),
    )
    assert (drow3.epochs, drow3.batch_size, drow3.decay_start_epoch, drow3.num_scans) == (
        40,
        8,
        10,
        1,
    )
    assert (spaam.epochs, spaam.batch_size, spaam.decay_start_epoch) == (20, 4, 5)
    assert (spaam.num_scans, spaam.crop_points) == (10, 1000)
    assert drow3.learning_rate(25.0) == pytest.approx(np.sqrt(1e-9))
    assert spaam.learning_rate(20.0) == pytest.approx(1e-6)
    assert (online.epochs, online.batch_size, online.cls_loss) == (1, 8, "huber")
    assert {online.learning_rate(e) for e in (0.0, 0.3, 0.99)} == {5e-5}


def test_train_schedule_loads_overrides_and_refuses_nonsense() -> None:
    with_mixup = TrainSchedule.model_validate(
        {"cls_loss": "huber", "mixup": {"w": 0.5}, "decay_start_epoch": 0}
    )
    assert with_mixup.mixup == MixupConfig(alpha=0.2, w=0.5)
    with pytest.raises(ValidationError):
        TrainSchedule(decay_start_epoch=40)
    with pytest.raises(ValidationError):
        TrainSchedule.model_validate({"cls_loss": 2})
    with pytest.raises(ValidationError):
        TrainSchedule.model_validate({"learning_rate": 1e-3})
