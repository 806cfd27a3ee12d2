"""Training samples, the training loop, resume, and the pseudo-label statistics."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.frame import Frame, history_before
from common.data.geometry import polar_to_xy
from common.perception.detection import vote_positions
from common.perception.detector import to_scan_frame
from common.perception.models import DRSPAAM, ArchConfig
from common.perception.pseudo_labels import pseudo_labels_for_frame
from common.perception.weights import BeamOrder, ModelInfo, ScanGeometry, load_weights
from common.sim.export import write_sequence
from common.sim.scenarios import Preset, budget_robot, jrdb_like
from common.sim.simulation import SequenceSimulator, simulate_frames
from trainer import cli
from trainer.averaging import WeightAverage
from trainer.dataset import (
    Recording,
    SampleConfig,
    TrainingSet,
    balanced_points,
    mirror,
    prepare_stream,
    pseudo_targets,
    to_network_frame,
    truth_targets,
    view_of,
)
from trainer.mixup import TrainBatch
from trainer.propagation import PropagationParams
from trainer.schedule import TrainSchedule, make_optimizer
from trainer.targets import IGNORED, POSITIVE, TargetParams
from trainer.train import (
    TrainConfig,
    TrainResult,
    resolve_schedule,
    train,
    train_step,
    validation_metrics,
)

PADDING = 29.99
ORDERS: tuple[BeamOrder, BeamOrder] = ("cw", "ccw")


def recording(preset: Preset, seed: int, seconds: float, step: int = 1) -> Recording:
    frames = simulate_frames(preset, seed, seconds)[::step]
    return Recording(f"{preset.name}-{seed}", frames, preset.rig)


@pytest.fixture(scope="module")
def jrdb_train() -> Recording:
    return recording(jrdb_like(), seed=1, seconds=3.0)


@pytest.fixture(scope="module")
def jrdb_held_out() -> Recording:
    return recording(jrdb_like(), seed=3, seconds=1.0, step=2)


def busiest(rec: Recording) -> Frame:
    return max(rec.frames, key=lambda f: int(f.truth.visible.sum()) if f.truth else 0)


# ---------------------------------------------------------------- beam order


@pytest.mark.parametrize("order", ORDERS)
def test_network_frame_inverts_the_detectors_scan_frame(order: BeamOrder) -> None:
    xy = np.random.default_rng(0).normal(size=(20, 2)) * 5
    for offset in (0.0, -0.003, math.pi, 2.5):
        back = to_scan_frame(to_network_frame(xy, order, offset), order, offset)
        np.testing.assert_allclose(back, xy, atol=1e-5)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize(("make_preset", "seed"), [(jrdb_like, 1), (budget_robot, 0)])
def test_targets_decoded_as_the_detector_does_land_on_the_people(
    order: BeamOrder, make_preset: Callable[[], Preset], seed: int
) -> None:
    # budget-robot scans start at 0 rad: the network view is rotated by about pi.
    preset = make_preset()
    frame = busiest(recording(preset, seed=seed, seconds=0.5))
    assert frame.truth is not None
    view = view_of(frame, order, PADDING)
    targets = truth_targets(frame, view, order, TargetParams())
    positive = np.flatnonzero(targets.cls == POSITIVE)
    assert len(positive) > 10

    votes = vote_positions(view.ranges, view.phi, targets.reg)[positive]  # network frame
    landed = to_scan_frame(votes, order, view.offset)
    gap = np.linalg.norm(landed[:, None] - frame.truth.xy[None], axis=-1).min(axis=1)
    assert gap.max() < 1e-3

    # The positive beams themselves, in the scan's own order, lie at the people.
    beams = len(view.ranges) - 1 - positive if order == "cw" else positive
    scan = frame.scan
    points = polar_to_xy(scan.ranges[beams], scan.angles()[beams])
    near = np.linalg.norm(points[:, None] - frame.truth.xy[None], axis=-1).min(axis=1)
    assert near.max() < TargetParams().positive_radius


def test_clockwise_targets_are_the_mirrored_counter_clockwise_ones(jrdb_train: Recording) -> None:
    frame = busiest(jrdb_train)
    labels = pseudo_labels_for_frame(frame, jrdb_train.rig)
    assert len(labels.locations) > 0
    views = {order: view_of(frame, order, PADDING) for order in ORDERS}
    params = TargetParams()
    for cw, ccw in (
        (truth_targets(frame, views[o], o, params) for o in ORDERS),
        (pseudo_targets(labels, views[o], o, params) for o in ORDERS),
    ):
        flipped_scans, flipped_cls, flipped_reg, _ = mirror(
            views["cw"].ranges[None], cw.cls, cw.reg
        )
        np.testing.assert_array_equal(flipped_scans[0], views["ccw"].ranges)
        np.testing.assert_array_equal(flipped_cls, ccw.cls)
        np.testing.assert_allclose(flipped_reg, ccw.reg, atol=1e-4)


def test_a_trained_model_detects_people_where_they_are_not_mirrored(
    trained: TrainResult, jrdb_held_out: Recording
) -> None:
    network, manifest = load_weights(trained.model_dir)
    assert manifest.beam_order == "cw"
    # Where a model that mixed up the beam order would put the people.
    mirrored = [
        dataclasses.replace(f, truth=dataclasses.replace(f.truth, xy=f.truth.xy * [1.0, -1.0]))
        for f in jrdb_held_out.frames
        if f.truth is not None
    ]
    info = ModelInfo(arch=manifest.arch, beam_order=manifest.beam_order)
    flipped = validation_metrics(network, info, [Recording("m", mirrored, jrdb_held_out.rig)])
    assert manifest.metrics["AP0.5"] > flipped["AP0.5"] + 0.1  # about 0.2 against 0.0


# ---------------------------------------------------------------- samples


def test_balanced_points_take_half_positives_then_fill() -> None:
    rng = np.random.default_rng(0)
    cls = np.full(100, IGNORED, dtype=np.int8)
    cls[:5] = POSITIVE
    cls[5:60] = 0
    chosen = balanced_points(cls, 16, rng)
    assert len(np.unique(chosen)) == 16
    assert np.count_nonzero(cls[chosen] == POSITIVE) == 5  # all there are
    assert np.count_nonzero(cls[chosen] == IGNORED) == 0
    cls[5:60] = IGNORED
    chosen = balanced_points(cls, 16, rng)
    assert np.count_nonzero(cls[chosen] == POSITIVE) == 5  # topped up with ignored points
    cls[:] = POSITIVE
    cls[:3] = 0
    assert np.count_nonzero(cls[balanced_points(cls, 16, rng)] == POSITIVE) == 13


def test_sequences_repeat_the_first_scan_and_crops_are_consecutive(
    jrdb_train: Recording,
) -> None:
    config = SampleConfig(num_scans=10, crop_points=1000)
    short = Recording("short", jrdb_train.frames[:12], jrdb_train.rig)
    dataset = TrainingSet([prepare_stream(short, config)], config)
    sample = dataset.sample(0, np.random.default_rng(0))
    assert sample.cutouts.shape == (1000, 10, 56) and sample.cls.shape == (1000,)
    np.testing.assert_array_equal(sample.cutouts[:, 0], sample.cutouts[:, 9])  # frame 0 x10
    later = dataset.sample(11, np.random.default_rng(0))
    assert not np.array_equal(later.cutouts[:, 0], later.cutouts[:, 9])


def test_a_keyframe_with_history_trains_on_the_lidars_rate_not_on_earlier_keyframes(
    jrdb_train: Recording,
) -> None:
    config = SampleConfig(num_scans=3, labels="gt", crop_points=None, flip=False)
    every = Recording("every", jrdb_train.frames[:40], jrdb_train.rig)
    scans = [f.scan for f in every.frames]
    picked = (16, 24, 32)  # 2 Hz keyframes of a 15 Hz LiDAR; the last without history
    keyframes = [
        dataclasses.replace(
            every.frames[i], history=history_before(scans[i], scans[:i], 5) if i < 32 else None
        )
        for i in picked
    ]
    sparse = Recording("keyframes", keyframes, jrdb_train.rig)
    full_set = TrainingSet([prepare_stream(every, config)], config)
    sparse_set = TrainingSet([prepare_stream(sparse, config)], config)
    full_index = {int(f): i for i, f in enumerate(np.flatnonzero(full_set.streams[0].trainable()))}

    def cutouts(dataset: TrainingSet, index: int) -> np.ndarray:
        return dataset.sample(index, np.random.default_rng(0)).cutouts  # (K, T, L)

    with_history = cutouts(sparse_set, 1)
    np.testing.assert_array_equal(with_history[:, -1], cutouts(full_set, full_index[24])[:, -1])
    # The two scans before it are the LiDAR's, to the millimetre its history carries (which
    # moves a cutout's value by about 0.001, or more where a window's edge falls on a step).
    gap = np.abs(with_history - cutouts(full_set, full_index[24]))
    assert np.mean(gap > 2e-3) < 0.01  # 0.003
    without = cutouts(sparse_set, 2)  # the keyframes 16 and 24 before it, a second apart
    assert np.mean(np.abs(without - cutouts(full_set, full_index[32])) > 2e-3) > 0.2  # 0.46


def test_frames_without_ground_truth_are_refused_for_gt_labels(jrdb_train: Recording) -> None:
    frame = jrdb_train.frames[0]
    bare = Recording("bare", [Frame(frame.scan, frame.boxes)], jrdb_train.rig)
    with pytest.raises(ValueError, match="no ground truth"):
        prepare_stream(bare, SampleConfig(labels="gt"))
    assert prepare_stream(bare, SampleConfig(labels="pseudo")).cls.shape == (1, 1091)


def test_dr_spaam_steps_on_a_sequence_batch() -> None:
    torch.manual_seed(0)
    model = ArchConfig.of("dr_spaam", window_size=5).build().train()
    assert isinstance(model, DRSPAAM)
    gen = torch.Generator().manual_seed(0)
    batch = TrainBatch(
        torch.rand(2, 24, 3, 56, generator=gen) - 0.5,
        torch.randint(-2, 2, (2, 24), generator=gen),
        torch.randn(2, 24, 2, generator=gen),
    )
    schedule = TrainSchedule.dr_spaam()
    before = model.conv_cls.weight.detach().clone()
    losses = train_step(
        model, make_optimizer(model.parameters()), batch, 1e-3, schedule, np.random.default_rng(0)
    )
    assert torch.isfinite(losses.total) and not torch.equal(before, model.conv_cls.weight)


def test_schedule_overrides_keep_the_recipe_shape() -> None:
    config = TrainConfig(epochs=4, loss="huber", mixup=True)
    schedule = resolve_schedule(config)
    assert (schedule.epochs, schedule.decay_start_epoch) == (4, 1.0)  # 10 of 40 -> 1 of 4
    assert schedule.cls_loss == "huber" and schedule.mixup is not None
    spaam = resolve_schedule(TrainConfig(arch=ArchConfig.of("dr_spaam")))
    assert (spaam.num_scans, spaam.crop_points, spaam.batch_size) == (10, 1000, 4)
    with pytest.raises(ValueError, match="DROW3"):
        TrainConfig(arch=ArchConfig.of("dr_spaam"), cutouts_per_scan=8)


# ---------------------------------------------------------------- training


TRAIN_STEPS = 150


@pytest.fixture(scope="module")
def trained(
    jrdb_train: Recording, jrdb_held_out: Recording, tmp_path_factory: pytest.TempPathFactory
) -> TrainResult:
    config = TrainConfig(
        schedule=TrainSchedule(batch_size=4),
        cutouts_per_scan=16,
        max_steps=TRAIN_STEPS,
        out=tmp_path_factory.mktemp("train"),
    )
    return train(config, [jrdb_train], [jrdb_held_out], command="test", progress=False)


def test_training_lowers_the_loss_and_raises_ap(
    trained: TrainResult, jrdb_held_out: Recording
) -> None:
    losses = np.array([s.loss for s in trained.history])
    assert len(losses) == TRAIN_STEPS
    assert losses[-30:].mean() < 0.7 * losses[:10].mean()

    torch.manual_seed(0)  # the run's initial weights
    untrained = ArchConfig.of("drow3").build()
    info = ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw")
    before = validation_metrics(untrained, info, [jrdb_held_out])["AP0.5"]
    after = trained.manifest.metrics["AP0.5"]
    assert after > before + 0.1  # about 0.2 after 150 steps, from 0.0

    recorded = trained.manifest.training
    assert recorded["steps"] == TRAIN_STEPS and recorded["labels"] == "gt"
    assert recorded["seed"] == 0 and recorded["command"] == "test"
    assert trained.manifest.scan_geometry is None  # not asked to be tied to one LiDAR


def run_for(
    out: Path, steps: int, data: Recording, weight_average: float | None = None
) -> TrainResult:
    schedule = TrainSchedule(
        batch_size=2, epochs=2, decay_start_epoch=0, weight_average=weight_average
    )
    config = TrainConfig(
        schedule=schedule,
        cutouts_per_scan=8,
        mixup=True,
        flip=True,
        max_steps=steps,
        checkpoint_every=2,
        out=out,
    )
    return train(config, [data], progress=False)


@pytest.mark.parametrize("weight_average", [None, 0.5])
def test_resume_continues_at_the_step_and_matches_an_uninterrupted_run(
    tmp_path: Path, jrdb_train: Recording, weight_average: float | None
) -> None:
    data = Recording("few", jrdb_train.frames[:6], jrdb_train.rig)
    straight = run_for(tmp_path / "straight", 5, data, weight_average)
    run_for(tmp_path / "resumed", 3, data, weight_average)
    resumed = run_for(tmp_path / "resumed", 5, data, weight_average)
    assert resumed.first_step == 3 and [s.step for s in resumed.history] == [3, 4]
    assert [s.loss for s in resumed.history] == [s.loss for s in straight.history[3:]]
    a, _ = load_weights(straight.model_dir)
    b, _ = load_weights(resumed.model_dir)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key


def test_a_weight_averaged_run_writes_the_average_not_its_last_weights(
    tmp_path: Path, jrdb_train: Recording
) -> None:
    data = Recording("few", jrdb_train.frames[:6], jrdb_train.rig)
    averaged = run_for(tmp_path / "averaged", 4, data, weight_average=0.5)
    last = run_for(tmp_path / "last", 4, data)
    assert [s.loss for s in averaged.history] == [s.loss for s in last.history]  # same steps
    a, manifest = load_weights(averaged.model_dir)
    b, _ = load_weights(last.model_dir)
    weights = "head.weight" if "head.weight" in a.state_dict() else next(iter(a.state_dict()))
    assert not torch.equal(a.state_dict()[weights], b.state_dict()[weights])
    schedule = manifest.training["schedule"]
    assert isinstance(schedule, dict) and schedule["weight_average"] == 0.5


def test_the_average_moves_a_share_of_the_way_and_copies_counts() -> None:
    network = torch.nn.BatchNorm1d(2)
    average = WeightAverage(network, decay=0.75)
    with torch.no_grad():
        network.weight.fill_(5.0)  # from 1
    network.num_batches_tracked.fill_(3)  # type: ignore[union-attr]  # set: track_running_stats
    average.update(network)
    assert torch.allclose(average.state["weight"], torch.full((2,), 2.0))  # 1 + 0.25 * 4
    assert int(average.state["num_batches_tracked"]) == 3
    average.update(network)
    assert torch.allclose(average.state["weight"], torch.full((2,), 2.75))
    restored = WeightAverage(torch.nn.BatchNorm1d(2), decay=0.75)
    restored.restore(average.tensors())
    assert torch.equal(restored.state["weight"], average.state["weight"])
    with pytest.raises(ValueError, match="no weight average"):
        restored.restore({"model/weight": torch.zeros(2)})
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(network, decay=1.0)


def test_a_run_for_one_lidar_records_it_and_refuses_other_lidars(
    tmp_path: Path, jrdb_train: Recording
) -> None:
    jrdb = ScanGeometry.of_lidar(jrdb_train.rig.lidar)
    data = Recording("few", jrdb_train.frames[:4], jrdb_train.rig)
    config = TrainConfig(
        schedule=TrainSchedule(batch_size=2),
        cutouts_per_scan=8,
        max_steps=1,
        scan_geometry=jrdb,
        out=tmp_path / "jrdb",
    )
    result = train(config, [data], progress=False)
    assert result.manifest.scan_geometry == jrdb
    assert load_weights(result.model_dir)[1].scan_geometry == jrdb

    budget = recording(budget_robot(), seed=1, seconds=0.5)
    mixed = config.model_copy(update={"out": tmp_path / "mixed"})
    with pytest.raises(ValueError, match=r"1 recordings are not of the run's LiDAR \(1091 beams"):
        train(mixed, [data, budget], progress=False)
    budget_lidar = ScanGeometry.of_lidar(budget.rig.lidar)
    from_jrdb = config.model_copy(
        update={"scan_geometry": budget_lidar, "init": result.model_dir, "out": tmp_path / "b"}
    )
    with pytest.raises(ValueError, match="is for another LiDAR"):
        train(from_jrdb, [budget], progress=False)
    assert not (tmp_path / "mixed").exists() and not (tmp_path / "b").exists()


def test_resume_refuses_another_runs_file(tmp_path: Path, jrdb_train: Recording) -> None:
    data = Recording("few", jrdb_train.frames[:4], jrdb_train.rig)
    run_for(tmp_path, 2, data)
    other = Recording("few", jrdb_train.frames[1:5], jrdb_train.rig)
    with pytest.raises(ValueError, match="another run"):
        run_for(tmp_path, 3, Recording("other", other.frames, other.rig))


# ---------------------------------------------------------------- pseudo-label statistics


def test_pseudo_label_stats_are_sensible(jrdb_train: Recording, tmp_path: Path) -> None:
    detector = cli.label_stats([jrdb_train])
    true_boxes = cli.label_stats([jrdb_train], truth_boxes=True)
    for stats in (detector, true_boxes):
        assert 0.6 < stats.tpr <= 1.0 and 0.9 < stats.tnr <= 1.0
        assert len(stats.labels) > 0 and np.all(stats.labels < 20.0)
    assert detector.frames == len(jrdb_train.frames)
    cli.plot_distances(detector, tmp_path / "hist.png")
    assert (tmp_path / "hist.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_stats_and_train_on_an_mcap_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    preset = jrdb_like()
    path = tmp_path / "seq.mcap"
    write_sequence(path, preset, list(SequenceSimulator(preset, 1, 0).run(0.4)), {})
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())

    args = parser.parse_args(["pseudo-labels", "stats", "--data", str(path), "--propagate"])
    assert args.run(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"true_boxes", "detector_boxes_propagated"} <= report.keys()
    assert report["detector_boxes"]["carried_labels"] == 0

    out = tmp_path / "run"
    argv = ["train", "--arch", "drow3", "--data", str(path), "--labels", "pseudo"]
    argv += ["--max-steps", "2", "--cutouts-per-scan", "8", "--out", str(out), "--propagate"]
    args = parser.parse_args(argv)
    assert args.run(args) == 0
    _, manifest = load_weights(out / "model")
    assert manifest.training["labels"] == "pseudo" and manifest.training["steps"] == 2
    assert manifest.training["propagation"] == PropagationParams().model_dump(mode="json")
