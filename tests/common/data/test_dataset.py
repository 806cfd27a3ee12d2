"""Dataset files: exact round trip, Foxglove-valid views, crash safety and salvage, rejects."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import orjson
import pytest
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

from common.data.dataset import (
    BOXES_SCHEMA,
    CALIBRATION_METADATA,
    DATASET_METADATA,
    JSON_ENCODING,
    RAW_ENCODING,
    SCAN_RAW_SCHEMA,
    TOPIC_SCAN_RAW,
    DatasetError,
    DatasetWriter,
    PayloadError,
    boxes_topic,
    decode_boxes,
    decode_odometry,
    decode_scan_raw,
    encode_boxes,
    encode_scan_raw,
    encode_scan_view,
    open_dataset,
    read_frames,
)
from common.data.frame import (
    BoxTruth,
    CameraBoxes,
    Frame,
    GroundTruth,
    Odometry,
    Scan,
    ScanHistory,
    history_before,
)
from common.data.mcaplog import (
    McapLog,
    McapWriter,
    SchemaSpec,
    iter_messages,
    read_attachments,
    read_metadata,
)
from common.data.sensors import CylindricalCamera, LidarSpec, PinholeCamera, Rig, mount_camera
from tests.foxglove_scan import check_scan_channel

MS = 1_000_000
BEAMS = 64
T0 = 1_700_000_000 * 1_000_000_000  # an epoch stamp, well beyond float64's integer precision
PERIOD = 100 * MS

LIDAR = LidarSpec(
    beams=BEAMS,
    angle_min=-np.pi,
    angle_increment=2 * np.pi / BEAMS,
    range_min=0.05,
    range_max=25.0,
    mounting_height=0.5,
    rate_hz=10.0,
)
RIG = Rig(
    lidar=LIDAR,
    cameras=(
        CylindricalCamera(
            name="pano",
            width=1000,
            height=200,
            f=200.0,
            cy=100.0,
            T_camera_lidar=mount_camera(0.0, 0.0, 0.4, optical=False),
        ),
        PinholeCamera(
            name="front",
            width=640,
            height=480,
            fx=400.0,
            fy=400.0,
            cx=320.0,
            cy=240.0,
            T_camera_lidar=mount_camera(0.1, 0.0, 0.3, optical=True),
        ),
    ),
)


def make_scan(i: int, rng: np.random.Generator) -> Scan:
    ranges = rng.uniform(0.1, 20.0, BEAMS).astype(np.float32)
    ranges[[0, 5, 9, 13]] = [np.nan, np.inf, 0.0, 30.0]  # no-returns as a sensor reports them
    ranges[20] = np.float32(-np.nan)
    return Scan(
        T0 + i * PERIOD,
        LIDAR.frame_id,
        LIDAR.angle_min,
        LIDAR.angle_increment,
        LIDAR.range_min,
        LIDAR.range_max,
        ranges,
    )


def make_boxes(camera: str, stamp_ns: int, rng: np.random.Generator, n: int) -> CameraBoxes:
    corner = rng.uniform(0, 150, (n, 2)).astype(np.float32)
    xyxy = np.concatenate([corner, corner + np.float32(33.3)], axis=1)  # (n, 4)
    truth = BoxTruth(
        box_person_ids=np.arange(n, dtype=np.int64) - 1,
        person_ids=np.array([4, 8], dtype=np.int64),
        person_boxes=rng.uniform(0, 100, (2, 4)).astype(np.float32),
        visible_fraction=np.array([0.25, 1.0], dtype=np.float32),
    )
    return CameraBoxes(stamp_ns, camera, xyxy, rng.random(n).astype(np.float32), truth)


def make_truth(stamp_ns: int, rng: np.random.Generator) -> GroundTruth:
    return GroundTruth(
        stamp_ns,
        np.array([4, 8, 15], dtype=np.int64),
        rng.normal(0, 3, (3, 2)).astype(np.float32),
        np.array([0, 5, 12], dtype=np.int32),
    )


def write_frame(writer: DatasetWriter, i: int, rng: np.random.Generator) -> Frame:
    """One frame in stamp order: boxes (before the scan), odometry, scan, truth."""
    scan = make_scan(i, rng)
    pano = make_boxes("pano", scan.stamp_ns - 20 * MS, rng, n=i % 3)
    front = make_boxes("front", scan.stamp_ns - 30 * MS, rng, n=2)
    odometry = Odometry(scan.stamp_ns, 0.1 * i, -0.2 * i, 0.01 * i, 0.5, -0.05)
    truth = make_truth(scan.stamp_ns, rng)
    writer.write_boxes(pano)
    writer.write_boxes(front)
    writer.write_odometry(odometry)
    writer.write_scan(scan)
    writer.write_truth(truth)
    return Frame(scan, (pano, front), odometry, truth)


def write_sequence(path: Path, n: int, chunk_size: int = 1 << 20) -> list[Frame]:
    rng = np.random.default_rng(7)
    with DatasetWriter(path, RIG, {"preset": "test", "seed": "7"}, chunk_size=chunk_size) as w:
        return [write_frame(w, i, rng) for i in range(n)]


def assert_same_scan(a: Scan, b: Scan) -> None:
    assert a.ranges.dtype == np.float32 and a.ranges.tobytes() == b.ranges.tobytes()
    assert (a.stamp_ns, a.frame_id, a.angle_min, a.angle_increment, a.range_min, a.range_max) == (
        b.stamp_ns,
        b.frame_id,
        b.angle_min,
        b.angle_increment,
        b.range_min,
        b.range_max,
    )


def assert_same_frame(got: Frame, want: Frame) -> None:
    assert_same_scan(got.scan, want.scan)
    assert [b.camera for b in got.boxes] == [b.camera for b in want.boxes]
    for g, w in zip(got.boxes, want.boxes, strict=True):
        assert g.stamp_ns == w.stamp_ns
        np.testing.assert_array_equal(g.boxes, w.boxes)
        assert g.boxes.dtype == np.float32 and g.boxes.shape == (len(w.boxes), 4)
        np.testing.assert_array_equal(g.scores, w.scores)
        assert g.truth is not None and w.truth is not None
        for field in ("box_person_ids", "person_ids", "person_boxes", "visible_fraction"):
            np.testing.assert_array_equal(getattr(g.truth, field), getattr(w.truth, field))
    assert got.odometry == want.odometry
    assert got.truth is not None and want.truth is not None
    for field in ("stamp_ns", "ids", "xy", "num_points"):
        np.testing.assert_array_equal(getattr(got.truth, field), getattr(want.truth, field))


def test_round_trip_is_exact(tmp_path: Path) -> None:
    written = write_sequence(tmp_path / "seq", 6)
    info = open_dataset(tmp_path / "seq.mcap")
    assert info.rig.model_dump_json() == RIG.model_dump_json() and dict(info.info) == {
        "preset": "test",
        "seed": "7",
    }
    assert not info.salvaged and info.message_counts is not None
    assert info.message_counts[TOPIC_SCAN_RAW] == 6 and info.message_counts["/truth/people"] == 6
    assert {"/camera/pano/annotations", "/truth/camera/front"} <= info.topics
    got = list(read_frames(tmp_path / "seq.mcap"))
    assert len(got) == len(written)
    for g, w in zip(got, written, strict=True):
        assert_same_frame(g, w)


def test_scan_view_is_a_valid_foxglove_laser_scan(tmp_path: Path) -> None:
    write_sequence(tmp_path / "seq", 2)
    assert check_scan_channel(tmp_path / "seq.mcap") == 2
    # NaN, inf, 0, beyond range_max and -NaN are NaN; the rest are mm-rounded ranges.
    scan = make_scan(0, np.random.default_rng(7))
    view = LaserScan.FromString(encode_scan_view(scan))
    invalid = [i for i, r in enumerate(view.ranges) if np.isnan(r)]
    assert invalid == [0, 5, 9, 13, 20]
    assert view.ranges[1] == pytest.approx(float(scan.ranges[1]), abs=5e-4)
    assert view.timestamp.ToNanoseconds() == scan.stamp_ns and view.frame_id == scan.frame_id


def test_every_json_payload_has_exactly_its_schema_fields(tmp_path: Path) -> None:
    write_sequence(tmp_path / "seq", 3)
    with McapLog(tmp_path / "seq.mcap") as log:
        schemas = {
            c.topic: orjson.loads(c.schema.data)
            for c in log.channels()
            if c.message_encoding == JSON_ENCODING and c.schema is not None
        }
        messages = list(log.messages(schemas))
    # /scan is protobuf (test_scan_view_is_a_valid_foxglove_laser_scan); 8 JSON channels.
    assert "/scan" not in schemas
    assert len(schemas) == 8 and len(messages) == 3 * 8
    for message in messages:
        schema, payload = schemas[message.topic], orjson.loads(message.data)
        assert schema["title"] == message.schema_name
        assert set(payload) == set(schema["properties"]) == set(schema["required"])
        if message.schema_name == "foxglove.ImageAnnotations":
            for key in ("points", "texts"):
                required = set(schema["properties"][key]["items"]["required"])
                assert all(set(item) == required for item in payload[key])


def test_json_payloads_reject_non_finite_values() -> None:
    boxes = CameraBoxes(
        0, "pano", np.array([[0, 0, np.nan, 1]], np.float32), np.ones(1, np.float32)
    )
    with pytest.raises(ValueError, match="non-finite"):
        encode_boxes(boxes)
    with pytest.raises(ValueError, match="shape"):
        encode_boxes(CameraBoxes(0, "pano", np.zeros((2, 3), np.float32), np.ones(2, np.float32)))
    nulls = b'{"v":1,"stamp_ns":1,"camera":"pano","boxes":[[0,0,null,1]],"scores":[1]}'
    with pytest.raises(PayloadError, match="non-finite"):
        decode_boxes(nulls)


def test_finished_file_appears_only_on_close(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with DatasetWriter(tmp_path / "seq", RIG) as writer:
        write_frame(writer, 0, rng)
        assert (tmp_path / "seq.mcap.part").exists()
        assert not (tmp_path / "seq.mcap").exists()
    assert writer.path == tmp_path / "seq.mcap" and writer.path.exists()
    assert not (tmp_path / "seq.mcap.part").exists()
    with pytest.raises(FileExistsError):
        DatasetWriter(tmp_path / "seq.mcap", RIG)
    (tmp_path / "crashed.mcap.part").write_bytes(b"")
    with pytest.raises(FileExistsError, match="salvage"):
        DatasetWriter(tmp_path / "crashed", RIG)
    with DatasetWriter(tmp_path / "seq", RIG, overwrite=True):
        pass
    with pytest.raises(TypeError, match="str"):
        DatasetWriter(tmp_path / "other", RIG, {"seed": 7})  # type: ignore[dict-item]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crashed.mcap.part", "seq.mcap"]


@pytest.mark.parametrize("by_timer", [True, False])
def test_flushed_but_unfinished_file_reads_back(tmp_path: Path, by_timer: bool) -> None:
    rng = np.random.default_rng(7)
    part = tmp_path / "seq.mcap.part"
    interval = 0.0 if by_timer else 3600.0
    with DatasetWriter(tmp_path / "seq", RIG, flush_interval_s=interval) as writer:
        written = [write_frame(writer, i, rng) for i in range(5)]
        if not by_timer:
            writer.sync()
        reader = read_frames(part)
        got = list(reader)
        assert reader.info.salvaged and reader.info.message_counts is None
        write_frame(writer, 5, rng)
    assert len(got) == 5
    for g, w in zip(got, written, strict=True):
        assert_same_frame(g, w)


def test_crash_inside_the_block_leaves_a_salvageable_part(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    with pytest.raises(RuntimeError, match="boom"), DatasetWriter(tmp_path / "seq", RIG) as writer:
        written = [write_frame(writer, i, rng) for i in range(3)]
        raise RuntimeError("boom")
    assert not (tmp_path / "seq.mcap").exists()
    got = list(read_frames(tmp_path / "seq.mcap.part"))
    assert [f.scan.stamp_ns for f in got] == [f.scan.stamp_ns for f in written]


def test_truncated_copy_salvages_its_complete_chunks(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    written = write_sequence(tmp_path / "seq", 40, chunk_size=2048)
    whole = tmp_path / "seq.mcap"
    full = list(iter_messages(whole))
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: int(0.7 * len(data))])

    with caplog.at_level(logging.WARNING):
        salvaged = list(iter_messages(cut))
    assert "cut.mcap" in caplog.text and "footer" in caplog.text
    # All that comes back is exactly a prefix of the whole file's stream.
    assert 0 < len(salvaged) < len(full)
    assert salvaged == full[: len(salvaged)]

    reader = read_frames(cut)
    got = list(reader)
    assert reader.info.salvaged and reader.info.rig.model_dump() == RIG.model_dump()
    assert 10 < len(got) < 40
    for g, w in zip(got[:-1], written, strict=False):  # the last may have lost its truth
        assert_same_frame(g, w)


def test_a_torn_region_stops_the_salvage_there(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    write_sequence(tmp_path / "seq", 40, chunk_size=2048)
    whole = (tmp_path / "seq.mcap").read_bytes()
    full = list(iter_messages(tmp_path / "seq.mcap"))
    (tmp_path / "cut.mcap").write_bytes(whole[: int(0.8 * len(whole))])
    torn = bytearray(whole[: int(0.8 * len(whole))])
    at = len(torn) // 2
    torn[at : at + 300] = bytes(300)  # a page the crash never wrote
    (tmp_path / "torn.mcap").write_bytes(torn)
    with caplog.at_level(logging.WARNING):
        cut = list(iter_messages(tmp_path / "cut.mcap"))
        salvaged = list(iter_messages(tmp_path / "torn.mcap"))
    assert 0 < len(salvaged) < len(cut) <= len(full)
    # What comes back is the whole file's messages in the same order, less the torn chunk
    # and all after it (chunks overlap in time, so it need not be a prefix).
    rest = iter(full)
    assert all(any(m == f for f in rest) for m in salvaged)
    assert "stopping at damaged record" in caplog.text


def test_salvage_returns_log_time_order_across_chunks(tmp_path: Path) -> None:
    schema = SchemaSpec("t", "jsonschema", b"{}")
    stamps = [50, 10, 40, 20, 30, 60, 5, 70]  # written out of order, small chunks
    with McapWriter(tmp_path / "x", chunk_size=64) as writer:
        channel = writer.channel("/t", "json", schema)
        for s in stamps:
            writer.write(channel, s, orjson.dumps(s))
    data = (tmp_path / "x.mcap").read_bytes()
    with McapLog(tmp_path / "x.mcap") as log:
        assert not log.salvaged
        whole = [m.log_time_ns for m in log.messages()]
    # Cut just before the DataEnd record: every chunk is intact, the footer is gone.
    (tmp_path / "cut.mcap").write_bytes(data[: data.rindex(b"\x0f\x04" + bytes(7))])
    with McapLog(tmp_path / "cut.mcap") as log:
        assert log.salvaged
        salvaged = [m.log_time_ns for m in log.messages(["/t"])]
    assert whole == salvaged == sorted(stamps)


def test_metadata_and_attachments_survive_a_cut(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x", chunk_size=64) as writer:
        writer.add_metadata("calib", {"k": "v"})
        writer.add_attachment("notes.txt", "text/plain", b"hello", log_time_ns=3)
        channel = writer.channel("/t", "json")
        for s in range(50):
            writer.write(channel, s, b"{}")
    data = (tmp_path / "x.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    for name in ("x.mcap", "cut.mcap"):
        assert read_metadata(tmp_path / name) == {"calib": {"k": "v"}}
        (attachment,) = read_attachments(tmp_path / name)
        assert (attachment.name, attachment.media_type, attachment.data) == (
            "notes.txt",
            "text/plain",
            b"hello",
        )
        assert attachment.log_time_ns == 3


def test_not_mcap_is_rejected_naming_the_file(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("just some text, not a log\n")
    for read in (open_dataset, read_frames, lambda p: list(iter_messages(p))):
        with pytest.raises(DatasetError, match=r"notes\.mcap"):
            read(bogus)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"empty\.mcap"):
        open_dataset(tmp_path / "empty.mcap")


def hand_written(path: Path, *, calibration: bool = True, version: str = "1") -> McapWriter:
    """A writer with the dataset's metadata, for files DatasetWriter would never write."""
    writer = McapWriter(path)
    if calibration:
        writer.add_metadata(CALIBRATION_METADATA, {"rig": RIG.model_dump_json()})
    writer.add_metadata(DATASET_METADATA, {"format_version": version})
    return writer


