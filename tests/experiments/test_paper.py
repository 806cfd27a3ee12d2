"""The paper's experiments: the tiny scale end to end and the plan of runs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from common.cli import main
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, save_weights
from experiments.cost import REFERENCE_CPU, estimate_seconds, measure_cost
from experiments.paper import (
    Experiment,
    RowResult,
    TrainRun,
    plan_for,
    plan_rows,
)
from experiments.paper_report import (
    ExperimentRecord,
    mean_metrics,
    paired_difference,
    spread,
    table_four_contrasts,
)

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


def run_tiny(out: Path) -> dict[str, Any]:
    code = main(
        ["--log-level", "WARNING", "experiment", "paper", "--scale", "tiny", "--out", str(out)]
    )
    assert code == 0
    return json.loads((out / "results.json").read_text())


def test_tiny_scale_fills_every_table_reruns_from_the_cache_and_adds_seeds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # No models/ here: the experiment pre-trains its own DROW3 on drow-like, as documented.
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "paper"
    first = run_tiny(out)

    report = (out / "report.md").read_text()
    for header in TABLE_HEADERS:
        assert header in report
    assert "rangeteach experiment paper --scale tiny" in report
    expected = {row.id for row in plan_rows(plan_for("tiny"))}
    assert {row["id"] for row in first["rows"]} == expected
    assert all(len(row["results"]) == 1 for row in first["rows"])
    for name in ("fig3_distances.png", "online_finetuning.png"):
        assert (out / name).read_bytes().startswith(b"\x89PNG")
    assert "pretraining" in first["stages_s"]

    by_id = {row["id"]: row["results"][0] for row in first["rows"]}
    assert 0.0 <= by_id["I.detector"]["metrics"]["TPR"] <= 100.0
    assert math.isfinite(by_id["II.pretrained.drow3"]["metrics"]["AP0.5"])
    curve = by_id["V-D.shuffle"]["metrics"]["curve"]
    assert [p["updates"] for p in curve] == [0, *plan_for("tiny").online_eval_at]
    # Table III's first row is Table II's second: one run.
    assert by_id["III.pseudo.drow3"]["directory"] == by_id["II.pseudo.drow3"]["directory"]
    assert {f["name"] for f in first["figures"]} >= {"Pseudo-label TPR", "Huberised >= BCE"}

    again = run_tiny(out)
    assert all(row["results"][0]["cached"] for row in again["rows"])
    assert [r["results"][0]["metrics"] for r in again["rows"]] == [
        r["results"][0]["metrics"] for r in first["rows"]
    ]

    # A second seed runs the training rows asked for again; the first seed's come from the
    # cache, and a row that trains nothing runs once.
    seeded = ["I.detector", "IV.bce.drow3", "IV.huber.drow3"]
    argv = ["--log-level", "WARNING", "experiment", "paper", "--scale", "tiny", "--out", str(out)]
    assert main([*argv, "--seeds", "2", "--only", *seeded]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"] == [1, 2]
    rows = {r["id"]: r for r in results["rows"]}
    assert [r["seed"] for r in rows["I.detector"]["results"]] == [1]
    assert [r["seed"] for r in rows["II.gt.drow3"]["results"]] == [1]  # not asked for
    for row in ("IV.bce.drow3", "IV.huber.drow3"):
        assert [(r["seed"], r["cached"]) for r in rows[row]["results"]] == [(1, True), (2, False)]
    aps = [r["metrics"]["AP0.5"] for r in rows["IV.huber.drow3"]["results"]]
    assert aps[0] != aps[1]  # another seed, another run
    assert rows["IV.huber.drow3"]["mean"]["AP0.5"] == pytest.approx(sum(aps) / 2)
    report = (out / "report.md").read_text()
    assert "seeds 1, 2: each training row is the mean ± sample sd" in report
    [huber_line] = [line for line in report.splitlines() if line.startswith("| Partially")]
    assert huber_line.count("±") == 4  # AP0.3, AP0.5, peak F1, EER
    [figure] = [f for f in results["figures"] if f["name"] == "Huberised >= BCE"]
    assert "over 2 paired seeds" in figure["ours"]
    [loss] = [line for line in report.splitlines() if "| Huberised - BCE, without mixup |" in line]
    assert "| 2 |" in loss  # the two seeds of both rows, paired
    contrasts = {c["contrast"]: c for c in results["table_iv_contrasts"]}
    assert contrasts["mixup - none, BCE"]["verdict"] == "one seed: not resolved"


def test_a_paired_difference_cancels_what_both_rows_of_a_seed_share() -> None:
    def results(row_id: str, aps: list[float]) -> list[RowResult]:
        row = next(r for r in plan_rows(plan_for("tiny")) if r.id == row_id)
        return [
            RowResult(row, "k", {"AP0.5": ap}, {}, Path("."), True, seed)
            for seed, ap in enumerate(aps, start=1)
        ]

    huber = results("IV.huber.drow3", [30.0, 40.0, 50.0])
    bce = results("IV.bce.drow3", [29.0, 38.0, 47.0])  # differences 1, 2, 3
    difference = paired_difference(huber, bce, "AP0.5")
    assert difference is not None and difference.seeds == 3
    assert difference.mean == pytest.approx(2.0)
    assert difference.se == pytest.approx(1.0 / math.sqrt(3))  # their sd 1 over sqrt(3)
    assert spread([30.0, 40.0, 50.0]) == pytest.approx(10.0)  # unpaired: noise dominates
    assert paired_difference(huber[:1], bce, "AP0.5") == (1.0, None, 1)
    assert mean_metrics(huber) == {"AP0.5": pytest.approx(40.0)}


def test_table_four_contrasts_pair_each_factor_at_both_levels_of_the_other() -> None:
    plan = plan_for("tiny")
    aps = {  # seeds 1-3; Huberised is 2 +- 0.6 below BCE with mixup, the rest is noise
        "IV.bce.drow3": [30.0, 32.0, 28.0],
        "IV.huber.drow3": [31.0, 30.0, 29.0],
        "IV.bce_mixup.drow3": [33.0, 35.0, 31.0],
        "IV.huber_mixup.drow3": [31.0, 32.0, 30.0],
    }
    rows = []
    for row in plan_rows(plan):
        found = [
            RowResult(row, "k", {"AP0.5": ap}, {}, Path("."), True, seed)
            for seed, ap in enumerate(aps.get(row.id, []), start=1)
        ]
        rows.append((row, found))
    record = ExperimentRecord(plan, "", (1, 2, 3), {}, {}, (), rows, {}, {}, 0.0)
    contrasts = {c.label: c for c in table_four_contrasts(record)}
    with_mixup = contrasts["Huberised - BCE, with mixup"]
    assert with_mixup.difference is not None
    assert with_mixup.difference.mean == pytest.approx(-2.0)
    assert with_mixup.verdict() == "more than two standard errors"  # se 0.58
    assert contrasts["Huberised - BCE, without mixup"].verdict() == (
        "within two standard errors: not resolved"  # +0.0 ± 1.0
    )
    bce_mixup = contrasts["mixup - none, BCE"].difference
    assert bce_mixup is not None and bce_mixup.mean == pytest.approx(3.0)
    assert bce_mixup.se == pytest.approx(0.0)
    one_seed = ExperimentRecord(
        plan, "", (1,), {}, {}, (), [(r, f[:1]) for r, f in rows], {}, {}, 0.0
    )
    assert {c.verdict() for c in table_four_contrasts(one_seed)} == {"one seed: not resolved"}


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
    plan = plan_for("small")  # on the reference CPU it was sized for
    minutes = sum(estimate_seconds(plan, plan_rows(plan), pretrain=False).values()) / 60
    assert 30.0 <= minutes <= 60.0


def test_the_estimate_on_this_cpu_scales_inference_and_training_by_what_it_measures() -> None:
    measured = measure_cost()
    assert measured.eval_per_beam > 0.0
    ratio = measured.step_per_cutout / REFERENCE_CPU.step_per_cutout
    assert measured.step_fixed == pytest.approx(REFERENCE_CPU.step_fixed * ratio)
    assert measured.sim_per_frame == REFERENCE_CPU.sim_per_frame  # not measured: kept
    plan = plan_for("small")
    rows = [r for r in plan_rows(plan) if r.id == "II.gt.drow3"]
    slower = measured.model_copy(update={"eval_per_beam": 2 * measured.eval_per_beam})
    base = estimate_seconds(plan, rows, pretrain=False, cost=measured)["Table II"]
    twice = estimate_seconds(plan, rows, pretrain=False, cost=slower)["Table II"]
    evaluation = plan.jrdb.test.frames() * plan.jrdb.test.beams() * measured.eval_per_beam
    assert twice - base == pytest.approx(evaluation)


def test_only_rejects_unknown_rows(tmp_path: Path) -> None:
    experiment = Experiment(plan_for("tiny"), tmp_path)
    with pytest.raises(ValueError, match="no such rows"):
        experiment.run_rows(plan_rows(plan_for("tiny")), only=["II.nonsense"])
