"""DROW v2 layout: `sim export` fixtures read back frame for frame; the frame; bad files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.data.drow import (
    DrowError,
    drow_lidar,
    drow_sequences,
    open_drow,
    read_drow,
    write_drow_sequence,
)
from common.data.frame import Frame, Scan
from common.perception.detector import network_view
from common.sim.export import ExportConfig, export, export_preset
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames

SEED, SECONDS = 3, 2.0


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drow")
    config = ExportConfig(
        format="drow", out=out, sequences=1, seconds=SECONDS, seed=SEED, annotate_every=3
    )
    [csv] = export(config)
    return csv


@pytest.fixture(scope="module")
def simulated() -> list[Frame]:
    return simulate_frames(export_preset("drow"), SEED, SECONDS)


def test_drow_like_preset_is_drow_s_scanner() -> None:
    spec, drow = drow_like().rig.lidar, drow_lidar()
    assert spec.beams == drow.beams == 450
    np.testing.assert_allclose(spec.angles(), drow.angles(), atol=1e-12)
    np.testing.assert_allclose(
        drow.angles(), np.linspace(-np.radians(112.25), np.radians(112.25), 450)
    )
    assert drow.mounting_height == spec.mounting_height == 0.37


def test_export_reads_back_frame_for_frame(exported: Path, simulated: list[Frame]) -> None:
    reader = read_drow(exported)
    frames = list(reader)
    assert not reader.skipped
    assert len(frames) == len(simulated) == 30
    assert reader.info.rig.cameras == () and reader.info.info["split"] == "train"
    for i, (got, want) in enumerate(zip(frames, simulated, strict=True)):
        np.testing.assert_array_equal(got.scan.ranges, want.scan.ranges)  # %.9g: exact
        np.testing.assert_allclose(got.scan.angles(), want.scan.angles(), atol=1e-12)
        assert got.scan.stamp_ns == want.scan.stamp_ns
        assert got.odometry == want.odometry
        assert got.boxes == ()  # DROW has no camera
        if i % 3:
            assert got.truth is None  # un-annotated scans stay frames without truth
            continue
        assert got.truth is not None and want.truth is not None
        np.testing.assert_allclose(got.truth.xy, want.truth.xy, atol=1e-5)
        np.testing.assert_array_equal(got.truth.num_points, want.truth.num_points)
        assert got.truth.stamp_ns == want.scan.stamp_ns


def test_annotated_selection_and_limit(exported: Path) -> None:
    annotated = list(read_drow(exported, frames="annotated"))
    assert len(annotated) == 10 and all(f.truth is not None for f in annotated)
    assert len(list(read_drow(exported, frames="annotated", limit=4))) == 4


def test_csv_order_is_the_clockwise_drow_frame(tmp_path: Path) -> None:
    # One wall point on csv beam 10 and one person at DROW phi = +0.5 rad (to the right).
    lidar = drow_lidar()
    csv_ranges = np.full(450, 7.0, dtype=np.float32)
    csv_ranges[10] = 2.0
    (tmp_path / "s.csv").write_text(f"5,12.5,{','.join(map(str, csv_ranges))}\n")
    (tmp_path / "s.wp").write_text("5,[[3.0, 0.5]]\n")
    (tmp_path / "s.wc").write_text("5,[[4.0, -0.25]]\n")
    (tmp_path / "s.wa").write_text("5,[]\n")
    [frame] = list(read_drow(tmp_path / "s.csv"))
    # REP-103: beam 10 of the csv (DROW phi -107.25 degrees, the robot's left) is +107.25.
    assert frame.scan.ranges[449 - 10] == 2.0
    assert math.isclose(frame.scan.angles()[449 - 10], math.radians(107.25), abs_tol=1e-9)
    assert frame.truth is not None
    np.testing.assert_allclose(
        frame.truth.xy,
        [[3 * math.cos(0.5), -3 * math.sin(0.5)], [4 * math.cos(0.25), 4 * math.sin(0.25)]],
        atol=1e-6,
    )
    assert frame.scan.stamp_ns == 12_500_000_000
    # A model trained as the release trained (beam order cw) sees the csv's order.
    ranges, _, _ = network_view(frame.scan, "cw", 29.99)
    np.testing.assert_array_equal(ranges, csv_ranges)
    assert lidar.frame_id == frame.scan.frame_id


def _sequence(directory: Path, lines: int = 4) -> Path:
    scan = Scan(
        0,
        "laser",
        drow_lidar().angle_min,
        drow_lidar().angle_increment,
        0.05,
        30.0,
        np.linspace(1.0, 5.0, 450, dtype=np.float32),
    )
    frames = [
        Frame(scan=Scan(**{**vars(scan), "stamp_ns": i * 66_000_000}), truth=None)
        for i in range(lines)
    ]
    csv = write_drow_sequence(directory, "seq", frames)
    (directory / "seq.wp").write_text("0,[[1.0, 0.1]]\n2,[[2.0, 0.2]]\n")
    (directory / "seq.wc").write_text("0,[]\n2,[]\n")
    (directory / "seq.wa").write_text("0,[]\n2,[]\n")
    return csv


def test_short_csv_line_is_dropped_and_counted(tmp_path: Path) -> None:
    csv = _sequence(tmp_path)
    lines = csv.read_text().splitlines()
    lines[1] = ",".join(lines[1].split(",")[:300])  # cut short, as a truncated copy would be
    csv.write_text("\n".join(lines) + "\n")
    reader = read_drow(csv)
    frames = list(reader)
    assert len(frames) == 3 and reader.skipped["scan lines"] == 1
    assert [f.truth is not None for f in frames] == [True, True, False]


def test_bad_json_and_nan_annotations_unannotate_their_scan(tmp_path: Path) -> None:
    csv = _sequence(tmp_path)
    (tmp_path / "seq.wp").write_text("0,[[1.0, 0.1]\n2,[[NaN, 0.2]]\n")
    (tmp_path / "seq.wc").write_text("0,[]\n2,[[1.0, NaN]]\n")
    reader = read_drow(csv)
    frames = list(reader)
    assert len(frames) == 4 and all(f.truth is None for f in frames)
    assert reader.skipped["annotation lines"] == 3  # a bad line never costs a crash
    assert reader.skipped["incomplete annotations"] == 2
    (tmp_path / "seq.wp").write_text('0,[{"r": 1.0}]\n2,[[2.0, 0.2, 9.0]]\n')
    (tmp_path / "seq.wc").write_text("0,[]\n2,[]\n")
    reader = read_drow(csv)
    assert all(f.truth is None for f in reader) and reader.skipped["annotation lines"] == 2


def test_missing_annotation_file_names_it(tmp_path: Path) -> None:
    csv = _sequence(tmp_path)
    (tmp_path / "seq.wa").unlink()
    with pytest.raises(DrowError, match=r"seq\.wa: missing"):
        open_drow(csv)


def test_unreadable_csv_names_the_file(tmp_path: Path) -> None:
    csv = _sequence(tmp_path)
    csv.write_bytes(b"\xff\xfe\x00garbage\n")
    with pytest.raises(DrowError, match=r"seq\.csv: cannot read"):
        list(read_drow(csv))


def test_writer_refuses_other_scanners(tmp_path: Path) -> None:
    scan = Scan(0, "laser", 0.0, 0.01, 0.05, 30.0, np.ones(400, dtype=np.float32))
    with pytest.raises(ValueError, match="450 beams"):
        write_drow_sequence(tmp_path, "x", [Frame(scan=scan)])


def test_sim_export_command_writes_a_split(tmp_path: Path) -> None:
    argv = ["sim", "export", "--format", "drow", str(tmp_path), "--sequences", "2"]
    assert main([*argv, "--seconds", "0.5", "--split", "val"]) == 0
    files = drow_sequences(tmp_path, "val")
    assert [f.name for f in files] == ["drow-like-seed7-seq000.csv", "drow-like-seed7-seq001.csv"]
    assert all(f.with_suffix(s).is_file() for f in files for s in (".wp", ".wc", ".wa", ".odom2"))
    assert main(["sim", "export", "--format", "drow", str(tmp_path), "--split", "dev"]) == 2
