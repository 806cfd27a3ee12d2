"""ROS 2 messages without ROS: CDR round trips, conversions, cameras from CameraInfo and TF."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from common.data.frame import CameraBoxes, Odometry, Scan
from common.data.geometry import Transform
from common.data.ros.calibration import (
    CalibrationError,
    TfTree,
    camera_info,
    camera_model,
    intrinsics_from_camera_info,
    load_calibration,
    tf_message,
)
from common.data.ros.detections import detection_3d_array, marker_array, pose_array
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    DETECTION_3D_ARRAY,
    LASER_SCAN,
    MARKER_ARRAY,
    ODOMETRY,
    PEOPLE,
    POSE_ARRAY,
    TF_MESSAGE,
    RosMessageError,
    RosTypes,
    stamp_ns,
)
from common.data.ros.scans import (
    boxes_from_detections,
    detections_2d,
    laser_scan,
    odometry_from_msg,
    odometry_msg,
    scan_from_laser_scan,
)
from common.data.ros.tracks import people, track_markers
from common.data.sensors import FisheyeCamera, PinholeCamera, mount_camera
from common.sim.scenarios import budget_robot, drow_like

TYPES = RosTypes("jazzy")
STAMP = 1_704_067_200_123_456_789


def round_trip(message: Any, msgtype: str) -> Any:
    return TYPES.decode(TYPES.encode(message, msgtype), msgtype)


def test_a_scan_survives_laser_scan_cdr_with_no_returns_as_reported() -> None:
    ranges = np.array([1.0, np.nan, np.inf, 0.0, 3.5], dtype=np.float32)
    scan = Scan(STAMP, "laser", -1.0, 0.01, 0.05, 20.0, ranges)
    back = scan_from_laser_scan(round_trip(laser_scan(TYPES, scan, 0.1), LASER_SCAN))
    assert (back.stamp_ns, back.frame_id) == (STAMP, "laser")
    assert back.angle_min == pytest.approx(-1.0) and back.angle_increment == pytest.approx(0.01)
    np.testing.assert_array_equal(back.ranges, ranges)  # NaN, inf and 0 kept


def test_a_clockwise_scan_becomes_ascending_beams_at_the_same_bearings() -> None:
    scan = Scan(STAMP, "laser", 1.0, 0.5, 0.05, 20.0, np.array([1, 2, 3], dtype=np.float32))
    message = laser_scan(TYPES, scan)
    message.angle_min, message.angle_increment = 2.0, -0.5  # beams at 2.0, 1.5, 1.0
    back = scan_from_laser_scan(message)
    assert back.angle_min == pytest.approx(1.0) and back.angle_increment == pytest.approx(0.5)
    np.testing.assert_array_equal(back.ranges, [3, 2, 1])


@pytest.mark.parametrize(
    ("field", "value"), [("ranges", np.zeros(0, np.float32)), ("angle_increment", 0.0)]
)
def test_an_unusable_laser_scan_is_refused(field: str, value: object) -> None:
    scan = Scan(STAMP, "laser", 0.0, 0.1, 0.05, 20.0, np.ones(4, np.float32))
    message = laser_scan(TYPES, scan)
    setattr(message, field, value)
    with pytest.raises(RosMessageError):
        scan_from_laser_scan(message)


def test_garbage_bytes_are_a_ros_message_error() -> None:
    for payload in (b"", b"\x00\x01\x00\x00\xff", b"{json: 1}"):
        with pytest.raises(RosMessageError):
            TYPES.decode(payload, LASER_SCAN)


def test_boxes_survive_detection2d_array_and_only_person_classes_count() -> None:
    boxes = CameraBoxes(
        STAMP,
        "front",
        np.array([[10, 20, 50, 120], [300, 40, 340, 200]], np.float32),
        np.array([0.9, 0.4], np.float32),
    )
    message = round_trip(detections_2d(TYPES, boxes, "front_optical"), DETECTION_2D_ARRAY)
    back = boxes_from_detections(message, "front")
    np.testing.assert_allclose(back.boxes, boxes.boxes)
    np.testing.assert_allclose(back.scores, boxes.scores)
    assert back.stamp_ns == STAMP
    message.detections[1].results[0].hypothesis.class_id = "chair"
    message.detections[0].results[0].hypothesis.class_id = "0"  # COCO's person index
    assert len(boxes_from_detections(message, "front").boxes) == 1
    assert len(boxes_from_detections(message, "front", classes=("person",)).boxes) == 0


def test_a_rotated_box_becomes_its_axis_aligned_extent() -> None:
    boxes = CameraBoxes(STAMP, "c", np.array([[0, 0, 40, 20]], np.float32), np.ones(1, np.float32))
    message = detections_2d(TYPES, boxes, "c")
    message.detections[0].bbox.center.theta = np.pi / 2
    np.testing.assert_allclose(boxes_from_detections(message, "c").boxes, [[10, -10, 30, 30]])


def test_odometry_survives_nav_msgs_odometry() -> None:
    odometry = Odometry(STAMP, 1.5, -2.0, 2.5, 0.4, -0.2)
    back = odometry_from_msg(round_trip(odometry_msg(TYPES, odometry), ODOMETRY))
    assert back == pytest.approx(odometry)


@pytest.mark.parametrize(
    "camera",
    [
        budget_robot().rig.cameras[0],  # plumb_bob
        drow_like()
        .rig.cameras[0]
        .model_copy(update={"dist": (-0.1, 0.02, 0, 0, 0.001, 0.01, 0, 0)}),
        FisheyeCamera(
            name="front",
            width=800,
            height=600,
            fx=300,
            fy=300,
            cx=400,
            cy=300,
            dist=(0.05, -0.01, 0.002, 0.0),
            T_camera_lidar=mount_camera(0.1, 0.0, 0.5, optical=True),
        ),
    ],
    ids=["plumb_bob", "rational_polynomial", "equidistant"],
)
def test_a_camera_survives_camera_info_and_projects_the_same(
    camera: PinholeCamera | FisheyeCamera,
) -> None:
    intrinsics = intrinsics_from_camera_info(
        round_trip(camera_info(TYPES, camera, STAMP, "front_optical"), CAMERA_INFO)
    )
    back = camera_model("front", intrinsics, camera.transform)
    assert type(back) is type(camera)
    points = np.array([[3.0, 0.5, 0.0], [2.0, -1.0, 0.3], [-2.0, 0.0, 0.0], [6.0, 1.0, 0.0]])
    uv, seen = camera.project(points)
    uv_back, seen_back = back.project(points)
    np.testing.assert_array_equal(seen, seen_back)
    np.testing.assert_allclose(uv[seen], uv_back[seen], atol=1e-6)


def test_an_uncalibrated_or_unknown_camera_info_is_refused() -> None:
    camera = budget_robot().rig.cameras[0]
    assert isinstance(camera, PinholeCamera)
    message = camera_info(TYPES, camera, STAMP, "front_optical")
    message.k = np.zeros(9)
    with pytest.raises(CalibrationError, match="uncalibrated"):
        intrinsics_from_camera_info(message)
    message = camera_info(TYPES, camera, STAMP, "front_optical")
    message.distortion_model = "kannala_brandt_v2"
    with pytest.raises(CalibrationError, match="distortion model"):
        intrinsics_from_camera_info(message)


def test_tf_static_chains_to_the_extrinsics_the_camera_was_mounted_with() -> None:
    T_camera_lidar = mount_camera(0.05, 0.1, 0.45, roll=0.02, pitch=-0.07, yaw=0.3, optical=True)
    T_laser_optical = Transform.from_matrix(np.array(T_camera_lidar)).inverse()
    T_base_laser = Transform.from_xyz_rpy(0.2, 0.0, 0.3, yaw=np.pi)
    message = tf_message(
        TYPES,
        STAMP,
        [
            ("base_link", "laser", T_base_laser),
            ("base_link", "cam_link", Transform.identity()),
            ("cam_link", "front_optical", T_base_laser.compose(T_laser_optical)),
        ],
    )
    tree = TfTree()
    assert tree.add_message(round_trip(message, TF_MESSAGE)) == 3
    assert tree.add_message(message) == 0  # the same static transforms again change nothing
    found = tree.lookup("front_optical", "laser")
    np.testing.assert_allclose(found.matrix(), np.array(T_camera_lidar), atol=1e-9)
    with pytest.raises(CalibrationError, match="no chain"):
        tree.lookup("front_optical", "map")


def test_the_calibration_yaml_takes_whole_cameras_or_extrinsics_and_refuses_bad_ones(
    tmp_path: Path,
) -> None:
    camera = budget_robot().rig.cameras[0]
    good = tmp_path / "good.yaml"
    good.write_text(
        yaml.safe_dump(
            {
                "cameras": [camera.model_dump(mode="json")],
                "extrinsics": {
                    "side": [list(r) for r in mount_camera(0, 0, 1, yaw=1.5, optical=True)]
                },
            }
        )
    )
    calibration = load_calibration(good)
    assert calibration.camera("front") == camera and calibration.extrinsic("side") is not None
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        yaml.safe_dump(
            {"extrinsics": {"side": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}
        )
    )
    with pytest.raises(CalibrationError, match="side"):
        load_calibration(bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text("camras: []\n")
    with pytest.raises(CalibrationError, match=r"typo\.yaml"):
        load_calibration(typo)


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_people_messages_round_trip_in_the_scans_frame_and_stamp(distro: str) -> None:
    types = RosTypes(distro)  # type: ignore[arg-type]
    xy = np.array([[1.0, 2.0], [3.0, -1.0]])
    scores = np.array([0.9, 0.6])
    poses = types.decode(
        types.encode(pose_array(types, STAMP, "laser", xy), POSE_ARRAY), POSE_ARRAY
    )
    assert stamp_ns(poses.header.stamp) == STAMP and poses.header.frame_id == "laser"
    assert [(p.position.x, p.position.y) for p in poses.poses] == [(1.0, 2.0), (3.0, -1.0)]
    markers = marker_array(types, STAMP, "laser", xy, scores)
    markers = types.decode(types.encode(markers, MARKER_ARRAY), MARKER_ARRAY)
    assert [m.action for m in markers.markers] == [3, 0, 0]  # DELETEALL, then one per person
    scored = detection_3d_array(types, STAMP, "laser", xy, scores, model_version=12)
    scored = types.decode(types.encode(scored, DETECTION_3D_ARRAY), DETECTION_3D_ARRAY)
    assert [d.id for d in scored.detections] == ["v12", "v12"]
    assert [d.results[0].hypothesis.score for d in scored.detections] == pytest.approx(scores)


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_tracks_as_people_and_markers_decode_in_the_scans_frame_and_stamp(distro: str) -> None:
    types = RosTypes(distro)  # type: ignore[arg-type]
    ids, xy = np.array([4, 11]), np.array([[1.0, 2.0], [3.0, -1.0]])
    velocity, scores = np.array([[0.5, 0.0], [0.0, -1.0]]), np.array([0.9, 0.6])
    states, static = ["confirmed", "lost"], np.array([False, True])
    message = people(types, STAMP, "laser", ids, xy, velocity, scores, states, static)
    back = types.decode(types.encode(message, PEOPLE), PEOPLE)
    assert stamp_ns(back.header.stamp) == STAMP and back.header.frame_id == "laser"
    assert [p.name for p in back.people] == ["4", "11"]
    assert [(p.position.x, p.position.y) for p in back.people] == [(1.0, 2.0), (3.0, -1.0)]
    assert [(p.velocity.x, p.velocity.y) for p in back.people] == [(0.5, 0.0), (0.0, -1.0)]
    assert [p.reliability for p in back.people] == pytest.approx(scores)
    assert [dict(zip(p.tagnames, p.tags, strict=True)) for p in back.people] == [
        {"state": "confirmed", "static": "false"},
        {"state": "lost", "static": "true"},
    ]
    markers = track_markers(types, STAMP, "laser", ids, xy, velocity, states, static)
    markers = types.decode(types.encode(markers, MARKER_ARRAY), MARKER_ARRAY)
    assert markers.markers[0].action == 3  # DELETEALL: tracks that ended disappear
    assert [m.id for m in markers.markers[1:]] == [12, 13, 14, 33, 34, 35]  # 3 per track id
    assert all(m.header.frame_id == "laser" for m in markers.markers)
    assert all(stamp_ns(m.header.stamp) == STAMP for m in markers.markers)
    arrow = markers.markers[2]
    assert arrow.type == 0  # ARROW from the person to where it is in one second
    assert [(p.x, p.y) for p in arrow.points] == [(1.0, 2.0), (1.5, 2.0)]
    assert markers.markers[3].text == "4"
    with pytest.raises(RosMessageError):
        types.decode(b"\x00\x01\x00\x00garbage", PEOPLE)


def test_type_hashes_are_ros_jazzys_and_humble_has_none() -> None:
    # The LaserScan hash a Jazzy publisher's key carries (../shared/notes/ros2.md).
    expected = "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828"
    assert TYPES.type_hash(LASER_SCAN) == expected
    assert RosTypes("humble").type_hash(LASER_SCAN) == "TypeHashNotSupported"
