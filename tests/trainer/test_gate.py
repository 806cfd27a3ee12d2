"""The publish gate: what validates, with how much evidence, and the verdict both ways."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.cli import main
from common.data.frame import VISIBLE_MIN_POINTS, Frame
from common.perception.comparison import FrameDetections, PairedComparison
from common.perception.detector import Detector, load_model
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, save_weights
from common.sim.export import write_sequence
from common.sim.scenarios import budget_robot
from common.sim.simulation import SequenceSimulator
from common.wire.messages import RoundProgress
from tests.common.perception.test_multi_scan import keyframe, scans
from tests.trainer.places import GAP_S, PRESET
from trainer.canary import add_canary, load_canary, remove_canary
from trainer.gate import (
    EvidenceSet,
    GateConfig,
    ValFrame,
    compare,
    detect,
    judge,
    scored_detections,
    split_window,
)
from trainer.registry import ChannelRegistry
from trainer.rounds import (
    ChannelTrainer,
    InsufficientDataError,
    RoundAbandonedError,
    RoundConfig,
    plan_round,
)
from trainer.spool import SpooledFrame

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
# Half-second blocks: the newest place (3 s) is six of them.
GATE = GateConfig(holdout_fraction=0.25, guard_s=0.0, min_frames=10, min_people=20, block_s=0.5)


def without_truth(frames: list[SpooledFrame]) -> list[SpooledFrame]:
    return [dataclasses.replace(f, frame=dataclasses.replace(f.frame, truth=None)) for f in frames]


def found(s: EvidenceSet, share: float) -> list[FrameDetections]:
    """Each frame's first ``share`` of its visible people, found where they are."""
    out = []
    for t in s.truths:
        xy = t.xy[t.num_points >= VISIBLE_MIN_POINTS].astype(np.float64)
        xy = xy[: math.ceil(share * len(xy))]
        out.append((xy, np.linspace(0.9, 0.8, len(xy))))
    return out


def test_the_newest_place_validates_and_never_trains(two_places: list[SpooledFrame]) -> None:
    split = split_window(two_places, GATE)
    [newest] = split.evidence
    assert newest.name == "newest" and newest.source == "ground_truth"
    assert [f.frame.scan.stamp_ns for f in newest.frames] == [
        f.frame.scan.stamp_ns for f in two_places[45:]
    ]
    assert [f.seq for f in split.train] == list(range(45))
    assert split.left_out == []


def test_the_guard_keeps_the_seconds_before_the_newest_segment_out_of_training(
    two_places: list[SpooledFrame],
) -> None:
    guard_s = GAP_S + 0.9  # the last second of the first place is still "there"
    split = split_window(two_places, GATE.model_copy(update={"guard_s": guard_s}))
    start = two_places[45].frame.scan.stamp_ns
    assert split.train and all(start - f.frame.scan.stamp_ns > guard_s * 1e9 for f in split.train)
    assert 45 - len(split.train) == 5  # 1 s of keyframes at 5 Hz


def test_held_out_robots_only_validate(two_places: list[SpooledFrame]) -> None:
    other = [dataclasses.replace(f, robot="r2") for f in two_places[:30]]
    split = split_window(two_places + other, GATE.model_copy(update={"holdout_robots": ("r2",)}))
    assert [s.name for s in split.evidence] == ["newest", "robots"]
    assert {f.robot for f in split.train} == {"r1"}
    assert len(split.evidence[1].frames) == 30


def test_too_little_evidence_is_no_round_and_says_why(two_places: list[SpooledFrame]) -> None:
    strict = GATE.model_copy(update={"min_people": 10_000})
    split = split_window(two_places, strict)
    assert split.evidence == []
    assert split.left_out[0].startswith("newest: ") and "need 10000" in split.left_out[0]
    with pytest.raises(InsufficientDataError, match="not enough evidence"):
        plan_round(two_places, RoundConfig(gate=strict))
    # Fifteen frames of one place are one block of 10 s: one unit of evidence, not fifteen.
    [problem] = split_window(two_places, GATE.model_copy(update={"block_s": 10.0})).left_out
    assert problem == "newest: 1 blocks of 10 s in 15 frames, need 5"


def test_a_large_set_is_thinned_evenly_over_its_places(two_places: list[SpooledFrame]) -> None:
    split = split_window(
        two_places, GATE.model_copy(update={"holdout_fraction": 0.5, "max_frames": 10})
    )
    kept = [f.frame.scan.stamp_ns for f in split.evidence[0].frames]
    newest = [f.frame.scan.stamp_ns for f in two_places[30:]]
    assert len(kept) == 10 and (kept[0], kept[-1]) == (newest[0], newest[-1])


