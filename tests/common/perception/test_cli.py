"""``rangeteach eval`` on a simulated dataset: AP figures printed, a PR curve written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from common.cli import main
from common.data.ros.export import export_bag
from common.perception.models import DROW3, ArchConfig
from common.perception.weights import ModelInfo, save_weights
from common.sim.cli import SimConfig, run_config


def test_eval_prints_ap_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run_config(SimConfig(preset="jrdb-like", sequences=1, seconds=1.0, seed=1, out=tmp_path / "d"))
    torch.manual_seed(0)
    save_weights(tmp_path / "m", DROW3(), ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw"))
    data = [str(p) for p in (tmp_path / "d").glob("*.mcap")]
    plot = tmp_path / "pr.png"
    assert main(["eval", "--model", str(tmp_path / "m"), "--data", *data, "--plot", str(plot)]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["frames"] == 15
    assert {"AP0.3", "AP0.5", "peak_F1", "EER", "AP0.5_by_distance"} <= set(report)
    assert 0.0 <= report["AP0.5"] <= 100.0
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_eval_without_ground_truth_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "--model", str(tmp_path / "none"), "--data", "x.mcap"]) == 2
    assert "rangeteach eval: error:" in capsys.readouterr().err


def test_eval_reads_bags_beside_datasets_and_says_when_none_has_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_config(SimConfig(preset="drow-like", sequences=1, seconds=1.0, seed=2, out=tmp_path / "d"))
    (dataset,) = (tmp_path / "d").glob("*.mcap")
    export_bag([dataset], tmp_path / "bag")
    torch.manual_seed(0)
    save_weights(tmp_path / "m", DROW3(), ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw"))
    model = ["eval", "--model", str(tmp_path / "m")]
    assert (
        main([*model, "--data", str(dataset), str(tmp_path / "bag"), "--scan-topic", "/scan"]) == 0
    )
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["frames"] == 15  # a ROS bag carries no ground truth: only the dataset's count
    assert main([*model, "--data", str(tmp_path / "bag")]) == 2
    assert "has ground truth to evaluate against" in capsys.readouterr().err
    assert main([*model, "--data", str(tmp_path / "bag"), "--scan-topic", "/laser"]) == 2
    assert "no LaserScan topic /laser" in capsys.readouterr().err
