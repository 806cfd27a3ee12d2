"""A round refused only for want of evidence hands its candidate to the next round."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.perception.comparison import PairedComparison
from trainer.carry import CarryState, CarryStore, next_carry
from trainer.gate import GateConfig, Verdict, judge
from trainer.registry import ChannelRegistry
from trainer.rounds import ChannelTrainer, RoundConfig
from trainer.spool import SpooledFrame

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
GATE = GateConfig(guard_s=0.0, min_frames=10, min_people=20, block_s=0.5, max_frames=10)
UNSURE = Verdict(False, "newest: could be worse by more than 0.02", unsure=True)


def comparison(difference: float, low: float, high: float) -> PairedComparison:
    return PairedComparison(0.5, 0.4 + difference, 0.4, low, high, 0.9, 40, 200, 200, 20)


def test_only_a_refusal_without_a_credible_loss_is_unsure() -> None:
    def verdict(*sets: PairedComparison) -> Verdict:
        return judge({f"set{i}": ("ground_truth", c) for i, c in enumerate(sets)}, GATE)

    wide = comparison(0.01, -0.05, 0.06)
    assert verdict(wide).unsure
    assert verdict(comparison(-0.01, -0.05, 0.04)).unsure  # below 0, but not credibly
    assert verdict(comparison(0.03, 0.01, 0.06), wide).unsure
    assert not verdict(comparison(0.03, 0.01, 0.06)).unsure  # passed
    assert not verdict(comparison(-0.08, -0.12, -0.03)).unsure  # credibly worse
    assert not verdict(wide, comparison(-0.08, -0.12, -0.03)).unsure
    nan = comparison(float("nan"), float("nan"), float("nan"))
    assert not verdict(nan).unsure  # no figure is no evidence of anything


def test_a_carry_grows_round_by_round_up_to_its_limit() -> None:
    first = next_carry(None, UNSURE, parent=3, steps=30, limit=2)
    assert first == CarryState(active=3, rounds=1, steps=30, reasons=(UNSURE.reason,))
    second = next_carry(first, UNSURE, parent=3, steps=20, limit=2)
    assert second is not None and (second.rounds, second.steps) == (2, 50)
    assert next_carry(second, UNSURE, parent=3, steps=20, limit=2) is None
    # Another active version (an operator rolled back): counting starts again.
    assert next_carry(second, UNSURE, parent=4, steps=20, limit=2) == CarryState(
        active=4, rounds=1, steps=20, reasons=(UNSURE.reason,)
    )
    assert next_carry(None, Verdict(True, "pass"), parent=3, steps=30, limit=2) is None
    assert next_carry(None, Verdict(False, "worse"), parent=3, steps=30, limit=2) is None
    assert next_carry(None, UNSURE, parent=3, steps=30, limit=0) is None


def test_a_stale_or_broken_carry_is_discarded(tmp_path: Path) -> None:
    store = CarryStore(tmp_path / "carried")
    state = CarryState(active=2, rounds=1, steps=30, reasons=("unsure",))
    model = tmp_path / "candidate"
    shutil.copytree(INIT_MODEL, model)
    store.keep(model, state)
    assert not model.exists()
    carried = store.load(active=2)
    assert carried is not None and carried.state == state
    assert store.load(active=3) is None and not store.directory.exists()

    shutil.copytree(INIT_MODEL, model)
    store.keep(model, state)
    weights = next(p for p in (store.directory / "model").iterdir() if p.suffix == ".safetensors")
    weights.write_bytes(weights.read_bytes()[:-10] + b"0123456789")
    assert store.load(active=2) is None and not store.directory.exists()


@pytest.fixture
def registry(tmp_path: Path) -> ChannelRegistry:
    registry = ChannelRegistry(tmp_path / "registry", "ward", Ed25519PrivateKey.generate())
    registry.seed(INIT_MODEL, by="test")
    return registry


def trainer(registry: ChannelRegistry, workdir: Path, gate: GateConfig) -> ChannelTrainer:
    # A learning rate that wrecks the detector in two updates: far worse, never "no figure".
    rounds = RoundConfig(max_steps=2, batch_size=4, lr=1e-2, gate=gate, carry_rounds=1)
    return ChannelTrainer(registry, rounds, workdir=workdir, trainer="t", device="cpu")


def test_the_next_round_trains_on_from_an_unsure_candidate_and_names_it(
    tmp_path: Path, registry: ChannelRegistry, two_places: list[SpooledFrame]
) -> None:
    workdir = tmp_path / "rounds"
    # Tolerance 1: no candidate is ever "worse", so a wide interval is all that refuses.
    unsure = GATE.model_copy(update={"tolerance": 1.0, "margin": 0.0})
    first = trainer(registry, workdir, unsure).run(two_places)
    assert first.outcome == "rejected" and registry.versions() == [1]
    assert first.reason.endswith(
        "the next round trains on from this candidate (1 of at most 1 rounds)"
    )

    accept_all = GATE.model_copy(update={"tolerance": 1.0, "margin": 1.0})
    second = trainer(registry, workdir, accept_all).run(two_places)
    assert second.outcome == "published" and second.parent == 1
    assert "trained on from the previous round's candidate, refused as unsure (2 updates)" in (
        second.reason
    )
    manifest = registry.manifest(second.version or 0)
    assert manifest.parent == "1"
    assert (manifest.metrics["carried_rounds"], manifest.metrics["carried_steps"]) == (1.0, 2.0)
    assert manifest.training["carried_verdicts"] == [
        first.reason.removesuffix(
            "; the next round trains on from this candidate (1 of at most 1 rounds)"
        )
    ]
    assert not (workdir / "ward" / "carried").exists()  # a publish ends the carry
    [entry] = [e for e in registry.audit() if e.to_version == second.version]
    assert "refused as unsure" in entry.reason
