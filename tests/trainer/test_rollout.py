"""Staged rollout: which robots are canaries, a staged version's health on them (promotion
after enough healthy robot-minutes, a halt on failures) with a clock the test moves, and a
round that stages its version instead of activating it."""

from __future__ import annotations

from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.sim.simulation import simulate_frames
from common.wire.messages import EventKind, ModelEvent
from tests.clock import ManualClock
from tests.trainer.places import PRESET
from trainer.gate import GateConfig
from trainer.registry import ChannelRegistry
from trainer.rollout import CanaryHealth, RolloutConfig, RolloutDecision, choose_canaries
from trainer.rounds import ChannelTrainer, RoundConfig
from trainer.spool import SpooledFrame

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
SHA = "a" * 64
OTHER = "b" * 64
MINUTE = 60.0


def event(
    robot: str, kind: EventKind, version: int = 4, sha256: str = SHA, reason: str = ""
) -> ModelEvent:
    return ModelEvent(robot, 1, kind, version, sha256, reason, channel="site-a")


def test_canaries_are_the_listed_robots_and_a_stable_share_of_the_known_ones() -> None:
    fleet = [f"r{i}" for i in range(10)]
    assert choose_canaries(RolloutConfig(), fleet) == ()  # off: no staged rollout
    share = RolloutConfig(canary_fraction=0.3)
    chosen = choose_canaries(share, fleet)
    assert len(chosen) == 3 and set(chosen) <= set(fleet)  # 0.3 * 10 is 3, not 4
    assert choose_canaries(share, reversed(fleet)) == chosen  # whatever order it heard them
    assert chosen != ("r0", "r1", "r2")  # a hash of the names, not their order
    # A robot that joins takes at most one canary's place: the others stay canaries.
    assert set(chosen) <= set(choose_canaries(share, [*fleet, "r10"]))
    first = choose_canaries(RolloutConfig(canary_fraction=0.01), fleet)
    assert len(first) == 1 and set(first) <= set(chosen)  # at least one, the first ranked
    assert choose_canaries(RolloutConfig(canary_fraction=0.01), []) == ()
    listed = RolloutConfig(canary_robots=("lab-1",), canary_fraction=0.1)
    assert choose_canaries(listed, fleet) == tuple(sorted({"lab-1", *first}))
    assert choose_canaries(RolloutConfig(canary_robots=("lab-1",)), fleet) == ("lab-1",)


def test_the_canaries_healthy_robot_minutes_promote_the_version() -> None:
    clock = ManualClock()
    health = CanaryHealth(4, SHA, ("r1", "r2"), alive=("r1", "r2"), clock=clock)
    config = RolloutConfig(canary_fraction=0.5, min_healthy_robot_minutes=30.0)
    health.hear(event("r1", "probation_started"))  # in shadow: it does not run it yet
    clock.advance(10 * MINUTE)
    assert health.healthy_minutes() == 0.0 and health.decision(config) is None
    health.hear(event("r1", "activated"))
    clock.advance(10 * MINUTE)
    health.hear(event("r2", "started"))  # a canary that started with it, from its cache
    clock.advance(10 * MINUTE - 1.0)
    assert health.running() == ("r1", "r2")
    assert health.decision(config) is None  # 29.97 robot-minutes
    clock.advance(1.0)
    assert health.decision(config) == RolloutDecision(
        "promote",
        4,
        (),
        "30.0 healthy robot-minutes on canaries r1, r2 (30 needed), 0 of 2 failed (halt at 1)",
    )


def test_time_a_canary_is_not_alive_or_runs_another_version_is_not_counted() -> None:
    clock = ManualClock()
    health = CanaryHealth(4, SHA, ("r1",), alive=(), clock=clock)
    health.hear(event("r1", "activated"))
    clock.advance(10 * MINUTE)
    assert health.healthy_minutes() == 0.0  # its liveliness token was never seen
    health.set_alive("r1", True)
    clock.advance(5 * MINUTE)
    health.set_alive("r1", False)  # a reboot, a partition
    clock.advance(30 * MINUTE)
    health.set_alive("r1", True)
    clock.advance(5 * MINUTE)
    assert health.healthy_minutes() == 10.0
    health.hear(event("r1", "activated", version=3, sha256=OTHER))  # e.g. pinned to another
    clock.advance(20 * MINUTE)
    assert health.healthy_minutes() == 10.0 and health.running() == ()
    health.hear(event("r1", "running"))  # as it tells a trainer that appears
    clock.advance(1 * MINUTE)
    assert health.healthy_minutes() == 11.0 and health.running() == ("r1",)


