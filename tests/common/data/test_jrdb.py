"""JRDB layout: `sim export` fixtures (ROS 1 bags and prepared lasers) read back frame for
frame; the release's ground rule and frames; bad files."""

from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np
import orjson
import pytest

from common.data.frame import Frame
from common.data.jrdb import (
    CAMERA,
    JrdbError,
    SequenceFiles,
    base_to_laser,
    jrdb_sequences,
    laser_to_base,
    open_jrdb,
    read_jrdb,
    stitched_camera,
)
from common.sim.export import ExportConfig, export, export_preset
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames

SEED, SECONDS = 3, 2.0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("jrdb")
    export(ExportConfig(format="jrdb", out=out, sequences=1, seconds=SECONDS, seed=SEED))
    return out / "train_dataset"


@pytest.fixture(scope="module")
def simulated() -> list[Frame]:
    return simulate_frames(export_preset("jrdb"), SEED, SECONDS)


def copy_of(dataset: Path, tmp_path: Path) -> SequenceFiles:
    shutil.copytree(dataset, tmp_path / "train_dataset")
    [bag] = jrdb_sequences(tmp_path / "train_dataset")
    return SequenceFiles(tmp_path / "train_dataset", bag.stem)


def test_stitched_camera_is_the_jrdb_like_panorama() -> None:
    pano = jrdb_like().rig.camera("pano")
    camera = stitched_camera()
    assert camera.name == CAMERA
    assert camera.model_dump(exclude={"name"}) == pano.model_dump(exclude={"name"})