def test_file_without_scan_raw_is_rejected(tmp_path: Path) -> None:
    with hand_written(tmp_path / "x") as writer:
        channel = writer.channel(boxes_topic("pano"), JSON_ENCODING, BOXES_SCHEMA)
        writer.write(channel, 1, encode_boxes(make_boxes("pano", 1, np.random.default_rng(0), 1)))
    with pytest.raises(DatasetError, match="/scan/raw"):
        read_frames(tmp_path / "x.mcap")


def test_file_without_calibration_is_rejected(tmp_path: Path) -> None:
    with hand_written(tmp_path / "x", calibration=False) as writer:
        channel = writer.channel(TOPIC_SCAN_RAW, RAW_ENCODING, SCAN_RAW_SCHEMA)
        writer.write(channel, T0, encode_scan_raw(make_scan(0, np.random.default_rng(0))))
    with pytest.raises(DatasetError, match="calibration"):
        open_dataset(tmp_path / "x.mcap")


def test_unknown_format_version_is_rejected(tmp_path: Path) -> None:
    with hand_written(tmp_path / "x", version="2") as writer:
        channel = writer.channel(TOPIC_SCAN_RAW, RAW_ENCODING, SCAN_RAW_SCHEMA)
        writer.write(channel, T0, encode_scan_raw(make_scan(0, np.random.default_rng(0))))
    with pytest.raises(DatasetError, match="format_version"):
        open_dataset(tmp_path / "x.mcap")


