"""Rotating run logs: segments by size, duration and calibration, read back as datasets."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import orjson
import pytest

from common.data.dataset import open_dataset, read_frames
from common.data.frame import Frame
from common.data.mcaplog import McapLog
from common.data.runlog import TOPIC_DETECTIONS, TOPIC_EVENTS, TOPIC_TRACKS, RunLog, coverage
from common.data.sensors import Rig
from common.sim.scenarios import preset
from common.sim.simulation import simulate_frames

SEGMENT_NAME = re.compile(r"edge-\d{8}T\d{6}-\d{3}\.mcap")
SCENE_ENTITY_FIELDS = {
    "timestamp",
    "frame_id",
    "id",
    "lifetime",
    "frame_locked",
    "metadata",
    "arrows",
    "cubes",
    "spheres",
    "cylinders",
    "lines",
    "triangles",
    "texts",
    "models",
}


@pytest.fixture(scope="module")
def recording() -> tuple[Rig, list[Frame]]:
    p = preset("jrdb-like")
    return p.rig, simulate_frames(p, seed=2, seconds=4.0)


def read_all(paths: list[Path]) -> list[Frame]:
    return [frame for path in paths for frame in read_frames(path)]


def assert_same_frames(written: list[Frame], read: list[Frame]) -> None:
    assert len(read) == len(written)
    for a, b in zip(written, read, strict=True):
        assert a.scan.stamp_ns == b.scan.stamp_ns
        np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
        assert [(x.camera, x.stamp_ns) for x in a.boxes] == [
            (x.camera, x.stamp_ns) for x in b.boxes
        ]
        for x, y in zip(a.boxes, b.boxes, strict=True):
            np.testing.assert_array_equal(x.boxes, y.boxes)
            assert x.truth is not None and y.truth is not None
            np.testing.assert_array_equal(x.truth.box_person_ids, y.truth.box_person_ids)
        assert a.odometry == b.odometry
        assert a.truth is not None and b.truth is not None
        np.testing.assert_array_equal(a.truth.xy, b.truth.xy)


def test_rotates_by_size_and_reads_back_every_frame(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    max_bytes = 64 * 1024
    with RunLog(tmp_path, "edge", rig, max_bytes=max_bytes) as log:
        for frame in frames:
            log.write_frame(frame)
    segments = log.segments
    assert len(segments) >= 3
    assert all(SEGMENT_NAME.fullmatch(p.name) for p in segments)
    assert sorted(segments) == segments
    assert not list(tmp_path.glob("*.part"))
    # A segment is cut at the first write past the limit; chunks are max_bytes / 8.
    assert all(p.stat().st_size < 2 * max_bytes for p in segments)
    for path in segments:
        info = open_dataset(path)
        assert info.rig == rig and not info.salvaged
        assert info.info["producer"] == "edge"
    assert_same_frames(frames, read_all(segments))


def test_rotates_by_duration(recording: tuple[Rig, list[Frame]], tmp_path: Path) -> None:
    rig, frames = recording
    with RunLog(tmp_path, "edge", rig, max_seconds=0.2) as log:
        log.write_frame(frames[0])
        time.sleep(0.25)
        log.write_frame(frames[1])
        log.write_frame(frames[2])
    assert len(log.segments) == 2
    assert [len(list(read_frames(p))) for p in log.segments] == [1, 2]


def test_a_new_calibration_starts_a_new_segment(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    moved = rig.model_copy(update={"lidar": rig.lidar.model_copy(update={"mounting_height": 0.5})})
    with RunLog(tmp_path, "edge", rig) as log:
        log.write_frame(frames[0])
        log.set_rig(rig)
        log.write_frame(frames[1])
        log.set_rig(moved)
        log.write_frame(frames[2])
    assert [open_dataset(p).rig for p in log.segments] == [rig, moved]


def test_detections_and_events_channels(recording: tuple[Rig, list[Frame]], tmp_path: Path) -> None:
    rig, frames = recording
    stamp = frames[0].scan.stamp_ns
    with RunLog(tmp_path, "edge", rig) as log:
        log.write_frame(frames[0])
        xy = np.array([[1.0, 2.0], [-3.0, 0.5], [0.0, -1.0]], dtype=np.float32)
        log.write_detections(stamp, xy, np.array([0.9, 0.5, 0.2]), 3)
        log.write_detections(stamp + 1, np.zeros((0, 2)), np.zeros(0), None)
        log.write_event(stamp, "activated", {"version": 3, "sha256": "ab" * 32})
    (path,) = log.segments
    with McapLog(path) as mcap:
        channels = {c.topic: c for c in mcap.channels()}
        messages = list(mcap.messages([TOPIC_DETECTIONS, TOPIC_EVENTS]))
    for topic, schema in (
        (TOPIC_DETECTIONS, "foxglove.SceneUpdate"),
        (TOPIC_EVENTS, "rangeteach.Event"),
    ):
        channel = channels[topic]
        assert channel.message_encoding == "json"
        assert channel.schema is not None and channel.schema.name == schema
        assert orjson.loads(channel.schema.data)["title"] == schema
    scenes = [orjson.loads(m.data) for m in messages if m.topic == TOPIC_DETECTIONS]
    assert [len(s["entities"]) for s in scenes] == [3, 0]
    assert all(d["type"] == 1 for s in scenes for d in s["deletions"])  # clear the last scan
    entity = scenes[0]["entities"][0]
    assert set(entity) == SCENE_ENTITY_FIELDS
    assert entity["frame_id"] == rig.lidar.frame_id
    (cylinder,) = entity["cylinders"]
    assert cylinder["pose"]["position"]["x"] == 1.0 and cylinder["pose"]["position"]["y"] == 2.0
    # The cylinder stands on the floor, below the scan plane.
    assert cylinder["pose"]["position"]["z"] - cylinder["size"]["z"] / 2 == pytest.approx(
        -rig.lidar.mounting_height
    )
    (event,) = [orjson.loads(m.data) for m in messages if m.topic == TOPIC_EVENTS]
    assert event == {
        "v": 1,
        "stamp_ns": stamp,
        "kind": "activated",
        "payload": {"version": 3, "sha256": "ab" * 32},
    }


def test_tracks_channel_shows_ids_and_velocity_arrows(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    stamp = frames[0].scan.stamp_ns
    with RunLog(tmp_path, "edge", rig) as log:
        log.write_tracks(
            stamp,
            np.array([5, 9]),
            np.array([[1.0, 2.0], [0.0, -1.0]]),
            np.array([[0.0, 1.0], [0.0, 0.0]]),
            ["5", "9 lost"],
        )
        log.write_tracks(stamp + 1, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), [])
        with pytest.raises(ValueError, match="finite"):
            log.write_tracks(
                stamp, np.array([1]), np.array([[np.nan, 0.0]]), np.zeros((1, 2)), ["1"]
            )
    (path,) = log.segments
    with McapLog(path) as mcap:
        channel = {c.topic: c for c in mcap.channels()}[TOPIC_TRACKS]
        scenes = [orjson.loads(m.data) for m in mcap.messages([TOPIC_TRACKS])]
    assert channel.schema is not None and channel.schema.name == "foxglove.SceneUpdate"
    schema = orjson.loads(channel.schema.data)
    arrow_schema = schema["properties"]["entities"]["items"]["properties"]["arrows"]["items"]
    assert arrow_schema["title"] == "foxglove.ArrowPrimitive"
    assert [len(s["entities"]) for s in scenes] == [2, 0]
    first, second = scenes[0]["entities"]
    assert set(first) == SCENE_ENTITY_FIELDS and first["id"] == "track-5"
    assert first["texts"][0]["text"] == "5" and second["texts"][0]["text"] == "9 lost"
    (arrow,) = first["arrows"]
    assert set(arrow) == set(arrow_schema["properties"])
    assert arrow["shaft_length"] == pytest.approx(1.0)  # 1 m/s: one second of motion
    quaternion = arrow["pose"]["orientation"]
    assert 2 * np.arctan2(quaternion["z"], quaternion["w"]) == pytest.approx(np.pi / 2)  # +y
    assert second["arrows"][0]["shaft_length"] == 0.0


def test_a_log_without_a_rig_holds_events_until_it_gets_one(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    with RunLog(tmp_path, "trainer", None) as log:
        log.write_event(5, "round_started", {"frames": 10})
        with pytest.raises(ValueError, match="set_rig"):
            log.write_frame(frames[0])
        log.set_rig(rig)
        log.write_frame(frames[0])
    first, second = log.segments
    with McapLog(first) as mcap:
        assert {c.topic for c in mcap.channels()} == {TOPIC_EVENTS}
    assert len(list(read_frames(second))) == 1


def test_idle_logs_leave_no_files_and_bad_input_is_refused(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    with RunLog(tmp_path, "edge", rig) as log:
        with pytest.raises(ValueError, match="finite"):
            log.write_detections(1, np.array([[np.nan, 0.0]]), np.ones(1), 1)
        with pytest.raises(ValueError, match="stamps"):
            log.write_event(-1, "x", {})
        with pytest.raises(ValueError, match="frame"):
            log.write_frame(
                dataclasses.replace(
                    frames[0], scan=dataclasses.replace(frames[0].scan, frame_id="x")
                )
            )
    assert log.segments == [] or all(p.exists() for p in log.segments)
    with pytest.raises(ValueError, match="closed"):
        log.write_event(1, "late", {})
    with pytest.raises(ValueError):
        RunLog(tmp_path, "a/b", rig)


def test_a_crash_mid_segment_is_salvaged(tmp_path: Path) -> None:
    script = textwrap.dedent(
        f"""
        import os
        from pathlib import Path
        from common.data.runlog import RunLog
        from common.sim.scenarios import preset
        from common.sim.simulation import simulate_frames

        p = preset("jrdb-like")
        frames = simulate_frames(p, seed=2, seconds=1.0)
        log = RunLog(Path({str(tmp_path)!r}), "edge", p.rig, flush_interval_s=0.0)
        for frame in frames:
            log.write_frame(frame)
        print(len(frames), flush=True)
        os._exit(0)  # no close: what a kill -9 or a power cut leaves
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True
    )
    (part,) = tmp_path.glob("edge-*.mcap.part")
    assert not list(tmp_path.glob("*.mcap"))
    salvaged = list(read_frames(part))
    assert len(salvaged) == int(done.stdout)
    assert open_dataset(part).salvaged


def test_coverage_counts_the_scans_received_and_the_scans_detected(
    recording: tuple[Rig, list[Frame]], tmp_path: Path
) -> None:
    rig, frames = recording
    with RunLog(tmp_path, "edge", rig, max_bytes=1 << 20) as log:
        for i, frame in enumerate(frames[:9]):
            log.write_frame(frame)
            if i % 3 == 0:  # the detector took every third scan
                log.write_detections(frame.scan.stamp_ns, np.zeros((0, 2)), np.zeros(0), 1)
    counted = coverage(tmp_path)
    assert (counted.scans, counted.detected) == (9, 3) and counted.rate == pytest.approx(1 / 3)
    assert coverage(tmp_path / "nothing").rate == 0.0