def test_frames_of_the_base_and_the_laser() -> None:
    # SPEC 9: the laser is turned pi/120 about z against the base.
    ahead = base_to_laser(np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(ahead, [[math.cos(math.pi / 120), -math.sin(math.pi / 120)]])
    xy = np.array([[3.0, -1.0], [0.5, 2.0]])
    np.testing.assert_allclose(laser_to_base(base_to_laser(xy)), xy, atol=1e-12)


@pytest.mark.parametrize("prefer", ["rosbag", "lasers"])
def test_export_reads_back_frame_for_frame(
    dataset: Path, simulated: list[Frame], prefer: str
) -> None:
    [path] = jrdb_sequences(dataset, prefer=prefer)  # type: ignore[arg-type]
    started = time.perf_counter()
    reader = read_jrdb(path)
    frames = list(reader)
    assert time.perf_counter() - started < 10.0
    assert not reader.skipped
    assert reader.info.source == prefer and reader.info.info["split"] == "train"
    assert len(frames) == len(simulated) == 30
    # sensor_msgs/LaserScan keeps its angles as float32: a few nanoradians off.
    np.testing.assert_allclose(
        reader.info.rig.lidar.angles(), np.linspace(-np.pi, np.pi, 1091), rtol=0, atol=1e-6
    )
    for got, want in zip(frames, simulated, strict=True):
        np.testing.assert_array_equal(got.scan.ranges, want.scan.ranges)  # NaN = NaN here
        np.testing.assert_allclose(got.scan.angles(), want.scan.angles(), rtol=0, atol=1e-6)
        assert got.scan.stamp_ns == want.scan.stamp_ns
        assert got.truth is not None and want.truth is not None
        np.testing.assert_array_equal(got.truth.ids, want.truth.ids)
        np.testing.assert_allclose(got.truth.xy, want.truth.xy, atol=1e-5)
        np.testing.assert_array_equal(got.truth.num_points, want.truth.num_points)
        [boxes] = got.boxes
        assert boxes.camera == CAMERA
        if not want.boxes:
            # No image before this scan (the simulation's first): JRDB pairs the nearest.
            assert got is frames[0] and boxes.stamp_ns > got.scan.stamp_ns
            continue
        [expected] = want.boxes
        assert abs(boxes.stamp_ns - expected.stamp_ns) < 1000  # json seconds: < 1 us
        np.testing.assert_allclose(boxes.boxes, expected.boxes, atol=1e-3)
        np.testing.assert_allclose(boxes.scores, expected.scores, atol=1e-6)
        assert boxes.truth is not None and expected.truth is not None
        np.testing.assert_array_equal(boxes.truth.person_ids, expected.truth.person_ids)
        np.testing.assert_allclose(boxes.truth.person_boxes, expected.truth.person_boxes, atol=1e-3)


def test_release_tables_without_the_prepared_one_match_the_same(
    dataset: Path, tmp_path: Path
) -> None:
    files = copy_of(dataset, tmp_path)
    want = list(read_jrdb(files.bag))
    (files.timestamps / "frames_pc_im_laser.json").unlink()
    got = list(read_jrdb(files.bag))
    assert [f.scan.stamp_ns for f in got] == [f.scan.stamp_ns for f in want]
    assert [f.boxes[0].stamp_ns for f in got] == [f.boxes[0].stamp_ns for f in want]
    (files.timestamps / "frames_pc.json").unlink()
    with pytest.raises(JrdbError, match=r"frames_pc\.json: missing"):
        list(read_jrdb(files.bag))


def _edit(path: Path, change: object) -> None:
    value = orjson.loads(path.read_bytes())
    change(value)  # type: ignore[operator]
    path.write_bytes(orjson.dumps(value))


def test_only_boxes_on_the_ground_are_people(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)

    def lift_first(value: dict[str, dict[str, list[dict[str, dict[str, float]]]]]) -> None:
        box = value["labels"]["000000.pcd"][0]["box"]
        box["cz"] = -0.69 + box["h"] / 2 + 0.01  # its bottom above the release's -0.69 m

    _edit(files.labels_3d, lift_first)
    first = next(read_jrdb(files.bag))
    others = list(read_jrdb(files.lasers))[1]
    assert first.truth is not None and others.truth is not None
    assert len(first.truth.ids) == len(others.truth.ids) - 1


def test_bad_json_names_file_and_line(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)
    files.detections.write_text('{"detections":\n {"000000.jpg": [}\n')
    with pytest.raises(JrdbError, match=r"detections_2d_stitched/.*\.json:2: not JSON"):
        list(read_jrdb(files.bag))


def test_malformed_labels_and_detections_are_counted_drops(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)

    def nan_label(value: dict[str, dict[str, list[dict[str, dict[str, float]]]]]) -> None:
        value["labels"]["000001.pcd"][0]["box"]["cx"] = float("nan")  # orjson: null

    def short_box(value: dict[str, dict[str, list[dict[str, list[float]]]]]) -> None:
        for entries in value["detections"].values():
            if entries:
                entries[0]["box"] = entries[0]["box"][:3]
                break

    _edit(files.labels_3d, nan_label)
    _edit(files.detections, short_box)
    reader = read_jrdb(files.bag)
    frames = list(reader)
    assert len(frames) == 30
    assert frames[1].truth is None and frames[2].truth is not None
    assert reader.skipped["labels"] == 1 and reader.skipped["detections"] >= 1
    assert sum(1 for f in frames if f.boxes == ()) >= 1
    assert len(list(read_jrdb(files.bag, frames="annotated"))) == 29


def test_missing_labels_leave_frames_without_truth(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)
    files.labels_3d.unlink()
    frames = list(read_jrdb(files.bag))
    assert len(frames) == 30 and all(f.truth is None for f in frames)
    assert all(len(f.boxes) == 1 for f in frames)  # the detections are still there


def test_broken_bag_and_wrong_paths_are_clear_errors(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)
    files.bag.write_bytes(files.bag.read_bytes()[:200])
    with pytest.raises(JrdbError, match=r"\.bag: "):
        open_jrdb(files.bag)
    with pytest.raises(JrdbError, match="not a JRDB sequence"):
        open_jrdb(tmp_path / "somewhere.bag")
    (files.lasers / "000003.txt").write_text("1.0 2.0 nope")
    with pytest.raises(JrdbError, match=r"000003\.txt: not a scan"):
        list(read_jrdb(files.lasers))


def test_scans_without_a_cloud_frame_keep_boxes_but_no_truth(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)

    def drop_and_share(value: dict[str, list[dict[str, object]]]) -> None:
        frames = value["data"]
        frames[4] = frames[5]  # scan 4 loses its cloud frame, scan 5 gets two
        del frames[7]  # and scan 7 none at all

    _edit(files.timestamps / "frames_pc_im_laser.json", drop_and_share)
    reader = read_jrdb(files.lasers)
    frames = list(reader)
    assert len(frames) == 30 and reader.skipped["shared scans"] == 1
    assert [i for i, f in enumerate(frames) if f.truth is None] == [4, 7]
    # The nearest image's detections, as for any scan.
    assert len(frames[4].boxes) == 1 and frames[4].boxes[0].stamp_ns < frames[5].boxes[0].stamp_ns
    assert len(list(read_jrdb(files.lasers, frames="annotated"))) == 28


def test_a_sequence_without_images_has_frames_without_boxes(dataset: Path, tmp_path: Path) -> None:
    files = copy_of(dataset, tmp_path)
    (files.timestamps / "frames_pc_im_laser.json").unlink()
    _edit(files.timestamps / "frames_img.json", lambda value: value["data"].clear())
    frames = list(read_jrdb(files.bag))
    assert len(frames) == 30 and all(f.boxes == () and f.truth is not None for f in frames)
