"""One frame reader over every recording: rangeteach's MCAP, rosbag2 (MCAP, sqlite3) and
ROS 1 bags, written here by rangeteach's exporter and by rosbags' writers directly.

The round trip: simulator frames -> rangeteach MCAP -> ``export_bag`` -> ``read_recording``
gives the same frames as reading the MCAP itself (scans, boxes, stamps, odometry), and the
rig's cameras back within float precision from CameraInfo and ``/tf_static``.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from common.data.dataset import read_frames
from common.data.frame import CameraBoxes, Frame
from common.data.geometry import Transform
from common.data.mcaplog import DatasetError, McapLog
from common.data.recording import detect_format, open_recording, read_recording
from common.data.ros.calibration import camera_info, tf_message
from common.data.ros.export import BagStorage, as_ros1, export_bag
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    LASER_SCAN,
    ODOMETRY,
    TF_MESSAGE,
    RosTypes,
)
from common.data.ros.scans import detections_2d, laser_scan, odometry_msg
from common.data.ros.topics import CameraTopics, TopicMapping, parse_camera
from common.data.sensors import PinholeCamera, Rig
from common.sim.export import write_sequence
from common.sim.scenarios import Preset, drow_like, jrdb_like
from common.sim.simulation import SequenceSimulator, simulate_frames

SECONDS = 2.0


def simulated_mcap(tmp_path: Path, preset: Preset, seed: int = 3) -> Path:
    path = tmp_path / f"{preset.name}.mcap"
    records = list(SequenceSimulator(preset, seed, 0).run(SECONDS))
    write_sequence(path, preset, records, {"preset": preset.name})
    return path


@pytest.fixture(scope="module")
def drow(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulated_mcap(tmp_path_factory.mktemp("drow"), drow_like())


@pytest.fixture(scope="module")
def jrdb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulated_mcap(tmp_path_factory.mktemp("jrdb"), jrdb_like())


def assert_same_frames(got: list[Frame], want: list[Frame]) -> None:
    """Scans, boxes, stamps and odometry equal; truth is not in a ROS bag."""
    assert len(got) == len(want) > 0
    for g, w in zip(got, want, strict=True):
        assert g.scan.stamp_ns == w.scan.stamp_ns and g.scan.frame_id == w.scan.frame_id
        np.testing.assert_array_equal(g.scan.ranges, w.scan.ranges)  # NaN, inf, 0 as recorded
        # LaserScan's angles and limits are float32.
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            assert getattr(g.scan, name) == pytest.approx(getattr(w.scan, name), rel=1e-6)
        assert [(b.camera, b.stamp_ns) for b in g.boxes] == [
            (b.camera, b.stamp_ns) for b in w.boxes
        ]
        for gb, wb in zip(g.boxes, w.boxes, strict=True):
            assert gb.boxes.dtype == np.float32 and gb.boxes.shape == wb.boxes.shape
            np.testing.assert_array_equal(gb.boxes, wb.boxes)
            np.testing.assert_array_equal(gb.scores, wb.scores)
        assert (g.odometry is None) == (w.odometry is None)
        if g.odometry is not None and w.odometry is not None:
            assert g.odometry.stamp_ns == w.odometry.stamp_ns
            for name in ("x", "y", "yaw", "vx", "wz"):
                assert getattr(g.odometry, name) == pytest.approx(
                    getattr(w.odometry, name), abs=1e-12
                )
        assert g.truth is None


def assert_same_rig(got: Rig, want: Rig) -> None:
    for name, value in want.lidar.model_dump().items():
        other = got.lidar.model_dump()[name]
        assert other == (pytest.approx(value, rel=1e-6) if isinstance(value, float) else value)
    assert [c.name for c in got.cameras] == [c.name for c in want.cameras]
    for g, w in zip(got.cameras, want.cameras, strict=True):
        gd, wd = g.model_dump(), w.model_dump()
        assert set(gd) == set(wd) and gd["model"] == wd["model"]
        for name in wd:
            if name == "model" or name == "name":
                assert gd[name] == wd[name]
            else:
                np.testing.assert_allclose(
                    np.array(gd[name]), np.array(wd[name]), rtol=1e-6, atol=1e-12
                )


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
@pytest.mark.parametrize("causal", [True, False])
def test_simulated_frames_come_back_through_every_bag_format(
    tmp_path: Path, drow: Path, storage: BagStorage, causal: bool
) -> None:
    out = tmp_path / ("bag.bag" if storage == "ros1" else "bag")
    summary = export_bag([drow], out, storage)
    assert summary.written["/scan"] == summary.written["/odom"] > 0
    assert (
        summary.written["/camera/front/camera_info"] == summary.written["/camera/front/detections"]
    )
    assert summary.written["/tf_static"] == 1 and not summary.skipped

    want = list(read_frames(drow, causal=causal))
    reader = read_recording(out, causal=causal)
    assert reader.info.format == ("ros1" if storage == "ros1" else "rosbag2")
    assert reader.info.info["storage"] == storage and not reader.info.uncalibrated
    got = list(reader)
    assert not reader.skipped
    assert_same_frames(got, want)
    assert sum(len(f.boxes) for f in got) > 0
    # CameraInfo + /tf_static + base_footprint give the rig back.
    assert_same_rig(reader.info.rig, drow_like().rig)


def test_a_rosbag2_mcap_is_laid_out_as_ros2_bag_record_writes_it(
    tmp_path: Path, drow: Path
) -> None:
    export_bag([drow], tmp_path / "run")
    metadata = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())
    info = metadata["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == ["run_0.mcap"] and info["storage_identifier"] == "mcap"
    assert info["version"] == 9
    qos = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in info["topics_with_message_count"]
    }
    # /tf_static latched, as tf2's static broadcaster offers it: late subscribers get the rig.
    assert [(q["durability"], q["depth"]) for q in qos["/tf_static"]] == [("transient_local", 1)]
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "calibration.yaml",
        "metadata.yaml",
        "run_0.mcap",
    ]
    with McapLog(tmp_path / "run" / "run_0.mcap") as log:
        channels = {c.topic: c for c in log.channels()}
    assert set(channels) == {
        "/tf_static",
        "/scan",
        "/odom",
        "/camera/front/detections",
        "/camera/front/camera_info",
    }
    for channel in channels.values():
        assert channel.message_encoding == "cdr"
        assert channel.schema is not None and channel.schema.encoding == "ros2msg"
    scan, detections = channels["/scan"].schema, channels["/camera/front/detections"].schema
    assert scan is not None and scan.name == LASER_SCAN
    assert detections is not None and detections.name == DETECTION_2D_ARRAY
    assert b"vision_msgs/ObjectHypothesisWithPose" in detections.data  # the whole definition
    # The simulator's own frames, frame for frame.
    assert_same_frames(
        list(read_recording(tmp_path / "run")), simulate_frames(drow_like(), 3, SECONDS)
    )


def test_a_bag_without_metadata_yaml_or_as_a_bare_file_reads_the_same(
    tmp_path: Path, drow: Path
) -> None:
    export_bag([drow], tmp_path / "run")
    want = list(read_recording(tmp_path / "run"))
    (tmp_path / "run" / "metadata.yaml").unlink()
    (tmp_path / "run" / "calibration.yaml").unlink()
    assert detect_format(tmp_path / "run") == ("rosbag2", tmp_path / "run" / "run_0.mcap")
    bare = tmp_path / "elsewhere.mcap"
    shutil.copy(tmp_path / "run" / "run_0.mcap", bare)
    for path in (tmp_path / "run", bare):
        assert_same_frames(list(read_recording(path)), want)


def test_the_panorama_needs_the_calibration_yaml_and_without_it_frames_have_no_boxes(
    tmp_path: Path, jrdb: Path, caplog: pytest.LogCaptureFixture
) -> None:
    summary = export_bag([jrdb], tmp_path / "jrdb")
    assert "/camera/pano/camera_info" not in summary.written  # no CameraInfo describes it
    want = list(read_frames(jrdb))

    with caplog.at_level(logging.WARNING):
        reader = read_recording(tmp_path / "jrdb")
        bare = list(reader)
    assert list(reader.info.uncalibrated) == ["pano"] and reader.info.rig.cameras == ()
    lines = [r.getMessage() for r in caplog.records if "camera pano left out" in r.getMessage()]
    assert len(lines) == 1 and "/camera/pano/camera_info" in lines[0]
    assert len(bare) == len(want) and all(f.boxes == () for f in bare)

    mapping = TopicMapping(calibration=summary.calibration)
    reader = read_recording(tmp_path / "jrdb", mapping)
    assert reader.info.rig == jrdb_like().rig.model_copy(update={"lidar": reader.info.rig.lidar})
    assert_same_frames(list(reader), want)


def test_garbage_and_unusable_messages_are_counted_and_skipped(tmp_path: Path, drow: Path) -> None:
    """A bag written with rosbags directly: garbage CDR on every topic, a scan of another
    geometry, a box without area; the good messages still make frames."""
    types = RosTypes("jazzy")
    rig = drow_like().rig
    camera = rig.cameras[0]
    assert isinstance(camera, PinholeCamera)
    frames = list(read_frames(drow))[:20]
    writer = Ros2Writer(tmp_path / "bad", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = {
        topic: writer.add_connection(topic, msgtype, typestore=types.store)
        for topic, msgtype in (
            ("/scan", LASER_SCAN),
            ("/cam/dets", DETECTION_2D_ARRAY),
            ("/cam/info", CAMERA_INFO),
            ("/tf_static", TF_MESSAGE),
            ("/odom", ODOMETRY),
        )
    }
    t0 = frames[0].scan.stamp_ns
    lidar = rig.lidar
    edges = [("laser", "cam_optical", camera.transform.inverse())]
    writer.write(
        connection["/tf_static"], t0, types.encode(tf_message(types, t0, edges), TF_MESSAGE)
    )
    writer.write(connection["/tf_static"], t0, b"\x00\x01\x00\x00garbage")
    written: set[int] = set()
    for i, frame in enumerate(frames):
        t = frame.scan.stamp_ns
        writer.write(
            connection["/scan"], t, types.encode(laser_scan(types, frame.scan), LASER_SCAN)
        )
        assert frame.odometry is not None and frame.odometry.stamp_ns == t
        odometry = odometry_msg(types, frame.odometry)
        writer.write(connection["/odom"], t, types.encode(odometry, ODOMETRY))
        for boxes in (b for b in frame.boxes if b.stamp_ns not in written):
            written.add(boxes.stamp_ns)
            info = camera_info(types, camera, boxes.stamp_ns, "cam_optical")
            writer.write(connection["/cam/info"], boxes.stamp_ns, types.encode(info, CAMERA_INFO))
            dets = detections_2d(types, boxes, "cam_optical")
            writer.write(
                connection["/cam/dets"], boxes.stamp_ns, types.encode(dets, DETECTION_2D_ARRAY)
            )
        if i % 5 == 1:
            writer.write(connection["/scan"], t + 1, b"\x00\x01\x00\x00" + bytes(7))
            writer.write(connection["/cam/dets"], t + 1, b"not cdr at all")
        if i == 3:
            short = replace(frame.scan, stamp_ns=t + 2, ranges=frame.scan.ranges[:10])
            writer.write(
                connection["/scan"], t + 2, types.encode(laser_scan(types, short), LASER_SCAN)
            )
    writer.close()

    mapping = TopicMapping(
        cameras=(parse_camera("front=/cam/dets:/cam/info"),), mounting_height=lidar.mounting_height
    )
    reader = read_recording(tmp_path / "bad", mapping)
    got = list(reader)
    assert reader.skipped == {"/scan": 4 + 1, "/cam/dets": 4}
    assert_same_frames(got, frames)
    assert_same_rig(reader.info.rig, rig)


def test_a_recording_of_another_kind_is_refused_naming_the_file(tmp_path: Path, drow: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match=r"notes\.txt"):
        open_recording(tmp_path / "notes.txt")
    export_bag([drow], tmp_path / "old.bag", "ros1")
    shutil.copy(tmp_path / "old.bag", tmp_path / "old.dat")
    with pytest.raises(DatasetError, match=r"old\.dat is a ROS 1 bag: name it \*\.bag"):
        open_recording(tmp_path / "old.dat")
    with pytest.raises(DatasetError, match=r"no LaserScan topic /laser"):
        open_recording(tmp_path / "old.bag", TopicMapping(scan_topic="/laser"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty is a folder without metadata\.yaml"):
        open_recording(tmp_path / "empty")


def test_camera_flags_parse_and_bad_ones_say_what_is_wrong() -> None:
    assert parse_camera("front=/a/dets") == CameraTopics(name="front", detections="/a/dets")
    assert parse_camera("front=/a/dets:/a/info").info_topic() == "/a/info"
    assert parse_camera("front=/a/dets").info_topic() == "/a/camera_info"
    # Relative names, as a ROS 2 node's settings give them, are the bag's absolute ones.
    assert parse_camera("front=a/dets:a/info").info_topic() == "/a/info"
    assert TopicMapping(scan_topic="scan").scan_topic == "/scan"
    with pytest.raises(ValueError, match="NAME=DETECTIONS_TOPIC"):
        parse_camera("/a/dets")
    twice = (parse_camera("front=/a/dets"), parse_camera("front=/b/dets"))
    with pytest.raises(ValueError, match="camera names must be unique"):
        TopicMapping(cameras=twice)


def test_boxes_recorded_after_their_scan_are_still_paired(tmp_path: Path, drow: Path) -> None:
    """An image detector's boxes reach the recorder 300 ms after the image: within
    ``max_latency_s`` they pair as if on time; with no latency allowed they come too late."""
    types = RosTypes("jazzy")
    rig = drow_like().rig
    camera = rig.cameras[0]
    assert isinstance(camera, PinholeCamera)
    frames = list(read_frames(drow))
    delay_ns = 300_000_000
    writer = Ros2Writer(tmp_path / "late", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    scans = writer.add_connection("/scan", LASER_SCAN, typestore=types.store)
    dets = writer.add_connection("/cam/dets", DETECTION_2D_ARRAY, typestore=types.store)
    odom = writer.add_connection("/odom", ODOMETRY, typestore=types.store)
    info = writer.add_connection("/cam/camera_info", CAMERA_INFO, typestore=types.store)
    tf = writer.add_connection("/tf_static", TF_MESSAGE, typestore=types.store)
    t0 = frames[0].scan.stamp_ns
    edges = [("laser", "cam", camera.transform.inverse())]
    writer.write(tf, t0, types.encode(tf_message(types, t0, edges), TF_MESSAGE))
    pending: dict[int, bytes] = {}
    for frame in frames:
        t = frame.scan.stamp_ns
        for stamp in [s for s in sorted(pending) if s + delay_ns <= t]:
            writer.write(dets, stamp + delay_ns, pending.pop(stamp))
        writer.write(scans, t, types.encode(laser_scan(types, frame.scan), LASER_SCAN))
        assert frame.odometry is not None
        writer.write(odom, t, types.encode(odometry_msg(types, frame.odometry), ODOMETRY))
        for boxes in frame.boxes:
            if boxes.stamp_ns not in pending:
                message = detections_2d(types, boxes, "cam")
                pending[boxes.stamp_ns] = types.encode(message, DETECTION_2D_ARRAY)
                cam_info = camera_info(types, camera, boxes.stamp_ns, "cam")
                writer.write(info, boxes.stamp_ns, types.encode(cam_info, CAMERA_INFO))
    for stamp, data in sorted(pending.items()):
        writer.write(dets, stamp + delay_ns, data)
    writer.close()

    mapping = TopicMapping(cameras=(parse_camera("front=/cam/dets"),))
    assert_same_frames(list(read_recording(tmp_path / "late", mapping)), frames)
    impatient = mapping.model_copy(update={"max_latency_s": 0.0})
    late = list(read_recording(tmp_path / "late", impatient))
    assert sum(len(f.boxes) for f in late) < sum(len(f.boxes) for f in frames)


# vision_msgs as ROS 1 Noetic's older releases define it: the class id (an int64) and score
# directly in the hypothesis, the box centre a geometry_msgs/Pose2D.
OLD_VISION_MSGS = (
    (
        "vision_msgs/msg/ObjectHypothesisWithPose",
        "int64 id\nfloat64 score\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "vision_msgs/msg/BoundingBox2D",
        "geometry_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    ),
    (
        "vision_msgs/msg/Detection2D",
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nsensor_msgs/Image source_img\n",
    ),
    (
        "vision_msgs/msg/Detection2DArray",
        "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    ),
)


def old_detections(store: Any, boxes: CameraBoxes, frame_id: str) -> Any:
    """CameraBoxes as an old-layout ROS 1 Detection2DArray; COCO's person is class 0."""
    cls = store.types
    header = cls["std_msgs/msg/Header"](
        seq=0,
        stamp=cls["builtin_interfaces/msg/Time"](
            sec=boxes.stamp_ns // 10**9, nanosec=boxes.stamp_ns % 10**9
        ),
        frame_id=frame_id,
    )
    image = cls["sensor_msgs/msg/Image"](
        header=header,
        height=0,
        width=0,
        encoding="",
        is_bigendian=0,
        step=0,
        data=np.zeros(0, np.uint8),
    )
    detections = []
    for (x1, y1, x2, y2), score in zip(boxes.boxes.tolist(), boxes.scores.tolist(), strict=True):
        pose = cls["geometry_msgs/msg/PoseWithCovariance"](
            pose=cls["geometry_msgs/msg/Pose"](
                position=cls["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=cls["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
            covariance=np.zeros(36),
        )
        detections.append(
            cls["vision_msgs/msg/Detection2D"](
                header=header,
                results=[
                    cls["vision_msgs/msg/ObjectHypothesisWithPose"](id=0, score=score, pose=pose)
                ],
                bbox=cls["vision_msgs/msg/BoundingBox2D"](
                    center=cls["geometry_msgs/msg/Pose2D"](
                        x=(x1 + x2) / 2, y=(y1 + y2) / 2, theta=0.0
                    ),
                    size_x=x2 - x1,
                    size_y=y2 - y1,
                ),
                source_img=image,
            )
        )
    return cls["vision_msgs/msg/Detection2DArray"](header=header, detections=detections)


def test_a_ros1_bag_with_the_older_vision_msgs_reads_the_same(tmp_path: Path, drow: Path) -> None:
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in (
        ("tf2_msgs/msg/TFMessage", "geometry_msgs/TransformStamped[] transforms\n"),
        *OLD_VISION_MSGS,
    ):
        store.register(get_types_from_msg(text, name))
    types = RosTypes("jazzy")
    rig = drow_like().rig
    camera = rig.cameras[0]
    assert isinstance(camera, PinholeCamera)
    frames = list(read_frames(drow))
    writer = Ros1Writer(tmp_path / "old.bag")
    writer.open()
    topics = {
        "/scan": LASER_SCAN,
        "/odom": ODOMETRY,
        "/tf_static": TF_MESSAGE,
        "/front/detections": DETECTION_2D_ARRAY,
        "/front/camera_info": CAMERA_INFO,
    }
    connection = {t: writer.add_connection(t, m, typestore=store) for t, m in topics.items()}

    def write(topic: str, stamp: int, message: Any) -> None:
        writer.write(connection[topic], stamp, bytes(store.serialize_ros1(message, topics[topic])))

    t0 = frames[0].scan.stamp_ns
    ground = Transform(np.eye(3), np.array([0.0, 0.0, rig.lidar.mounting_height]))
    edges = [
        ("base_footprint", "laser", ground),
        ("laser", "front_optical", camera.transform.inverse()),
    ]
    write("/tf_static", t0, as_ros1(tf_message(types, t0, edges), store))
    written: set[int] = set()
    for frame in frames:
        t = frame.scan.stamp_ns
        write("/scan", t, as_ros1(laser_scan(types, frame.scan), store))
        assert frame.odometry is not None
        write("/odom", t, as_ros1(odometry_msg(types, frame.odometry), store))
        for boxes in (b for b in frame.boxes if b.stamp_ns not in written):
            written.add(boxes.stamp_ns)
            write(
                "/front/camera_info",
                boxes.stamp_ns,
                as_ros1(camera_info(types, camera, boxes.stamp_ns, "front_optical"), store),
            )
            write(
                "/front/detections", boxes.stamp_ns, old_detections(store, boxes, "front_optical")
            )
    writer.close()

    reader = read_recording(tmp_path / "old.bag")  # the camera found by its namespace
    got = list(reader)
    assert reader.info.format == "ros1" and not reader.skipped
    assert_same_frames(got, frames)
    assert sum(len(f.boxes) for f in got) > 0
    assert_same_rig(reader.info.rig, rig)
