"""The demo sizes its rounds by the machine's measured speed and its time budget."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.cli import build_parser
from common.config import load_config
from common.data.ros.calibration import load_calibration
from common.perception.weights import load_weights
from common.sim_ros2.cli import resolve_serve_config
from common.wire.messages import RoundProgress
from demo.budget import (
    GUARD_S,
    HOLDOUT_FRACTION,
    MAX_STEPS,
    MIN_STEPS,
    PLANNED_FRACTION,
    SAMPLE_SHARE,
    STOP_S,
    DemoPlan,
    Speeds,
    plan_demo,
    training_keyframes,
)
from demo.cli import DemoConfig
from demo.watch import RoundWatch, describe_progress
from edge.config import EdgeConfig
from edge.main import cli_overrides, parser
from trainer.service_config import TrainerServiceConfig

ROOT = Path(__file__).resolve().parents[2]
AVX2 = Speeds(updates_per_s=1.1, scans_per_s=1.6, cpu="AMD EPYC; torch ISA AVX2")
AMX = Speeds(updates_per_s=2.0, scans_per_s=6.0, cpu="Xeon; torch ISA AVX512; native bf16")
HELD_OUT = 80


def test_the_plan_fits_the_budget_and_grows_with_the_machine() -> None:
    slow, fast = plan_demo(AVX2, 450.0, HELD_OUT), plan_demo(AMX, 450.0, HELD_OUT)
    for plan in (slow, fast):
        assert sum(plan.estimate_s.values()) <= PLANNED_FRACTION * 450.0
        assert MIN_STEPS <= plan.round_steps <= MAX_STEPS
        # Enough keyframes in a round that its newest fifth holds the validation frames.
        assert plan.round_keyframes * HOLDOUT_FRACTION >= plan.val_frames
        # The updates cover the samples of what trains of the window, up to rounding.
        covered = plan.round_steps * 8 / plan.passes
        samples = SAMPLE_SHARE * training_keyframes(plan.round_keyframes, plan.keyframe_hz)
        assert abs(samples - covered) <= 8
    assert fast.round_steps > slow.round_steps
    assert fast.estimate_s["scoring"] < slow.estimate_s["scoring"]
    assert plan_demo(AVX2, 600.0, HELD_OUT).round_steps > slow.round_steps


def test_another_round_is_waited_for_only_while_what_follows_still_fits() -> None:
    plan = plan_demo(AVX2, 450.0, HELD_OUT)
    e = plan.estimate_s
    # A third round, then its version's probation, the rollbacks, scoring it and version 1.
    follows = e["rounds"] / 2 + e["probation"] + e["rollbacks"] + 2 * plan.version_scoring_s
    last_moment = 450.0 - follows - STOP_S
    assert plan.room_for_another_round(last_moment - 1.0)
    assert not plan.room_for_another_round(last_moment + 1.0)


def test_a_machine_too_slow_for_the_budget_is_told_what_was_measured() -> None:
    crawling = Speeds(updates_per_s=0.2, scans_per_s=0.3, cpu="an old ARM board")
    with pytest.raises(ValueError, match=r"0\.20 training updates/s, 0\.30 scans/s.*ARM board"):
        plan_demo(crawling, 450.0, HELD_OUT)


def test_the_services_read_the_plan_as_their_own_settings() -> None:
    plan: DemoPlan = plan_demo(AVX2, 450.0, HELD_OUT)
    trainer = load_config(
        TrainerServiceConfig,
        path=ROOT / "deploy" / "demo-trainer.yaml",
        env_prefix="RANGETEACH_TRAINER_",
        environ=plan.trainer_env(),
    )
    rounds = trainer.rounds
    assert (rounds.max_steps, rounds.min_new_frames, rounds.window_frames) == (
        plan.round_steps,
        plan.round_keyframes,
        plan.round_keyframes,
    )
    assert (rounds.passes, rounds.gate.max_frames) == (plan.passes, plan.val_frames)
    # The plan sizes windows for the gate the demo's YAML configures.
    assert (rounds.gate.holdout_fraction, rounds.gate.guard_s) == (HOLDOUT_FRACTION, GUARD_S)
    args = parser().parse_args(
        ["--config", str(ROOT / "deploy" / "demo-edge.yaml"), *plan.edge_args()]
    )
    edge = load_config(
        EdgeConfig,
        path=args.config,
        env_prefix="RANGETEACH_EDGE_",
        cli=cli_overrides(args),
        environ={},
    )
    assert (edge.source.kind, edge.keyframe_hz) == ("ros2", plan.keyframe_hz)
    serve = build_parser().parse_args(
        ["sim", "serve", "--config", str(ROOT / "deploy" / "demo-sim-robot.yaml"), *plan.sim_args()]
    )
    robot = resolve_serve_config(serve, environ={})
    assert (robot.preset, robot.speed, robot.sequence_seconds) == ("jrdb-like", plan.sim_speed, 0.5)
    # The edge's calibration is the simulated robot's panorama, as its rig has it.
    assert edge.ros2.calibration is not None
    (pano,) = load_calibration(ROOT / edge.ros2.calibration).cameras
    assert pano == robot.resolved_preset().rig.cameras[0]


def test_progress_lines_name_the_round_its_phase_and_step() -> None:
    def line(phase: str, step: int, steps: int, version: int | None = None, why: str = "") -> str:
        message = RoundProgress("demo", "t", 2, 2, phase, step, steps, version, 0, why)  # type: ignore[arg-type]
        return describe_progress(message)

    head = "round 2 (from version 2)"
    assert line("training", 40, 60) == f"{head}: training, update 40/60"
    assert line("validating", 1, 2) == f"{head}: validating the active version (2/2)"
    assert line("validating", 2, 4) == f"{head}: validating the candidate (3/4)"
    assert line("published", 2, 2, 3) == f"{head}: published version 3"
    assert line("rejected", 2, 2, None, "AP0.5 0.41 < active 0.44") == (
        f"{head}: rejected (AP0.5 0.41 < active 0.44)"
    )


def test_the_watch_keeps_each_round_and_how_it_ended() -> None:
    watch = RoundWatch()
    for message in (
        RoundProgress("demo", "t", 1, 1, "training", 1, 80, None, 0),
        RoundProgress("demo", "t", 1, 1, "validating", 0, 2, None, 0),
        RoundProgress("demo", "t", 1, 1, "rejected", 2, 2, None, 0, "AP0.5 0.41 < active 0.44"),
        RoundProgress("demo", "t", 2, 1, "training", 80, 80, None, 0),
    ):
        watch.record(message)
    [first] = watch.finished()
    assert (first.round, first.steps, first.outcome, first.version) == (1, 80, "rejected", None)
    assert first.reason == "AP0.5 0.41 < active 0.44"
    watch.record(RoundProgress("demo", "t", 2, 1, "published", 2, 2, 2, 0, "AP0.5 0.5 >= 0.44"))
    assert [(r.round, r.outcome, r.version) for r in watch.finished()] == [
        (1, "rejected", None),
        (2, "published", 2),
    ]
    assert watch.describe() == "round 2 (from version 1): published version 2 (AP0.5 0.5 >= 0.44)"


def test_the_demo_runs_the_student_and_its_drow3_variant_runs_drow3() -> None:
    student = DemoConfig()
    drow3 = load_config(DemoConfig, path=ROOT / "deploy" / "demo-drow3.yaml", environ={})
    for config, arch, duty in ((student, "student", 1.0), (drow3, "drow3", 0.5)):
        assert load_weights(ROOT / config.init_model)[1].arch.name == arch
        edge = load_config(EdgeConfig, path=ROOT / config.edge_config, environ={})
        assert edge.detector_duty == duty
        assert (ROOT / config.trainer_config).exists()
