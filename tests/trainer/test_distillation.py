"""Distillation: a teacher's per-beam outputs joined with the labels, and a student that
learns them (trainer.distillation, TrainConfig.teacher, --teacher)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.data.frame import Frame
from common.perception.detection import vote_positions
from common.perception.detector import Detector, load_model, to_scan_frame
from common.perception.models import ArchConfig, Student
from common.perception.weights import ModelInfo, load_weights, save_weights
from common.sim.export import write_sequence
from common.sim.scenarios import drow_like, jrdb_like
from common.sim.simulation import SequenceSimulator, simulate_frames
from common.wire.signing import write_keypair
from tests.common.perception.test_multi_scan import DROW3_ARCH, keyframe, loaded, scans
from tests.trainer.places import jrdb_file, trainer_parser
from trainer import service_main
from trainer.dataset import Recording, SampleConfig, TrainingSet, prepare_stream
from trainer.distillation import DistillConfig, distilled_targets, teacher_outputs, to_beam_order
from trainer.gate import GateConfig
from trainer.registry import ChannelRegistry
from trainer.rounds import ChannelTrainer, RoundConfig, TeacherVersion
from trainer.schedule import TrainSchedule
from trainer.service import open_registry
from trainer.service_config import TrainerServiceConfig
from trainer.spool import SpooledFrame
from trainer.targets import IGNORED, NEGATIVE, POSITIVE, REGRESSION_ONLY
from trainer.train import TrainConfig, train

TINY = ArchConfig.of("student", width=4, context=4, stages=3)
RANGES = SampleConfig(network_input="polar", labels="pseudo")


@pytest.fixture(scope="module")
def jrdb() -> Recording:
    preset = jrdb_like()
    return Recording("jrdb-1", simulate_frames(preset, 1, 0.6), preset.rig)


@pytest.fixture(scope="module")
def teacher_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A teacher unlike any fresh student: a student whose person logit is pushed up on
    near beams, so its probabilities vary along the scan."""
    torch.manual_seed(7)
    network = ArchConfig.of("student", width=4, context=4, stages=2).build()
    assert isinstance(network, Student)
    with torch.no_grad():
        network.head.weight[0].mul_(3.0)
    directory = tmp_path_factory.mktemp("teacher") / "model"
    arch = ArchConfig.of("student", width=4, context=4, stages=2)
    save_weights(directory, network, ModelInfo(arch=arch, beam_order="cw"))
    return directory


def test_labelled_beams_mix_label_and_teacher_the_rest_take_the_teacher() -> None:
    cls = np.array([POSITIVE, NEGATIVE, IGNORED, IGNORED, NEGATIVE, REGRESSION_ONLY], np.int8)
    reg = np.arange(12, dtype=np.float32).reshape(6, 2)
    prob = np.array([0.2, 0.4, 0.9, 0.1, 0.95, 0.7], np.float32)
    teacher_reg = -np.ones((6, 2), np.float32)
    out = distilled_targets(cls, reg, prob, teacher_reg, DistillConfig(label_weight=0.5))
    np.testing.assert_allclose(out.soft, [0.6, 0.2, 0.9, 0.1, 0.475, 0.7], atol=1e-6)
    # Only the confident, unlabelled beam takes the teacher's offsets for the regression;
    # the background label the teacher disagrees with keeps no regression.
    assert out.cls.tolist() == [POSITIVE, NEGATIVE, REGRESSION_ONLY, IGNORED, NEGATIVE, -1]
    np.testing.assert_array_equal(out.reg[2], [-1.0, -1.0])
    np.testing.assert_array_equal(out.reg[[0, 1, 3, 4, 5]], reg[[0, 1, 3, 4, 5]])
    with pytest.raises(ValueError, match="do not fit"):
        distilled_targets(cls, reg, prob[:5], teacher_reg[:5], DistillConfig())


def test_outputs_in_the_other_beam_order_vote_for_the_same_places(
    jrdb: Recording, teacher_dir: Path
) -> None:
    out = Detector(load_model(teacher_dir)).outputs(jrdb.frames[0].scan)
    prob, reg = to_beam_order(out, "ccw")
    cw_votes = to_scan_frame(vote_positions(out.ranges, out.phi, out.reg), "cw", out.offset)
    ccw_votes = to_scan_frame(vote_positions(out.ranges[::-1], out.phi, reg), "ccw", out.offset)
    # Beam i counter-clockwise is beam N - 1 - i clockwise: the same vote, the same score.
    np.testing.assert_allclose(ccw_votes, cw_votes[::-1], atol=1e-4)
    np.testing.assert_array_equal(prob, out.prob[::-1])
    assert not np.allclose(ccw_votes, cw_votes, atol=1e-2)  # the conversion did something


