"""The paper's experiments: the tiny scale end to end and the plan of runs."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from common.cli import main
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, save_weights
from experiments.paper import (
    Experiment,
    TrainRun,
    estimate_seconds,
    plan_for,
    plan_rows,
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
