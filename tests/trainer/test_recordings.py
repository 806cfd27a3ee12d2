"""The trainer's entry points on ROS bags: ``--replay`` frames, ``rangeteach train --data``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import orjson
import pytest

from common.data.mcaplog import iter_messages
from common.data.recording import read_recording
from common.data.ros.export import export_bag
from common.data.ros.topics import TopicMapping
from common.data.runlog import TOPIC_EVENTS
from common.perception.weights import load_weights
from common.sim.export import write_sequence
from common.sim.scenarios import drow_like, jrdb_like
from common.sim.simulation import SequenceSimulator
from common.wire.signing import write_keypair
from trainer import cli, service_main
from trainer.dataset import load_recording
from trainer.spool import load_frames

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("trainer-bag")
    preset = jrdb_like()
    records = list(SequenceSimulator(preset, 6, 0).run(1.0))
    write_sequence(tmp / "seq.mcap", preset, records, {})
    export_bag([tmp / "seq.mcap"], tmp / "lobby", "mcap")
    return tmp / "lobby"


def test_replay_takes_a_bag_as_keyframes_of_one_boot(bag: Path) -> None:
    mapping = TopicMapping(calibration=bag / "calibration.yaml")
    frames = load_frames(bag, mapping)
    want = list(read_recording(bag, mapping))
    assert len(frames) == len(want) > 0
    assert {(f.robot, f.boot) for f in frames} == {("replay", "lobby")}
    assert [f.seq for f in frames] == list(range(len(want)))
    assert all(f.rig.cameras == jrdb_like().rig.cameras for f in frames)
    for got, frame in zip(frames, want, strict=True):
        assert got.frame.scan.stamp_ns == frame.scan.stamp_ns
        np.testing.assert_array_equal(got.frame.scan.ranges, frame.scan.ranges)
    assert sum(len(f.frame.boxes) for f in frames) > 0


def test_train_on_a_bag_with_pseudo_labels(tmp_path: Path, bag: Path) -> None:
    recording = load_recording(bag, TopicMapping(calibration=bag / "calibration.yaml"))
    assert recording.source == {"format": "rosbag2", "storage": "mcap"}
    assert sum(len(f.boxes) for f in recording.frames) > 0  # pseudo-labels come from these
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    out = tmp_path / "run"
    argv = ["train", "--arch", "drow3", "--data", str(bag), "--labels", "pseudo"]
    argv += ["--calibration", str(bag / "calibration.yaml")]
    argv += ["--max-steps", "2", "--cutouts-per-scan", "8", "--out", str(out)]
    args = parser.parse_args(argv)
    assert args.run(args) == 0
    _, manifest = load_weights(out / "model")
    assert manifest.training["labels"] == "pseudo" and manifest.training["steps"] == 2


def test_trainer_service_replays_a_bag_into_rounds(tmp_path: Path) -> None:
    # The shipped model is for the drow-like LiDAR; its camera calibrates from the bag itself.
    preset = drow_like()
    write_sequence(
        tmp_path / "seq.mcap", preset, list(SequenceSimulator(preset, 6, 0).run(4.0)), {}
    )
    bag = tmp_path / "corridor.bag"
    export_bag([tmp_path / "seq.mcap"], bag, "ros1")
    config_path = tmp_path / "trainer.yaml"
    config_path.write_text(
        "rounds:\n  min_new_frames: 60\n  min_frames: 30\n  max_steps: 1\n  batch_size: 4\n"
        "  gate: {guard_s: 0, min_frames: 2, min_people: 1, min_blocks: 2, block_s: 0.2}\n"
    )
    write_keypair(tmp_path / "keys", "trainer")
    argv = ["--config", str(config_path), "--channel", "lab", "--data-dir", str(tmp_path)]
    argv += ["--signing-key", str(tmp_path / "keys" / "trainer.key"), "--device", "cpu"]
    argv += ["--init-model", str(INIT_MODEL), "--replay", str(bag)]
    assert service_main.main(argv) == 0
    kinds = [
        orjson.loads(m.data)["kind"]
        for path in (tmp_path / "logs").glob("*.mcap")
        for m in iter_messages(path, [TOPIC_EVENTS])
    ]
    assert "round_started" in kinds
