"""The trainer YAMLs in deploy/ load as they are documented."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from common.config import load_config
from trainer.rollout import RolloutConfig
from trainer.service_config import TrainerServiceConfig

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_the_annotated_example_spells_out_the_round_recipe() -> None:
    config = load_config(TrainerServiceConfig, path=DEPLOY / "trainer.yaml", environ={})
    assert (config.rounds.loss, config.rounds.mixup) == ("bce", True)
    assert config.progress_interval_s == 2.0


def test_the_demo_trains_with_bce_and_mixup_and_validates_on_its_newest_places() -> None:
    # The student's recipe (every beam, lr 1e-3) and DROW3's (16 cutouts a scan, lr 3e-4).
    for name, lr, cutouts in (("demo-trainer", 1e-3, None), ("demo-trainer-drow3", 3e-4, 16)):
        config = load_config(TrainerServiceConfig, path=DEPLOY / f"{name}.yaml", environ={})
        rounds = config.rounds
        assert (rounds.loss, rounds.mixup, rounds.lr, rounds.lr_final) == ("bce", True, lr, 1e-5)
        assert rounds.cutouts_per_scan == cutouts
        assert (rounds.gate.holdout_fraction, rounds.gate.guard_s, rounds.gate.block_s) == (
            0.2,
            1.0,
            0.5,
        )


def test_the_annotated_example_spells_out_a_staged_rollout_that_is_off() -> None:
    config = load_config(TrainerServiceConfig, path=DEPLOY / "trainer.yaml", environ={})
    assert config.rollout == RolloutConfig() and not config.rollout_of("jrdb-like").enabled
    text = (DEPLOY / "trainer.yaml").read_text()
    assert all(f"\n  {field}:" in text for field in RolloutConfig.model_fields)
    one = RolloutConfig(canary_robots=("r1",))
    site = TrainerServiceConfig(channels=("a", "b"), channel_rollout={"b": one})
    assert not site.rollout_of("a").enabled and site.rollout_of("b") == one
    with pytest.raises(ValidationError, match="channel_rollout names channels not served"):
        TrainerServiceConfig(channel_rollout={"x": one})


def test_a_channels_round_settings_change_only_what_they_name() -> None:
    student = {"lr": 1e-4, "freeze_batchnorm": True}
    site = TrainerServiceConfig(
        channels=("a", "a-student"),
        rounds={"lr": 3e-4, "loss": "huber"},
        channel_rounds={"a-student": student},
    )
    assert site.rounds_of("a") == site.rounds and not site.rounds.freeze_batchnorm
    own = site.rounds_of("a-student")
    assert (own.lr, own.freeze_batchnorm, own.loss) == (1e-4, True, "huber")
    with pytest.raises(ValidationError, match="channel_rounds names channels not served"):
        TrainerServiceConfig(channel_rounds={"x": student})
    with pytest.raises(ValidationError, match=r"(?s)channel_rounds\.a: .*freeze_batchnorms"):
        TrainerServiceConfig(channels=("a",), channel_rounds={"a": {"freeze_batchnorms": True}})