def test_unknown_payload_versions_are_rejected() -> None:
    with pytest.raises(PayloadError, match="version v=2"):
        decode_boxes(b'{"v":2,"stamp_ns":1,"camera":"pano","boxes":[],"scores":[]}')
    with pytest.raises(PayloadError, match="version v=None"):
        decode_odometry(b'{"stamp_ns":1,"x":0,"y":0,"yaw":0,"vx":0,"wz":0}')
    raw = encode_scan_raw(make_scan(0, np.random.default_rng(0)))
    with pytest.raises(PayloadError, match="version 9"):
        decode_scan_raw(b"\x09" + raw[1:], "laser")
    with pytest.raises(PayloadError, match="bytes"):
        decode_scan_raw(raw[:-3], "laser")
    with pytest.raises(PayloadError):
        decode_scan_raw(raw[:10], "laser")


def test_garbage_payloads_are_skipped_and_counted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(1)
    topic = boxes_topic("pano")
    garbage = [
        b"\x00\xffnot json",
        b'{"v":1,"stamp_ns":1,"camera":"pano","boxes":[[1,2,3]],"scores":[1]}',
        b'{"v":7,"stamp_ns":1,"camera":"pano","boxes":[],"scores":[]}',
        b"[1, 2, 3]",
    ]
    with hand_written(tmp_path / "x") as writer:
        raw = writer.channel(TOPIC_SCAN_RAW, RAW_ENCODING, SCAN_RAW_SCHEMA)
        boxes = writer.channel(topic, JSON_ENCODING, BOXES_SCHEMA)
        for i in range(6):
            stamp = T0 + i * PERIOD
            if i < len(garbage):
                writer.write(boxes, stamp - MS, garbage[i])
            else:
                writer.write(
                    boxes, stamp - MS, encode_boxes(make_boxes("pano", stamp - MS, rng, 1))
                )
            writer.write(raw, stamp, encode_scan_raw(make_scan(i, rng)))
    reader = read_frames(tmp_path / "x.mcap")
    with caplog.at_level(logging.WARNING):
        frames = list(reader)
    assert len(frames) == 6
    assert [len(f.boxes) for f in frames] == [0, 0, 0, 0, 1, 1]
    assert frames[4].boxes[0].truth is None  # no truth channel in this file
    assert reader.skipped == {topic: 4}
    assert topic in caplog.text


