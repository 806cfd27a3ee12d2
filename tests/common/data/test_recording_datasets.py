"""The one frame reader also reads the public datasets (a DROW csv, a JRDB bag or lasers)
and the simulator's rosbag2 export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.data.drow import read_drow
from common.data.jrdb import jrdb_sequences, read_jrdb
from common.data.recording import detect_format, open_recording, read_recording
from common.sim.export import ExportConfig, export
from common.sim.scenarios import budget_robot
from common.sim.simulation import simulate_frames


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("datasets")
    [csv] = export(ExportConfig(format="drow", out=out / "drow", sequences=1, seconds=2.0))
    export(ExportConfig(format="jrdb", out=out / "jrdb", sequences=1, seconds=2.0))
    return csv, out / "jrdb" / "train_dataset"


def test_dataset_paths_are_told_apart_from_plain_bags(exported: tuple[Path, Path]) -> None:
    csv, jrdb = exported
    (bag,) = jrdb_sequences(jrdb)
    (lasers,) = jrdb_sequences(jrdb, prefer="lasers")
    assert detect_format(csv) == ("drow", csv)
    assert detect_format(bag)[0] == "jrdb" and detect_format(lasers)[0] == "jrdb"
    assert open_recording(csv).rig.lidar.beams == 450
    assert open_recording(bag).rig.cameras[0].name == "stitched"


def test_read_recording_gives_the_loaders_frames(exported: tuple[Path, Path]) -> None:
    csv, jrdb = exported
    for path, direct in (
        (csv, read_drow(csv)),
        (jrdb_sequences(jrdb)[0], read_jrdb(jrdb_sequences(jrdb)[0])),
    ):
        through = list(read_recording(path))
        expected = list(direct)
        assert len(through) == len(expected) > 0
        for a, b in zip(through, expected, strict=True):
            assert a.scan.stamp_ns == b.scan.stamp_ns
            np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
            assert (a.truth is None) == (b.truth is None)


def test_sim_export_rosbag2_reads_back_as_the_simulators_frames(tmp_path: Path) -> None:
    config = ExportConfig(
        format="rosbag2", out=tmp_path, sequences=1, seconds=1.0, preset="budget-robot"
    )
    [bag] = export(config)
    assert detect_format(bag)[0] == "rosbag2" and (bag / "metadata.yaml").is_file()
    frames = list(read_recording(bag))
    simulated = simulate_frames(budget_robot(), config.seed, 1.0)
    assert [f.scan.stamp_ns for f in frames] == [f.scan.stamp_ns for f in simulated]
    for a, b in zip(frames, simulated, strict=True):
        np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
    assert sum(len(f.boxes) for f in frames) == sum(len(f.boxes) for f in simulated) > 0
