"""The paper's experiment on DROW and JRDB: the tiny plan through the real-data path, on
fixtures written by `rangeteach sim export`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.cli import main
from common.sim.export import ExportConfig, export
from experiments.datasets import DatasetSpec, jrdb_split_specs
from experiments.paper import plan_for, plan_rows, with_real_data


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("datasets")
    drow, jrdb = root / "DROW-data", root / "JRDB"
    export(ExportConfig(format="drow", out=drow, sequences=1, seconds=1.0, seed=21))
    export(ExportConfig(format="jrdb", out=jrdb, sequences=3, seconds=0.6, seed=101))
    return drow, jrdb


def test_jrdb_fixture_sequences_split_two_to_one(datasets: tuple[Path, Path]) -> None:
    train, test = jrdb_split_specs(datasets[1], limit=4)
    assert [p.stem for p in train.paths] == ["jrdb-like-seed101-seq000", "jrdb-like-seed101-seq001"]
    assert [p.stem for p in test.paths] == ["jrdb-like-seed101-seq002"]
    assert train.frames() == 8 and test.frames() == 4 and train.beams() == 1091


# A row of each kind on the datasets (the whole tiny plan is the simulator test's).
ROWS = (
    "I.true_boxes",
    "II.pretrained.drow3",
    "II.pseudo_ft.drow3",
    "III.all.drow3",
    "V-D.sequence",
)


def test_tiny_plan_runs_on_the_datasets(
    datasets: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    drow, jrdb = datasets
    monkeypatch.chdir(tmp_path)  # no shipped model here: the run pre-trains on DROW
    out = tmp_path / "paper"
    argv = ["--log-level", "WARNING", "experiment", "paper", "--scale", "tiny"]
    argv += ["--drow", str(drow), "--jrdb", str(jrdb), "--limit", "5", "--out", str(out)]
    assert main([*argv, "--only", *ROWS]) == 0

    results = json.loads((out / "results.json").read_text())
    plan = with_real_data(plan_for("tiny"), drow=drow, jrdb=jrdb, limit=5)
    assert isinstance(plan.jrdb.test, DatasetSpec) and isinstance(plan.pretrain_data, DatasetSpec)
    assert {r["id"] for r in results["rows"]} == {r.id for r in plan_rows(plan)}
    by_id = {r["id"]: r["results"][0] for r in results["rows"] if r["results"]}
    done = {i for i, r in by_id.items() if r is not None}
    assert done == {*ROWS, "IV.bce.drow3"}  # tiny's IV.bce is II.pseudo_ft's run
    assert by_id["II.pretrained.drow3"]["metrics"]["frames"] == 5  # held-out sequence, 5 frames
    assert 0.0 <= by_id["I.true_boxes"]["metrics"]["TPR"] <= 100.0  # from the 2D labels
    assert by_id["III.all.drow3"]["metrics"]["steps"] == 2
    curve = by_id["V-D.sequence"]["metrics"]["curve"]
    assert [p["updates"] for p in curve] == [0, *plan.online_eval_at]
    assert "pretraining" in results["stages_s"] and "data" not in results["stages_s"]
    report = (out / "report.md").read_text()
    assert "experiments on JRDB" in report and "--drow" in report
    assert "sequences of jrdb (jrdb-test)" in report
    assert not (out / "data").exists()  # nothing simulated


def test_limit_needs_a_dataset() -> None:
    assert main(["experiment", "paper", "--scale", "tiny", "--limit", "5", "--dry-run"]) == 2
