"""``edge-agent --source rosbag BAG``: a recorded ROS robot replayed like any recording."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from common.data.recording import read_recording
from common.data.ros.export import export_bag
from common.data.ros.topics import TopicMapping
from common.sim.export import write_sequence
from common.sim.scenarios import jrdb_like
from common.sim.simulation import SequenceSimulator
from edge.main import open_source, resolve_config
from tests.edge.test_sources import assert_same_frame, read_all


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("rosbag")
    preset = jrdb_like()
    records = list(SequenceSimulator(preset, 2, 0).run(1.5))
    write_sequence(tmp / "seq.mcap", preset, records, {})
    export_bag([tmp / "seq.mcap"], tmp / "bag")
    return tmp / "bag"


def test_the_rosbag_source_gives_the_frames_of_the_bag_with_its_mapping(bag: Path) -> None:
    calibration = bag / "calibration.yaml"
    argv = ["--source", "rosbag", str(bag), "--speed", "1000", "--calibration", str(calibration)]
    argv += ["--camera", "pano=/camera/pano/detections"]
    config = resolve_config(argv, environ={})
    assert config.source.kind == "rosbag" and config.source.replay == (bag,)
    assert config.source.topics.calibration == calibration
    want = list(read_recording(bag, TopicMapping(calibration=calibration)))
    with open_source(config.source) as source:
        assert [c.name for c in source.rig.cameras] == ["pano"]
        got = read_all(source)
    assert len(got) == len(want) > 0 and any(item.frame.boxes for item in got)
    for item, frame in zip(got, want, strict=True):
        assert_same_frame(item.frame, frame)


def test_a_bag_replays_at_the_pace_of_its_stamps(bag: Path) -> None:
    config = resolve_config(["--source", "rosbag", str(bag), "--speed", "3"], environ={})
    with open_source(config.source) as source:
        started = time.monotonic()
        got = read_all(source)
        elapsed = time.monotonic() - started
    span_s = (got[-1].frame.scan.stamp_ns - got[0].frame.scan.stamp_ns) / 1e9
    assert 0.9 * span_s / 3.0 < elapsed < 2.0 * span_s / 3.0 + 0.5


def test_the_rosbag_source_needs_a_recording() -> None:
    with pytest.raises(ValidationError, match="source kind rosbag needs files"):
        resolve_config(["--source", "rosbag"], environ={})
