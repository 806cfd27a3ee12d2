"""A robot's base install (``rangeteach[edge]``, no trainer, sim or onnx extra) runs
edge-agent through a whole session and keeps the ``rangeteach`` command working, saying
what to install for a command that needs more (``tests.slim`` hides the extras' modules)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from common.data.mcaplog import McapLog
from common.data.runlog import TOPIC_DETECTIONS
from edge.config import EdgeConfig, LogConfig, SourceConfig
from tests.hermetic import endpoint, hermetic

REPO = Path(__file__).resolve().parents[1]
STUDENT = REPO / "models" / "student-drow-like" / "model"


def run_slim(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tests.slim", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_modules_of_the_extras_are_hidden() -> None:
    hidden = run_slim("rangeteach", "eval-tracks", "--help")
    assert hidden.returncode == 0, hidden.stderr  # its scoring imports motmetrics only to run
    script = (
        "import sys; from tests.slim import NotInstalled; "
        "sys.meta_path.insert(0, NotInstalled()); import matplotlib"
    )
    blocked = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True
    )
    assert blocked.returncode == 1 and "No module named 'matplotlib'" in blocked.stderr


def test_edge_agent_detects_and_logs_a_whole_session_without_the_extras(tmp_path: Path) -> None:
    config = EdgeConfig(
        robot="r1",
        channel="site",
        source=SourceConfig(preset="budget-robot", seed=1, seconds=3.0),
        zenoh=hermetic(listen=(endpoint(0),)),
        cache_dir=tmp_path / "cache",
        log=LogConfig(directory=tmp_path / "logs"),
        initial_model=STUDENT,
    )
    config_file = tmp_path / "edge.yaml"
    config_file.write_text(yaml.safe_dump(config.model_dump(mode="json", exclude_defaults=True)))
    agent = run_slim("edge-agent", "--config", str(config_file))
    assert agent.returncode == 0, agent.stderr[-3000:]
    detections = 0
    for segment in sorted((tmp_path / "logs").rglob("*.mcap")):
        with McapLog(segment) as log:
            detections += sum(1 for _ in log.messages([TOPIC_DETECTIONS]))
    assert detections > 0


def test_the_rangeteach_command_works_and_names_the_extra_a_command_needs() -> None:
    assert run_slim("rangeteach", "--help").returncode == 0
    assert run_slim("rangeteach", "models", "list", "--help").returncode == 0
    for command in ("train", "demo", "experiment"):
        refused = run_slim("rangeteach", command, "--anything")
        assert refused.returncode == 2, refused.stderr
        assert "pip install 'rangeteach[trainer]'" in refused.stderr, refused.stderr
