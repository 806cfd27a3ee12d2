"""Training the student through the trainer's one path: whole-scan samples, the loss on
its beams, mixup, the CLI's --arch student --width."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.perception.detector import Detector, load_model
from common.perception.models import ArchConfig, Student
from common.perception.weights import load_weights
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from tests.trainer.places import jrdb_file, trainer_parser
from trainer.dataset import Recording, SampleConfig, TrainingSet, prepare_stream
from trainer.schedule import TrainSchedule, make_optimizer
from trainer.targets import IGNORED, POSITIVE
from trainer.train import TrainConfig, train, train_step

TINY = ArchConfig.of("student", width=4, context=4, stages=3)
POLAR = SampleConfig(network_input="polar")


@pytest.fixture(scope="module")
def jrdb() -> Recording:
    preset = jrdb_like()
    return Recording("jrdb-1", simulate_frames(preset, 1, 0.6), preset.rig)


def test_samples_are_whole_scans_with_every_beams_target(jrdb: Recording) -> None:
    dataset = TrainingSet([prepare_stream(jrdb, POLAR)], POLAR)
    batch = dataset.batch(np.arange(2), np.random.default_rng(0), torch.device("cpu"))
    assert batch.cutouts.shape == (2, 2, 1091) and batch.cls_target.shape == (2, 1091)
    assert batch.reg_target.shape == (2, 1091, 2)
    ranges, bearings = batch.cutouts[0]
    assert float(ranges.max()) <= 29.99 + 1e-4  # padded ranges, not cutouts
    steps = torch.diff(bearings)  # the scan's bearings, ascending by one LiDAR step
    torch.testing.assert_close(steps, torch.full_like(steps, 2 * np.pi / 1091))


def test_a_balanced_sample_keeps_k_beams_in_the_loss_and_ignores_the_rest(
    jrdb: Recording,
) -> None:
    config = SampleConfig(network_input="polar", cutouts_per_scan=16)
    stream = prepare_stream(jrdb, config)
    sample = TrainingSet([stream], config).sample(0, np.random.default_rng(0))
    assert sample.cutouts.shape == (2, 1091)  # the network still sees the whole scan
    assert np.count_nonzero(sample.cls != IGNORED) == 16
    assert np.count_nonzero(sample.cls == POSITIVE) == min(8, np.sum(stream.cls[0] == POSITIVE))


def test_a_crop_keeps_the_bearings_of_its_beams(jrdb: Recording) -> None:
    config = SampleConfig(network_input="polar", crop_points=300)
    stream = prepare_stream(jrdb, config)
    sample = TrainingSet([stream], config).sample(0, np.random.default_rng(3))
    ranges, bearings = sample.cutouts
    start = int(np.argmin(np.abs(stream.phi - bearings[0])))
    np.testing.assert_allclose(bearings, stream.phi[start : start + 300], atol=1e-6)
    np.testing.assert_array_equal(ranges, stream.ranges[0][start : start + 300])


def test_a_polar_network_takes_one_scan() -> None:
    with pytest.raises(ValueError, match="one scan"):
        SampleConfig(network_input="polar", num_scans=2)


def test_the_loss_goes_down_on_a_fixed_batch(jrdb: Recording) -> None:
    dataset = TrainingSet([prepare_stream(jrdb, POLAR)], POLAR)
    batch = dataset.batch(np.arange(4), np.random.default_rng(0), torch.device("cpu"))
    torch.manual_seed(0)
    model = TINY.build().train()
    optimizer = make_optimizer(model.parameters(), 3e-3)
    schedule = TrainSchedule()
    losses = [
        float(train_step(model, optimizer, batch, 3e-3, schedule, np.random.default_rng(i)).total)
        for i in range(25)
    ]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3])


def test_train_with_mixup_writes_a_student_the_facade_runs(jrdb: Recording, tmp_path: Path) -> None:
    config = TrainConfig(
        arch=TINY,
        schedule=TrainSchedule(batch_size=2, epochs=2, decay_start_epoch=0),
        cutouts_per_scan=32,
        mixup=True,
        flip=True,
        max_steps=3,
        out=tmp_path,
    )
    result = train(config, [jrdb], [jrdb], progress=False)
    assert len(result.history) == 3 and all(np.isfinite(s.loss) for s in result.history)
    assert result.manifest.arch == TINY and "AP0.5" in result.manifest.metrics
    network, _ = load_weights(result.model_dir)
    assert isinstance(network, Student)
    found = Detector(load_model(result.model_dir))(jrdb.frames[0].scan)
    assert found.instance_mask.shape == (1091,)


def test_cli_trains_a_student_of_the_given_width(tmp_path: Path) -> None:
    path = jrdb_file(tmp_path)
    parser = trainer_parser()
    out = tmp_path / "run"
    argv = ["train", "--arch", "student", "--width", "4", "--data", str(path)]
    argv += ["--max-steps", "2", "--out", str(out)]
    args = parser.parse_args(argv)
    assert args.run(args) == 0
    _, manifest = load_weights(out / "model")
    assert manifest.arch.model_dump()["width"] == 4 and manifest.training["steps"] == 2

    args = parser.parse_args([*argv[:1], "--arch", "drow3", *argv[3:]])
    with pytest.raises(ValueError, match="student's width"):
        args.run(args)


def has_fresh_statistics(norm: torch.nn.BatchNorm1d) -> bool:
    """Whether ``norm`` still has a new batch norm's running mean 0 and variance 1."""
    state = norm.state_dict()
    mean, var = state["running_mean"], state["running_var"]
    return torch.equal(mean, torch.zeros_like(mean)) and torch.equal(var, torch.ones_like(var))


@pytest.mark.parametrize("frozen", [False, True])
def test_frozen_batch_norms_keep_their_statistics_while_their_scale_learns(
    jrdb: Recording, tmp_path: Path, frozen: bool
) -> None:
    config = TrainConfig(
        arch=TINY,
        schedule=TrainSchedule(
            batch_size=2, epochs=2, decay_start_epoch=0, freeze_batchnorm=frozen
        ),
        max_steps=3,
        out=tmp_path,
    )
    result = train(config, [jrdb], progress=False)
    network, manifest = load_weights(result.model_dir)
    norms = [m for m in network.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert norms
    kept = [has_fresh_statistics(m) for m in norms]
    assert all(kept) if frozen else not any(kept)
    assert not all(torch.equal(m.weight, torch.ones_like(m.weight)) for m in norms)
    schedule = manifest.training["schedule"]
    assert isinstance(schedule, dict) and schedule["freeze_batchnorm"] is frozen
