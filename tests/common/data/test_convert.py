"""``rangeteach convert``: an edge run log and a trainer spool segment as rosbag2 MCAP."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from common.cli import main
from common.data.dataset import read_frames
from common.data.recording import read_recording
from common.data.ros.export import export_bag
from common.data.runlog import RunLog
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire.messages import Keyframe
from tests.common.data.test_recording import assert_same_frames
from trainer.spool import Spool


def test_an_edge_log_converts_with_its_detections_as_pose_arrays(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=8, seconds=1.0)
    people = np.array([[1.0, 0.5], [2.5, -1.0]])  # (2, 2)
    with RunLog(tmp_path / "log", "robot0", preset.rig) as log:
        for i, frame in enumerate(frames):
            log.write_frame(frame)
            log.write_detections(frame.scan.stamp_ns, people[: i % 3], np.ones(i % 3), 4)
            log.write_event(frame.scan.stamp_ns, "note", {"i": i})
    (segment,) = log.segments
    assert main(["convert", str(segment), "--out", str(tmp_path / "bag")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["written"]["/detections"] == len(frames)
    assert report["left_out"]["/events"] == len(frames)

    with AnyReader([tmp_path / "bag"]) as reader:
        (connection,) = [c for c in reader.connections if c.topic == "/detections"]
        assert connection.msgtype == "geometry_msgs/msg/PoseArray"
        poses: list[Any] = [
            reader.deserialize(raw, connection.msgtype)
            for _, _, raw in reader.messages([connection])
        ]
    assert [len(p.poses) for p in poses] == [i % 3 for i in range(len(frames))]
    assert all(p.header.frame_id == preset.rig.lidar.frame_id for p in poses)
    last = poses[2].poses[1].position
    assert (last.x, last.y) == (2.5, -1.0)
    assert_same_frames(list(read_recording(tmp_path / "bag")), list(read_frames(segment)))


def test_spool_segments_of_one_robot_convert_into_one_bag(tmp_path: Path) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=9, seconds=2.0)
    spool = Spool(tmp_path / "spool")
    for seq, frame in enumerate(frames[::2]):
        spool.add(Keyframe("r1", "boot-a", seq, preset.rig, frame))
    spool.close()
    files = spool.files()
    summary = export_bag(files, tmp_path / "spool-bag")
    assert summary.written["/scan"] == len(frames[::2]) and summary.left_out["/events"] > 0
    want = [f for path in files for f in read_frames(path)]
    assert_same_frames(list(read_recording(tmp_path / "spool-bag")), want)


def test_convert_refuses_an_existing_output_and_files_of_two_rigs(tmp_path: Path) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=1, seconds=0.5)
    moved = preset.rig.model_copy(
        update={"lidar": preset.rig.lidar.model_copy(update={"mounting_height": 0.5})}
    )
    paths = []
    for name, rig in (("a", preset.rig), ("b", moved)):
        with RunLog(tmp_path / name, "robot0", rig) as log:
            for frame in frames:
                log.write_frame(frame)
        paths += log.segments
    with pytest.raises(ValueError, match="another rig"):
        export_bag(paths, tmp_path / "both")
    (tmp_path / "taken").mkdir()
    assert main(["convert", str(paths[0]), "--out", str(tmp_path / "taken")]) == 2
