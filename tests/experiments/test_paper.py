"""The paper's experiments: the tiny scale end to end, label corrections, sample orders."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.cli import main
from common.perception.detection import vote_positions
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, save_weights
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from experiments.paper import (
    Experiment,
    TrainRun,
    estimate_seconds,
    plan_for,
    plan_rows,
)
from trainer.corrections import LabelCorrections, correct_targets
from trainer.dataset import Recording, SampleConfig, TrainingSet, prepare_stream
from trainer.pseudo_labels import PseudoLabelParams, PseudoLabels, generate_pseudo_labels
from trainer.targets import IGNORED, NEGATIVE, POSITIVE, make_pseudo_targets, make_targets
from trainer.train import epoch_batches, epoch_order

TABLE_HEADERS = (
    "## Table I",
    "## Table II",
    "## Table III",
    "## Table IV",
    "## V-D",
    "## budget-robot",
    "## Figures",
    "## Wall time per stage",
)


# ---------------------------------------------------------------- end to end


def run_tiny(out: Path) -> tuple[float, dict[str, Any]]:
    started = time.perf_counter()
    code = main(
        ["--log-level", "WARNING", "experiment", "paper", "--scale", "tiny", "--out", str(out)]
    )
    assert code == 0
    return time.perf_counter() - started, json.loads((out / "results.json").read_text())


def test_tiny_scale_fills_every_table_and_reruns_from_the_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # No models/ here: the experiment pre-trains its own DROW3 on drow-like, as documented.
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "paper"
    first_s, first = run_tiny(out)

    report = (out / "report.md").read_text()
    for header in TABLE_HEADERS:
        assert header in report
    assert "rangeteach experiment paper --scale tiny" in report
    expected = {row.id for row in plan_rows(plan_for("tiny"))}
    assert {row["id"] for row in first["rows"]} == expected
    assert all(row["result"] is not None for row in first["rows"])
    for name in ("fig3_distances.png", "online_finetuning.png"):
        assert (out / name).read_bytes().startswith(b"\x89PNG")
    assert "pretraining" in first["stages_s"]

    by_id = {row["id"]: row["result"] for row in first["rows"]}
    assert 0.0 <= by_id["I.detector"]["metrics"]["TPR"] <= 100.0
    assert math.isfinite(by_id["II.pretrained.drow3"]["metrics"]["AP0.5"])
    curve = by_id["V-D.shuffle"]["metrics"]["curve"]
    assert [p["updates"] for p in curve] == [0, *plan_for("tiny").online_eval_at]
    # Table III's first row is Table II's second: one run.
    assert by_id["III.pseudo.drow3"]["directory"] == by_id["II.pseudo.drow3"]["directory"]
    assert {f["name"] for f in first["figures"]} >= {"Pseudo-label TPR", "Huberised >= BCE"}

    again_s, again = run_tiny(out)
    assert all(row["result"]["cached"] for row in again["rows"])
    assert [r["result"]["metrics"] for r in again["rows"]] == [
        r["result"]["metrics"] for r in first["rows"]
    ]
    assert again_s < first_s / 4


# ---------------------------------------------------------------- the plan


def test_full_scale_rows_make_valid_training_runs(tmp_path: Path) -> None:
    plan = plan_for("full")
    rows = plan_rows(plan)
    assert len({r.id for r in rows}) == len(rows)
    given = tmp_path / "pretrained"
    save_weights(
        given,
        ArchConfig.of("drow3").build(),
        ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw"),
    )
    experiment = Experiment(plan, tmp_path, pretrained=given, device="cuda")
    for row in rows:
        if isinstance(row.run, TrainRun):
            config = experiment.train_config(row.run, tmp_path / row.id)
            assert config.cutouts_per_scan is None  # the paper: every cutout
            assert (config.init is not None) == row.run.fine_tune
    spaam = [r for r in rows if r.arch == "dr_spaam"]
    assert spaam and not any(isinstance(r.run, TrainRun) and r.run.fine_tune for r in spaam)


def test_small_scale_fits_the_cpu_budget() -> None:
    plan = plan_for("small")
    minutes = sum(estimate_seconds(plan, plan_rows(plan), pretrain=False).values()) / 60
    assert 30.0 <= minutes <= 60.0


def test_only_rejects_unknown_rows(tmp_path: Path) -> None:
    experiment = Experiment(plan_for("tiny"), tmp_path)
    with pytest.raises(ValueError, match="no such rows"):
        experiment.run_rows(plan_rows(plan_for("tiny")), only=["II.nonsense"])


# ---------------------------------------------------------------- corrections


def disk_scan(people: list[tuple[float, float]], beams: int = 720) -> tuple[np.ndarray, ...]:
    """A 360-degree scan of a round room (8 m) with a 0.15 m disk at each person."""
    phi = np.linspace(-np.pi, np.pi, beams, endpoint=False)
    r = np.full(beams, 8.0)
    for x, y in people:
        d, bearing = math.hypot(x, y), math.atan2(y, x)
        offset = np.angle(np.exp(1j * (phi - bearing)))
        r[np.abs(offset) < math.atan(0.15 / d)] = d - 0.1
    return r, phi


def test_corrections_remove_wrong_points_and_move_offsets_to_the_true_person() -> None:
    found, missed = (3.0, 0.0), (0.0, 4.0)
    r, phi = disk_scan([found, missed])
    # The camera located `found` 15 cm off, put a label on the wall behind the robot and
    # missed `missed`: its points lie outside every box, so they became negatives.
    labels_xy = np.array([[3.1, 0.1], [-8.0, 0.0]], dtype=np.float32)
    near_label = np.abs(np.angle(np.exp(1j * (phi - np.pi)))) < 0.2
    negative = (np.abs(phi) > 0.3) & ~near_label
    labels = PseudoLabels(
        labels_xy, np.zeros((2, 4), np.float32), negative, np.ones(2, np.float32), np.zeros(2)
    )
    pseudo = make_pseudo_targets(r, phi, labels)
    truth = make_targets(r, phi, np.array([found, missed]))
    on_wall = (pseudo.cls == POSITIVE) & (r > 7.0)
    on_missed = (pseudo.cls == NEGATIVE) & (truth.cls == POSITIVE)
    on_found = (pseudo.cls == POSITIVE) & (r < 7.0)
    assert on_wall.sum() > 5 and on_missed.sum() > 5 and on_found.sum() > 5

    no_fp = correct_targets(pseudo, truth, LabelCorrections(remove_false_positives=True))
    assert np.all(no_fp.cls[on_wall] == IGNORED)
    assert np.all(no_fp.cls[on_missed] == NEGATIVE)
    assert np.all(no_fp.cls[on_found] == POSITIVE)

    no_fn = correct_targets(pseudo, truth, LabelCorrections(remove_false_negatives=True))
    assert np.all(no_fn.cls[on_missed] == IGNORED)
    assert np.all(no_fn.cls[on_wall] == POSITIVE)
    untouched = ~on_missed
    np.testing.assert_array_equal(no_fn.cls[untouched], pseudo.cls[untouched])

    every = LabelCorrections(
        remove_false_positives=True, remove_false_negatives=True, correct_regression=True
    )
    fixed = correct_targets(pseudo, truth, every)
    before = vote_positions(r, phi, pseudo.reg)[on_found]
    after = vote_positions(r, phi, fixed.reg)[on_found]
    np.testing.assert_allclose(before, np.broadcast_to(labels_xy[0], before.shape), atol=1e-4)
    np.testing.assert_allclose(after, np.broadcast_to(found, after.shape), atol=1e-4)
    assert not np.any(fixed.reg[fixed.cls == IGNORED])


def test_regression_correction_needs_matching_classes() -> None:
    with pytest.raises(ValueError, match="remove_false_positives"):
        LabelCorrections(correct_regression=True)
    with pytest.raises(ValueError, match="pseudo-labels only"):
        SampleConfig(labels="gt", corrections=LabelCorrections(remove_false_negatives=True))


def test_unseen_points_are_negatives_only_under_the_release_rule() -> None:
    phi = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    r = np.full(360, 5.0)
    uv = np.stack([1000.0 - 300.0 * phi, np.full(360, 300.0)], axis=1)
    seen = np.abs(phi) < 0.8  # a forward camera
    box = np.array([[900.0, 100.0, 1100.0, 400.0]])  # around bearing 0
    ours = generate_pseudo_labels(r, phi, uv, box, np.array([0.9]), seen)
    release = generate_pseudo_labels(
        r, phi, uv, box, np.array([0.9]), seen, params=PseudoLabelParams(unseen_negative=True)
    )
    in_box = np.abs(uv[:, 0] - 1000.0) < 120.0
    assert not ours.negative[~seen].any()
    assert release.negative[~seen].all()
    np.testing.assert_array_equal(ours.negative[seen], release.negative[seen])
    assert not release.negative[in_box].any()


# ---------------------------------------------------------------- sample order


def test_within_sequence_order_never_mixes_sequences_in_a_batch() -> None:
    streams = np.repeat(np.arange(4), [13, 7, 20, 1])  # (41,)
    for epoch in range(3):
        batches = epoch_batches("sequence", 5, epoch, streams, batch_size=8)
        assert all(len(set(streams[b].tolist())) == 1 for b in batches)
        order = np.concatenate(batches)
        assert sorted(order.tolist()) == list(range(len(streams)))
        assert np.all(np.diff(streams[order]) >= 0)  # the sequences in their recorded order
        assert len(batches) == sum(math.ceil(n / 8) for n in (13, 7, 20, 1))
    shuffled = np.concatenate(epoch_batches("sequence", 5, 0, streams, 8))
    assert not np.array_equal(shuffled, np.arange(len(streams)))  # shuffled within each


def test_whole_split_order_is_unchanged() -> None:
    streams = np.repeat(np.arange(3), [10, 10, 5])
    batches = epoch_batches("shuffle", 2, 1, streams, batch_size=8)
    np.testing.assert_array_equal(np.concatenate(batches), epoch_order(2, 1, len(streams)))
    assert [len(b) for b in batches] == [8, 8, 8, 1]
    assert any(len(set(streams[b].tolist())) > 1 for b in batches)


def test_training_set_knows_each_samples_sequence() -> None:
    preset = jrdb_like()
    recordings = [
        Recording(f"seq{s}", simulate_frames(preset, 4, 0.3, sequence=s), preset.rig)
        for s in range(2)
    ]
    config = SampleConfig(labels="gt", cutouts_per_scan=8)
    dataset = TrainingSet([prepare_stream(r, config) for r in recordings], config)
    streams = dataset.sample_streams()
    assert streams.tolist() == sorted(streams.tolist()) and set(streams.tolist()) == {0, 1}
    for batch in epoch_batches("sequence", 0, 0, streams, 4):
        assert len({dataset.sample_streams()[i] for i in batch}) == 1