def test_streams_take_the_teachers_outputs_beyond_the_labels(
    jrdb: Recording, teacher_dir: Path
) -> None:
    teacher = teacher_outputs(load_model(teacher_dir), jrdb.frames, "cw")
    assert teacher.prob.shape == (len(jrdb.frames), 1091)
    plain = prepare_stream(jrdb, RANGES)
    stream = prepare_stream(jrdb, RANGES, teacher)
    assert stream.soft is not None and plain.soft is None
    unlabelled = plain.cls == IGNORED  # (F, N): where the pseudo-labels know nothing
    assert unlabelled.mean() > 0.1
    np.testing.assert_array_equal(stream.soft[unlabelled], teacher.prob[unlabelled])
    assert stream.trainable().all()
    batch = TrainingSet([stream], RANGES).batch(
        np.arange(2), np.random.default_rng(0), torch.device("cpu")
    )
    assert batch.soft_target is not None and batch.soft_target.shape == (2, 1091)
    with pytest.raises(ValueError, match="do not fit"):
        prepare_stream(jrdb, RANGES, teacher._replace(prob=teacher.prob[:1], reg=teacher.reg[:1]))


def test_a_multi_scan_teacher_sees_each_keyframe_after_its_history() -> None:
    """DROW3 over two scans: a keyframe's outputs (here in the other beam order) take its
    history's newest scan, not the frame fed before it."""
    torch.manual_seed(0)
    net = DROW3_ARCH.build().eval()
    model = loaded(net, DROW3_ARCH, num_scans=2)
    first, key = Frame(scans(1, first_bearing=-0.3)[0]), keyframe(scans(3, first_bearing=0.2))
    out = teacher_outputs(model, [first, key], "ccw")
    assert key.history is not None
    detector = Detector(model)
    for scan in [*key.history.newest(1).scans(key.scan), key.scan]:
        want = to_beam_order(detector.outputs(scan), "ccw")
    np.testing.assert_allclose(out.prob[1], want[0], atol=1e-6)
    np.testing.assert_allclose(out.reg[1], want[1], atol=1e-6)
    without = teacher_outputs(model, [first, replace(key, history=None)], "ccw")
    assert np.abs(out.prob[1] - without.prob[1]).max() > 1e-3


def mean_gap(student_dir: Path, teacher_dir: Path, jrdb: Recording) -> float:
    """Mean |p_student - p_teacher| over the recording's beams."""
    s = teacher_outputs(load_model(student_dir, precision="eager"), jrdb.frames, "cw")
    t = teacher_outputs(load_model(teacher_dir, precision="eager"), jrdb.frames, "cw")
    return float(np.abs(s.prob - t.prob).mean())


def test_a_distilled_student_comes_closer_to_its_teacher(
    jrdb: Recording, teacher_dir: Path, tmp_path: Path
) -> None:
    def run(teacher: Path | None, out: Path) -> Path:
        config = TrainConfig(
            arch=TINY,
            labels="pseudo",
            schedule=TrainSchedule(
                batch_size=2, epochs=20, decay_start_epoch=0, lr0=1e-2, lr1=1e-2
            ),
            mixup=False,
            teacher=teacher,
            max_steps=30,
            seed=3,
            out=out,
        )
        return train(config, [jrdb], progress=False).model_dir

    distilled = run(teacher_dir, tmp_path / "distilled")
    labels_only = run(None, tmp_path / "labels")
    assert mean_gap(distilled, teacher_dir, jrdb) < 0.7 * mean_gap(labels_only, teacher_dir, jrdb)
    _, manifest = load_weights(distilled)
    teacher = manifest.training["teacher"]
    assert isinstance(teacher, dict)
    assert teacher["sha256"] == load_weights(teacher_dir)[1].sha256
    assert "teacher" not in load_weights(labels_only)[1].training


def test_a_resume_file_of_another_teacher_is_refused(
    jrdb: Recording, teacher_dir: Path, tmp_path: Path
) -> None:
    config = TrainConfig(
        arch=TINY,
        labels="pseudo",
        schedule=TrainSchedule(batch_size=2, epochs=2, decay_start_epoch=0),
        mixup=True,
        teacher=teacher_dir,
        max_steps=1,
        out=tmp_path / "run",
    )
    train(config, [jrdb], progress=False)
    other = tmp_path / "other-teacher"
    network, manifest = load_weights(teacher_dir)
    assert isinstance(network, Student)
    with torch.no_grad():
        network.head.weight.add_(1.0)
    save_weights(other, network, ModelInfo(arch=manifest.arch, beam_order=manifest.beam_order))
    again = config.model_copy(update={"teacher": other, "max_steps": 2})
    with pytest.raises(ValueError, match="another run"):
        train(again, [jrdb], progress=False)


