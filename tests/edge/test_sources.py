"""Edge sources: the simulator as a live robot and MCAP replay, paced by their stamps."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from common.data.dataset import DatasetError, read_frames
from common.data.frame import Frame
from common.sim.export import write_sequence
from common.sim.scenarios import Faults, Preset, budget_robot, drow_like
from common.sim.simulation import SequenceSimulator, simulate_frames
from edge.sources import ReplaySource, SimSource, Source, SourceFrame

FAST = 1000.0  # playback speed at which pacing never waits noticeably


def read_all(source: Source, limit: int = 10_000) -> list[SourceFrame]:
    out: list[SourceFrame] = []
    while not source.exhausted and len(out) < limit:
        item = source.read(timeout=1.0)
        if item is not None:
            out.append(item)
    return out


def assert_same_frame(got: Frame, want: Frame, offset_ns: int = 0) -> None:
    assert got.scan.stamp_ns == want.scan.stamp_ns + offset_ns
    np.testing.assert_array_equal(got.scan.ranges, want.scan.ranges)
    assert [(b.camera, b.stamp_ns - offset_ns) for b in got.boxes] == [
        (b.camera, b.stamp_ns) for b in want.boxes
    ]
    for g, w in zip(got.boxes, want.boxes, strict=True):
        np.testing.assert_array_equal(g.boxes, w.boxes)
        np.testing.assert_array_equal(g.scores, w.scores)
    assert (got.odometry is None) == (want.odometry is None)
    if got.odometry is not None and want.odometry is not None:
        assert got.odometry.stamp_ns == want.odometry.stamp_ns + offset_ns
        assert (got.odometry.x, got.odometry.yaw) == (want.odometry.x, want.odometry.yaw)
    assert (got.truth is None) == (want.truth is None)
    if got.truth is not None and want.truth is not None:
        np.testing.assert_array_equal(got.truth.ids, want.truth.ids)
        np.testing.assert_array_equal(got.truth.xy, want.truth.xy)


def early_camera_preset() -> Preset:
    """Camera stamps 80 ms before capture: records leave the simulator out of stamp order."""
    return drow_like().model_copy(update={"faults": Faults(time_offset_s=-0.08)})


@pytest.mark.parametrize("make_preset", [budget_robot, early_camera_preset])
def test_sim_source_gives_the_frames_of_simulate_frames(make_preset: Callable[[], Preset]) -> None:
    preset = make_preset()
    want = simulate_frames(preset, seed=4, seconds=2.0)
    with SimSource(preset, seed=4, seconds=2.0, speed=FAST) as source:
        got = read_all(source)
        assert source.read(timeout=0.0) is None
    assert len(got) == len(want) > 0
    for item, frame in zip(got, want, strict=True):
        assert item.rig == preset.rig
        assert_same_frame(item.frame, frame)
    assert any(f.boxes for f in want)


def test_sim_source_is_paced_by_the_wall_clock() -> None:
    preset = budget_robot()  # 10 Hz LiDAR
    with SimSource(preset, seed=1, speed=4.0) as source:
        assert source.read(timeout=1.0) is not None
        started = time.monotonic()
        assert source.read(timeout=0.0) is None  # the next scan is 25 ms away
        frames = [source.read(timeout=1.0) for _ in range(8)]
        elapsed = time.monotonic() - started
    assert all(f is not None for f in frames)
    # Never ahead of the sensors' pace; how far behind depends on the machine's load.
    assert elapsed > 8 * 0.025 * 0.9


def test_close_wakes_a_waiting_read() -> None:
    source = SimSource(budget_robot(), seed=1, speed=0.01)  # one scan every 10 s
    assert source.read(timeout=1.0) is not None
    threading.Timer(0.1, source.close).start()
    started = time.monotonic()
    assert source.read(timeout=None) is None
    assert time.monotonic() - started < 2.0


def test_endless_sim_chains_sequences_on_one_clock() -> None:
    preset = budget_robot()
    with SimSource(preset, seed=2, speed=FAST, sequence_seconds=0.5) as source:
        got = [source.read(timeout=1.0) for _ in range(16)]  # three sequences of 5 scans
    frames = [g.frame for g in got if g is not None]
    stamps = np.array([f.scan.stamp_ns for f in frames])
    assert len(frames) == 16
    assert (np.diff(stamps) == 100_000_000).all()  # one scan period, also across sequences
    second = simulate_frames(preset, seed=2, seconds=0.5, sequence=1)
    for got_frame, want in zip(frames[5:10], second, strict=True):
        assert_same_frame(got_frame, want, offset_ns=500_000_000)


def simulated_file(directory: Path, seed: int, seconds: float = 2.0) -> Path:
    preset = budget_robot()
    records = list(SequenceSimulator(preset, seed, 0).run(seconds))
    path = directory / f"budget-seed{seed}.mcap"
    write_sequence(path, preset, records, {"preset": preset.name})
    return path


def test_replay_gives_the_frames_of_the_file(tmp_path: Path) -> None:
    path = simulated_file(tmp_path, seed=3)
    want = list(read_frames(path))
    with ReplaySource([path], speed=FAST) as source:
        assert source.rig == budget_robot().rig
        got = read_all(source)
    assert len(got) == len(want) == 20
    for item, frame in zip(got, want, strict=True):
        assert_same_frame(item.frame, frame)


def test_replay_is_paced_by_its_stamps(tmp_path: Path) -> None:
    path = simulated_file(tmp_path, seed=3, seconds=1.0)
    with ReplaySource([path], speed=5.0) as source:
        started = time.monotonic()
        got = read_all(source)
        elapsed = time.monotonic() - started
    span_s = (got[-1].frame.scan.stamp_ns - got[0].frame.scan.stamp_ns) / 1e9
    assert 0.9 * span_s / 5.0 < elapsed < 2.0 * span_s / 5.0 + 0.3


def test_looped_replay_keeps_time_increasing(tmp_path: Path) -> None:
    path = simulated_file(tmp_path, seed=5, seconds=1.0)
    want = list(read_frames(path))
    with ReplaySource([path, path], speed=FAST, loop=True) as source:
        got = [source.read(timeout=1.0) for _ in range(4 * len(want))]
        assert not source.exhausted
    frames = [g.frame for g in got if g is not None]
    stamps = np.array([f.scan.stamp_ns for f in frames])
    assert len(frames) == 4 * len(want)
    assert (np.diff(stamps) == 100_000_000).all()
    for k in range(4):
        for got_frame, frame in zip(frames[k * 10 : (k + 1) * 10], want, strict=True):
            assert_same_frame(got_frame, frame, offset_ns=k * 1_000_000_000)


def test_replay_refuses_a_file_that_is_not_a_dataset(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(DatasetError, match=r"notes\.mcap"):
        ReplaySource([bad])