def test_a_candidate_better_on_its_own_places_and_worse_on_new_ones_is_refused(
    two_places: list[SpooledFrame],
) -> None:
    # What the demo showed: fine-tuning that fits the places it trained on and loses on
    # the next. Validated on its own places (the old interleaved split), it would pass.
    [newest] = split_window(two_places, GATE).evidence
    own = GATE.model_copy(update={"holdout_fraction": 0.5})
    [trained_places] = split_window(two_places[:45], own).evidence

    on_own = compare(trained_places, found(trained_places, 1.0), found(trained_places, 0.6), GATE)
    assert judge({"trained": ("ground_truth", on_own)}, GATE).passed

    on_new = compare(newest, found(newest, 0.4), found(newest, 0.6), GATE)
    verdict = judge({"newest": ("ground_truth", on_new)}, GATE)
    assert not verdict.passed
    assert verdict.reason.startswith("newest: AP0.5 ") and "worse by more than 0" in verdict.reason


def test_a_candidate_no_worse_but_too_uncertain_is_refused(two_places: list[SpooledFrame]) -> None:
    [newest] = split_window(two_places, GATE).evidence
    c = compare(newest, found(newest, 0.6), found(newest, 0.6), GATE)
    wide = dataclasses.replace(c, low=-0.05)
    assert judge({"newest": ("ground_truth", c)}, GATE).passed
    verdict = judge({"newest": ("ground_truth", wide)}, GATE)
    assert not verdict.passed and "could be worse by more than 0.02" in verdict.reason


def test_no_figure_or_no_set_is_no_publish() -> None:
    nan = PairedComparison(0.5, math.nan, math.nan, math.nan, math.nan, 0.9, 30, 0, 200, 3)
    assert not judge({}, GATE).passed
    verdict = judge({"newest": ("ground_truth", nan)}, GATE)
    assert not verdict.passed and "no figure" in verdict.reason


def test_every_set_must_pass(two_places: list[SpooledFrame]) -> None:
    [newest] = split_window(two_places, GATE).evidence
    better = compare(newest, found(newest, 1.0), found(newest, 0.6), GATE)
    worse = compare(newest, found(newest, 0.4), found(newest, 0.6), GATE)
    sets = {"newest": ("ground_truth", better), "canary": ("ground_truth", worse)}
    assert not judge(sets, GATE).passed  # type: ignore[arg-type]


def test_without_truth_only_the_cameras_views_are_scored(two_places: list[SpooledFrame]) -> None:
    [newest] = split_window(
        without_truth(two_places), GATE.model_copy(update={"min_people": 5})
    ).evidence
    assert newest.source == "pseudo_labels" and newest.metric() == "pseudo_AP0.5"
    assert newest.people > 0
    # The front camera sees about 60 degrees: people behind the robot are never labelled,
    # and detections there are not scored (they would be false alarms against no label).
    for t in newest.truths:
        assert np.all(t.xy[:, 0] > 0.0)
    behind = [(np.array([[-3.0, 0.0], [2.0, 0.0]]), np.array([0.9, 0.8]))] * len(newest.frames)
    for xy, _ in scored_detections(newest, behind):
        assert xy.tolist() == [[2.0, 0.0]]


@pytest.fixture
def registry(tmp_path: Path) -> ChannelRegistry:
    registry = ChannelRegistry(tmp_path / "registry", "ward", Ed25519PrivateKey.generate())
    registry.seed(INIT_MODEL, by="test")
    return registry


