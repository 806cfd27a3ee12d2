"""``rangeteach sim`` end to end: MCAP files a reader accepts, a picture, the same frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.data.dataset import open_dataset, read_frames
from common.sim.cli import SimConfig, resolve_preset, run_config
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames


def test_sim_command_writes_datasets_and_a_picture(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    argv = ["sim", "--preset", "budget-robot", "--sequences", "2", "--seconds", "1.5"]
    code = main([*argv, "--seed", "3", "--out", str(out), "--plot", str(tmp_path / "f.png")])
    assert code == 0
    files = sorted(out.glob("*.mcap"))
    assert [f.name for f in files] == [
        "budget-robot-seed3-seq000.mcap",
        "budget-robot-seed3-seq001.mcap",
    ]
    assert not list(out.glob("*.part"))
    info = open_dataset(files[0])
    assert info.rig.lidar.beams == 400 and info.info["preset"] == "budget-robot"
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_frames_from_disk_equal_frames_in_memory(tmp_path: Path) -> None:
    config = SimConfig(preset="jrdb-like", sequences=1, seconds=2.0, seed=4, out=tmp_path)
    run_config(config)
    from_disk = list(read_frames(next(tmp_path.glob("*.mcap"))))
    in_memory = simulate_frames(jrdb_like(), seed=4, seconds=2.0)
    assert len(from_disk) == len(in_memory) == 30
    for a, b in zip(from_disk, in_memory, strict=True):
        np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
        assert [x.stamp_ns for x in a.boxes] == [x.stamp_ns for x in b.boxes]
        for x, y in zip(a.boxes, b.boxes, strict=True):
            np.testing.assert_array_equal(x.boxes, y.boxes)
            assert x.truth is not None and y.truth is not None
            np.testing.assert_array_equal(x.truth.box_person_ids, y.truth.box_person_ids)
        assert a.truth is not None and b.truth is not None
        np.testing.assert_array_equal(a.truth.ids, b.truth.ids)
        assert a.odometry == b.odometry


def test_preset_overrides_are_validated() -> None:
    config = SimConfig(preset_overrides={"people_max": 3, "noise": {"dropout": 0.2}})
    resolved = resolve_preset(config)
    assert resolved.people_max == 3 and resolved.noise.dropout == 0.2
    with pytest.raises(ValueError, match="people_max"):
        resolve_preset(SimConfig(preset_overrides={"people_min": 5, "people_max": 2}))


def test_bad_arguments_give_a_clear_error_not_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["sim", "--seconds", "-1", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "rangeteach sim: error:" in err and "seconds" in err and "Traceback" not in err
