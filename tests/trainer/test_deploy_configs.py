"""The trainer YAMLs in deploy/ load as they are documented."""

from __future__ import annotations

from pathlib import Path

from common.config import load_config
from trainer.service_config import TrainerServiceConfig

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_the_annotated_example_spells_out_the_round_recipe() -> None:
    config = load_config(TrainerServiceConfig, path=DEPLOY / "trainer.yaml", environ={})
    assert (config.rounds.loss, config.rounds.mixup) == ("bce", True)
    assert config.progress_interval_s == 2.0


def test_the_demo_trains_with_bce_and_mixup_and_validates_on_its_newest_places() -> None:
    config = load_config(TrainerServiceConfig, path=DEPLOY / "demo-trainer.yaml", environ={})
    rounds = config.rounds
    assert (rounds.loss, rounds.mixup, rounds.lr, rounds.lr_final) == ("bce", True, 3e-4, 1e-5)
    assert (rounds.gate.holdout_fraction, rounds.gate.guard_s, rounds.gate.block_s) == (
        0.2,
        1.0,
        0.5,
    )