def test_a_round_without_truth_is_judged_on_pseudo_labels_and_a_canary(
    tmp_path: Path, registry: ChannelRegistry, two_places: list[SpooledFrame]
) -> None:
    recording = tmp_path / "ward-canary.mcap"
    records = list(SequenceSimulator(PRESET, 44, 0).run(2.0))
    write_sequence(recording, PRESET, records, {"preset": PRESET.name})
    add_canary(registry.directory, recording)
    with pytest.raises(FileExistsError):
        add_canary(registry.directory, recording)
    (registry.directory / "canary" / "broken.mcap").write_bytes(b"not an mcap file")
    assert [r.name.endswith("ward-canary.mcap") for r in load_canary(registry.directory)] == [True]
    other_lidar = tmp_path / "budget.mcap"
    budget = budget_robot()
    write_sequence(other_lidar, budget, list(SequenceSimulator(budget, 1, 0).run(1.0)), {})
    add_canary(registry.directory, other_lidar)

    gate = GateConfig(
        guard_s=0.0, min_frames=10, min_people=5, block_s=0.2, tolerance=1.0, margin=1.0
    )
    rounds = RoundConfig(max_steps=1, batch_size=4, gate=gate)
    trainer = ChannelTrainer(
        registry, rounds, workdir=tmp_path / "rounds", trainer="t", device="cpu"
    )
    result = trainer.run(without_truth(two_places))
    assert result.window.val_sets == ("newest", "canary")
    assert result.window.val_source == "pseudo_labels"
    assert "pseudo_AP0.5" in result.candidate and "AP0.5" not in result.candidate
    assert "gate_canary_low" in result.candidate
    newest, canary, left_out = result.reason.split("; ")
    assert newest.startswith("newest, agreement with pseudo-labels in the cameras' views: ")
    assert canary.startswith("canary: AP0.5 ")  # the canary recording has truth
    assert left_out == "left out: canary budget.mcap: another LiDAR"
    assert result.outcome == "published"
    [entry] = [e for e in registry.audit() if e.to_version == result.version]
    assert entry.reason.endswith(result.reason)

    remove_canary(registry.directory, "ward-canary")
    with pytest.raises(FileNotFoundError, match="no canary"):
        remove_canary(registry.directory, "ward-canary")


def test_operators_keep_the_canary_set_from_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data_dir = tmp_path / "trainer"
    ChannelRegistry(data_dir / "registry", "ward", Ed25519PrivateKey.generate()).seed(
        INIT_MODEL, by="test"
    )
    recording = tmp_path / "lobby.mcap"
    write_sequence(recording, PRESET, list(SequenceSimulator(PRESET, 44, 0).run(1.0)), {})
    where = ["--data-dir", str(data_dir), "--channel", "ward"]
    assert main(["canary", "add", *where, str(recording)]) == 0
    assert main(["canary", "list", *where]) == 0
    assert main(["canary", "remove", *where, "lobby.mcap"]) == 0
    out = capsys.readouterr().out
    assert "added lobby.mcap: 15 frames" in out and "15 frames, 15 with truth" in out
    assert "removed lobby.mcap" in out
    assert main(["canary", "list", "--data-dir", str(data_dir), "--channel", "lab"]) == 2
    assert "no channel 'lab'" in capsys.readouterr().err


def test_a_service_stopping_mid_validation_ends_the_round_before_the_next_frame(
    tmp_path: Path, registry: ChannelRegistry, two_places: list[SpooledFrame]
) -> None:
    phases: list[RoundProgress] = []
    rounds = RoundConfig(max_steps=1, batch_size=4, gate=GATE)
    trainer = ChannelTrainer(
        registry, rounds, workdir=tmp_path / "rounds", trainer="t", device="cpu",
        progress=phases.append,
    )  # fmt: skip
    with pytest.raises(RoundAbandonedError, match="while validating"):
        trainer.run(two_places, should_stop=lambda: any(p.phase == "validating" for p in phases))
    assert [p.phase for p in phases][-1] == "validating" and phases[-1].step == 0
    assert registry.versions() == [1]


def test_detect_sees_a_keyframe_after_its_history(tmp_path: Path) -> None:
    """DR-SPAAM on a stream's keyframes: each seen as at the LiDAR's rate, after its
    history, not after the keyframe before it."""
    arch = ArchConfig.of("dr_spaam", window_size=7)
    torch.manual_seed(0)
    model_dir = tmp_path / "dr-spaam"
    save_weights(model_dir, arch.build(), ModelInfo(arch=arch, num_scans=2, beam_order="cw"))
    rig = budget_robot().rig
    stream = scans(3, first_bearing=0.2)
    first, key = Frame(scans(1, first_bearing=-0.3)[0]), keyframe(stream)
    frames = [ValFrame(("r1", "b1"), f, rig) for f in (first, key)]
    (_, _), (xy, scores) = detect(model_dir, frames, device="cpu", precision="eager")

    model = load_model(model_dir, precision="eager")
    assert key.history is not None
    want = Detector(model)
    for scan in key.history.newest(1).scans(key.scan):
        want(scan)
    expected = want(key.scan)
    np.testing.assert_allclose(scores, expected.scores, atol=1e-6)
    np.testing.assert_allclose(xy, expected.xy, atol=1e-5)
    after_first = Detector(model)
    after_first(first.scan)
    assert np.abs(after_first(key.scan).scores[:3] - scores[:3]).max() > 1e-4