def test_causal_pairing_never_uses_a_later_box(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    with DatasetWriter(tmp_path / "seq", RIG, annotations=False) as writer:
        scan = make_scan(0, rng)
        writer.write_boxes(make_boxes("pano", scan.stamp_ns - 30 * MS, rng, 1))
        writer.write_scan(scan)
        writer.write_boxes(make_boxes("pano", scan.stamp_ns + 10 * MS, rng, 1))
    (causal,) = read_frames(writer.path, tolerance_s=0.05)
    (offline,) = read_frames(writer.path, tolerance_s=0.05, causal=False)
    (tight,) = read_frames(writer.path, tolerance_s=0.02)
    assert [b.stamp_ns - scan.stamp_ns for b in causal.boxes] == [-30 * MS]
    assert [b.stamp_ns - scan.stamp_ns for b in offline.boxes] == [10 * MS]
    assert tight.boxes == ()
    assert causal.odometry is None and causal.truth is None
    assert "/camera/pano/annotations" not in open_dataset(writer.path).topics


def lidar_scan(stamp_ns: int, beams: int = 4, ranges: list[float] | None = None) -> Scan:
    values = np.array(ranges or [1.0] * beams, dtype=np.float32)
    return Scan(stamp_ns, "laser", -1.0, 0.5, 0.1, 80.0, values)


def test_a_history_is_the_unbroken_run_of_the_same_lidar_before_a_scan() -> None:
    earlier = [lidar_scan(t) for t in (1, 2, 3, 4)]
    history = history_before(lidar_scan(5), earlier, 2)
    assert history is not None and history.stamps_ns.tolist() == [3, 4]
    assert history_before(lidar_scan(5), earlier, 0) is None
    assert history_before(lidar_scan(5), [], 3) is None
    # Another beam layout, or time going back (a replay starting over), ends the run.
    other = [lidar_scan(1), lidar_scan(2, beams=5), lidar_scan(3), lidar_scan(9), lidar_scan(4)]
    history = history_before(lidar_scan(5), other, 9)
    assert history is not None and history.stamps_ns.tolist() == [4]
    short = history_before(lidar_scan(5), other[:3], 9)
    assert short is not None and short.stamps_ns.tolist() == [3]


def test_a_history_keeps_ranges_to_the_millimetre_and_no_returns_as_none() -> None:
    scan = lidar_scan(1, ranges=[1.2344, float("nan"), 0.05, 70.0])  # 0.05 < range_min
    [back] = ScanHistory.of([scan]).scans(lidar_scan(2))
    assert back.stamp_ns == 1 and back.ranges[0] == pytest.approx(1.234, abs=1e-6)
    assert np.isnan(back.ranges[1:3]).all()
    assert back.ranges[3] == pytest.approx(65.535)  # the farthest a code holds
    with pytest.raises(ValueError, match="a history of 4 beams"):
        ScanHistory.of([scan]).scans(lidar_scan(2, beams=5))
    with pytest.raises(ValueError, match="increasing"):
        ScanHistory.of([lidar_scan(2), lidar_scan(2)])
    history = ScanHistory.of([lidar_scan(t) for t in (1, 2, 3)])
    assert history.newest(2).stamps_ns.tolist() == [2, 3] and history.newest(5) is history
    with pytest.raises(ValueError, match="at least 1"):
        history.newest(0)  # a slice [-0:] would be all of it