def test_canaries_failures_halt_and_no_one_elses_reports_count() -> None:
    clock = ManualClock()
    robots = ("r1", "r2", "r3")
    health = CanaryHealth(4, SHA, robots, alive=(*robots, "r9"), clock=clock)
    config = RolloutConfig(canary_fraction=0.5, min_healthy_robot_minutes=30.0, halt_failures=2)
    for ignored in (
        event("r9", "probation_refused"),  # not a canary
        event("r1", "probation_refused", version=3, sha256=OTHER),  # another version
        event("r1", "refused", sha256=OTHER),  # other weights under its number
        event("r1", "fetch_failed"),  # the network, not the version
    ):
        health.hear(ignored)
    assert health.failures() == {}
    for robot in ("r1", "r2", "r9"):
        health.hear(event(robot, "activated"))
    health.hear(event("r1", "rolled_back_collapse", reason="collapsed"))
    assert health.failures() == {"r1": "rolled_back_collapse: collapsed"}
    assert health.running() == ("r2",)
    assert health.decision(config) is None  # one failure; two halt
    health.hear(event("r1", "fallback", reason="again"))  # its first report is kept
    health.hear(event("r3", "fallback", reason="NaN on its first scan"))
    clock.advance(60 * MINUTE)  # r2's healthy time does not outweigh the failures
    decision = health.decision(config)
    assert decision is not None and (decision.action, decision.robots) == ("halt", ("r1", "r3"))
    assert decision.reason == (
        "2 of 3 canaries failed (halt at 2): r1 rolled_back_collapse: collapsed; "
        "r3 fallback: NaN on its first scan"
    )
    # With every canary failed there is nothing left to learn: a halt, whatever the count.
    lone = CanaryHealth(4, SHA, ("r1",), alive=("r1",), clock=clock)
    lone.hear(event("r1", "probation_refused"))
    lonely = lone.decision(RolloutConfig(canary_fraction=0.5, halt_failures=5))
    assert lonely is not None and lonely.action == "halt"


def test_a_round_stages_its_version_on_canaries_when_a_rollout_is_on(tmp_path: Path) -> None:
    registry = ChannelRegistry(tmp_path / "registry", "ward", Ed25519PrivateKey.generate())
    registry.seed(INIT_MODEL, by="test")
    frames = simulate_frames(PRESET, seed=5, seconds=6.0)[::3][:24]
    window = [SpooledFrame("r1", "boot1", seq, PRESET.rig, f) for seq, f in enumerate(frames)]
    # Publish whatever one step made: the gate is tests/trainer/test_gate.py's.
    accept_all = GateConfig(
        guard_s=0.0, min_frames=4, min_people=1, block_s=0.2, tolerance=1.0, margin=1.0
    )
    rollout = RolloutConfig(canary_fraction=0.5)
    trainer = ChannelTrainer(
        registry,
        RoundConfig(max_steps=1, batch_size=4, gate=accept_all),
        workdir=tmp_path / "rounds",
        trainer="t",
        device="cpu",
        rollout=rollout,
        fleet=lambda: {"r2", "r3"},  # heard following the channel; r1 trained it
    )
    result = trainer.run(window)
    canaries = choose_canaries(rollout, ("r1", "r2", "r3"))
    assert len(canaries) == 2
    assert result.outcome == "published" and result.version == 2
    assert result.reason.endswith(f"; staged on canary robots {', '.join(canaries)}")
    assert registry.active() == 1  # every robot but the canaries keeps it
    staged = registry.staged
    assert staged is not None and (staged.version, staged.robots) == (2, canaries)
    [entry] = [e for e in registry.audit() if e.action == "stage"]
    assert (entry.from_version, entry.to_version, entry.robots) == (1, 2, canaries)
    assert entry.reason.startswith("round from 1: newest: AP0.5")