def test_cli_distils_a_teacher(teacher_dir: Path, tmp_path: Path) -> None:
    path = jrdb_file(tmp_path)
    parser = trainer_parser()
    out = tmp_path / "run"
    argv = ["train", "--arch", "student", "--width", "4", "--data", str(path)]
    argv += ["--labels", "pseudo", "--teacher", str(teacher_dir)]
    argv += ["--max-steps", "2", "--out", str(out)]
    args = parser.parse_args(argv)
    assert args.run(args) == 0
    _, manifest = load_weights(out / "model")
    teacher = manifest.training["teacher"]
    assert isinstance(teacher, dict) and teacher["path"] == str(teacher_dir)


INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
ACCEPT_ALL = GateConfig(
    guard_s=0.0, min_frames=10, min_people=20, block_s=0.5, max_frames=10, tolerance=1.0, margin=1.0
)


def test_a_student_channels_round_distils_its_teachers_active_version(
    tmp_path: Path, two_places: list[SpooledFrame]
) -> None:
    key = Ed25519PrivateKey.generate()
    teachers = ChannelRegistry(tmp_path / "registry", "ward", key)
    teachers.seed(INIT_MODEL, by="test")
    torch.manual_seed(0)
    seed = tmp_path / "student"
    save_weights(seed, TINY.build(), ModelInfo(arch=TINY, beam_order="cw"))
    students = ChannelRegistry(tmp_path / "registry", "ward-student", key)
    students.seed(seed, by="test")
    taught_by = TeacherVersion("ward", 1, teachers.version_dir(1))
    rounds = RoundConfig(max_steps=2, batch_size=4, gate=ACCEPT_ALL, carry_rounds=0)
    result = ChannelTrainer(
        students, rounds, workdir=tmp_path / "rounds", trainer="t", teacher=lambda: taught_by
    ).run(two_places)
    assert result.outcome == "published" and result.version == 2
    manifest = students.manifest(2)
    assert manifest.arch == TINY and manifest.parent == "1"
    teacher = manifest.training["teacher"]
    assert isinstance(teacher, dict)
    assert (teacher["channel"], teacher["version"]) == ("ward", 1)
    assert teacher["sha256"] == teachers.manifest(1).sha256
    assert "distilling ward v1" in str(manifest.training["command"])


def test_teachers_round_before_their_students_and_teach_no_one_themselves() -> None:
    config = TrainerServiceConfig(
        channels=("ward-student", "ward", "lobby"), channel_teacher={"ward-student": "ward"}
    )
    assert config.round_order() == ["ward", "lobby", "ward-student"]
    with pytest.raises(ValueError, match="not served"):
        TrainerServiceConfig(channels=("ward-student",), channel_teacher={"ward-student": "ward"})
    with pytest.raises(ValueError, match="has no teacher itself"):
        TrainerServiceConfig(channels=("a", "b", "c"), channel_teacher={"a": "b", "b": "c"})


def test_a_replay_distils_the_teacher_channels_newest_version(tmp_path: Path) -> None:
    preset = drow_like()
    data = tmp_path / "seq.mcap"
    write_sequence(data, preset, list(SequenceSimulator(preset, 6, 0).run(4.0)), {})
    torch.manual_seed(0)
    seed = tmp_path / "student"
    save_weights(seed, TINY.build(), ModelInfo(arch=TINY, beam_order="cw"))
    write_keypair(tmp_path / "keys", "trainer")
    config = TrainerServiceConfig(
        channels=("lab-student", "lab"),
        channel_teacher={"lab-student": "lab"},
        channel_init_model={"lab-student": seed},
        init_model=INIT_MODEL,
        data_dir=tmp_path / "trainer",
        signing_key=tmp_path / "keys" / "trainer.key",
        device="cpu",
        rounds=RoundConfig(
            min_new_frames=60,
            min_frames=30,
            max_steps=1,
            batch_size=4,
            carry_rounds=0,
            gate=GateConfig(
                guard_s=0,
                min_frames=2,
                min_people=1,
                min_blocks=2,
                block_s=0.2,
                tolerance=1.0,
                margin=1.0,
            ),
        ),
    )
    results = service_main.replay(config, [data])
    assert [r.channel for r in results][:1] == ["lab"]  # the teacher's rounds first
    newest_teacher = max(r.version or 1 for r in results if r.channel == "lab")
    student = next(r for r in results if r.channel == "lab-student")
    assert student.outcome == "published" and student.version is not None
    registry = open_registry(config)
    manifest = registry.channel("lab-student").manifest(student.version)
    assert isinstance(manifest.training["teacher"], dict)
    assert manifest.training["teacher"]["version"] == newest_teacher > 1
