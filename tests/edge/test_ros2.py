"""The edge on a ROS 2 robot over rmw_zenoh: the simulated ROS 2 robot (``common.sim_ros2``)
on one real Zenoh session, the edge on another, the stub trainer listening.

The robot publishes LaserScan, Detection2DArray, latched CameraInfo and /tf_static before
the edge starts (a late joiner must still get the latched ones); the edge detects, uplinks
calibrated keyframes and publishes PoseArray / MarkerArray / Detection3DArray back.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from common.data.frame import CameraBoxes, Scan
from common.data.ros.calibration import load_calibration
from common.data.ros.messages import (
    CAMERA_INFO,
    DETECTION_2D_ARRAY,
    DETECTION_3D_ARRAY,
    HUMBLE_TYPE_HASH,
    LASER_SCAN,
    MARKER_ARRAY,
    ODOMETRY,
    PEOPLE,
    POSE_ARRAY,
    TF_MESSAGE,
    RosDistro,
    RosTypes,
    dds_type_name,
    stamp_ns,
)
from common.data.ros.scans import detections_2d, laser_scan
from common.data.sensors import PinholeCamera, matrix_rows, mount_camera
from common.sim.scenarios import budget_robot, jrdb_like
from common.sim_ros2.robot import SimRos2Robot
from common.wire import bus, keys
from common.wire.rmw_zenoh import parse_attachment
from edge.agent import EdgeAgent, EdgeStats
from edge.config import EdgeConfig, Ros2Config, Ros2Outputs, SourceConfig
from edge.main import open_source, resolve_config, ros_node
from edge.sources.base import SourceError
from edge.sources.ros2 import CAMERA_SILENT_S, boxes_may_come
from tests.edge.ros2_robot import robot_session, ros2_cameras
from tests.edge.stub_trainer import Keys, StubTrainer, edge_config
from tests.edge.tiny_models import tiny_model
from tests.hermetic import ZenohLink, wait_until

PRESET = budget_robot()


@dataclass
class Heard:
    """What a ROS 2 subscriber on the robot's side got from one topic."""

    keys: list[str] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)
    attachments: list[bytes] = field(default_factory=list)

    def put(self, sample: zenoh.Sample) -> None:
        self.keys.append(str(sample.key_expr))
        self.payloads.append(sample.payload.to_bytes())
        attachment = sample.attachment
        self.attachments.append(b"" if attachment is None else attachment.to_bytes())


def ros2_edge_config(tmp_path: Path, link: ZenohLink, signing: Keys, **ros2: object) -> EdgeConfig:
    initial = tiny_model(0, None).write(tmp_path / "initial")
    settings = Ros2Config(
        cameras=ros2_cameras(PRESET),
        outputs=Ros2Outputs(min_score=0.0),
        startup_timeout_s=10.0,
    )
    return edge_config(
        tmp_path,
        link,
        signing,
        initial_model=initial,
        keyframe_hz=4.0,
        source=SourceConfig(kind="ros2"),
        ros2=settings.model_copy(update=ros2),
    )


@contextmanager
def running_edge(config: EdgeConfig, session: zenoh.Session) -> Iterator[EdgeAgent]:
    """The edge as ``edge.main.run`` assembles it, on ``session``."""
    with (
        ros_node(config, session) as node,
        open_source(config.source, node, config.ros2) as source,
        EdgeAgent(config, session, source, node) as agent,
    ):
        yield agent


def subscribe(
    session: zenoh.Session, topic: str, msgtype: str, into: Heard
) -> zenoh.Subscriber[None]:
    key = keys.ros2_topic(0, topic, dds_type_name(msgtype), "*")
    return session.declare_subscriber(key, into.put)


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_the_edge_detects_a_ros2_robot_uplinks_calibrated_keyframes_and_publishes_people(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys, distro: RosDistro
) -> None:
    config = ros2_edge_config(tmp_path, zenoh_link, signing_keys, distro=distro)
    poses, markers, scored, people, track_markers = Heard(), Heard(), Heard(), Heard(), Heard()
    with ExitStack() as stack:
        robot_side = stack.enter_context(robot_session(zenoh_link.listener))
        trainer = StubTrainer(robot_side, signing_keys.trainer)
        stack.callback(trainer.close)
        for topic, msgtype, heard in (
            ("/people/poses", POSE_ARRAY, poses),
            ("/people/markers", MARKER_ARRAY, markers),
            ("/people/detections", DETECTION_3D_ARRAY, scored),
            ("/people", PEOPLE, people),
            ("/people/track_markers", MARKER_ARRAY, track_markers),
        ):
            stack.enter_context(subscribe(robot_side, topic, msgtype, heard))
        robot = SimRos2Robot(robot_side, PRESET, distro=distro)
        stack.callback(robot.close)
        robot.start(seed=1, seconds=30.0)
        session = stack.enter_context(bus.open_session(config.zenoh))
        agent = stack.enter_context(running_edge(config, session))
        assert wait_until(
            lambda: (
                len(trainer.keyframes) >= 3
                and len(poses.payloads) >= 5
                and len(people.payloads) >= 5
            ),
            30,
        )
        tokens = [
            str(r.ok.key_expr)
            for r in robot_side.liveliness().get(keys.ros2_liveliness_all(0))
            if r.ok
        ]
        stats = agent.stats()
        detections = {d.stamp_ns: d for d in trainer.detections}

    # Keyframes carry the robot's calibration, learnt from CameraInfo and /tf_static.
    true_camera = PRESET.rig.cameras[0]
    assert isinstance(true_camera, PinholeCamera)
    for keyframe in trainer.keyframes:
        (camera,) = keyframe.rig.cameras
        assert isinstance(camera, PinholeCamera)
        assert (camera.name, camera.width, camera.height) == ("front", 640, 480)
        assert np.allclose(camera.T_camera_lidar, true_camera.T_camera_lidar, atol=1e-9)
        assert camera.dist == pytest.approx(true_camera.dist)
        assert keyframe.rig.lidar.mounting_height == pytest.approx(PRESET.rig.lidar.mounting_height)
        assert keyframe.rig.lidar.rate_hz == pytest.approx(PRESET.rig.lidar.rate_hz)
    assert any(kf.frame.boxes for kf in trainer.keyframes)
    published = set(robot.recent_stamps)
    assert {kf.frame.scan.stamp_ns for kf in trainer.keyframes} <= published
    assert stats.drops.get("keyframe_uncalibrated", 0) == 0

    # People on ROS 2: in the scan's frame and stamp, as many as the edge's own message has.
    types = RosTypes(distro)
    expected_hash = HUMBLE_TYPE_HASH if distro == "humble" else types.type_hash(POSE_ARRAY)
    assert {keys.ros2_type_hash_of(k) for k in poses.keys} == {expected_hash}
    for payload in poses.payloads:
        message = types.decode(payload, POSE_ARRAY)
        stamp = stamp_ns(message.header.stamp)
        assert message.header.frame_id == "laser" and stamp in published
        if stamp in detections:
            assert len(message.poses) == len(detections[stamp].scores)
            xy = [(p.position.x, p.position.y) for p in message.poses]
            assert np.allclose(xy, detections[stamp].xy, atol=1e-5)
    sequence = [parse_attachment(a)[0] for a in poses.attachments]
    assert sequence == list(range(1, len(sequence) + 1))
    first_markers = types.decode(markers.payloads[0], MARKER_ARRAY)
    assert first_markers.markers[0].action == 3  # DELETEALL: people who left disappear
    detection3d = types.decode(scored.payloads[-1], DETECTION_3D_ARRAY)
    assert all(d.results[0].hypothesis.class_id == "person" for d in detection3d.detections)

    # Tracks on ROS 2: people_msgs/People and track markers, in the scan's frame and stamp.
    assert {keys.ros2_type_hash_of(k) for k in people.keys} == {
        HUMBLE_TYPE_HASH if distro == "humble" else types.type_hash(PEOPLE)
    }
    for payload in people.payloads:
        crowd = types.decode(payload, PEOPLE)
        assert crowd.header.frame_id == "laser" and stamp_ns(crowd.header.stamp) in published
        assert all(
            dict(zip(p.tagnames, p.tags, strict=True))["state"] != "tentative" for p in crowd.people
        )
    for payload in track_markers.payloads:
        shown = types.decode(payload, MARKER_ARRAY)
        assert shown.markers[0].action == 3  # DELETEALL first: ended tracks disappear
        assert {stamp_ns(m.header.stamp) for m in shown.markers} <= published
    assert [parse_attachment(a)[0] for a in people.attachments] == list(
        range(1, len(people.attachments) + 1)
    )

    # The graph sees the edge's node, its publishers and its subscriptions.
    assert any(t.endswith("/NN/%/%/rangeteach_edge") for t in tokens)
    assert any("/MP/%/%/rangeteach_edge/%people%poses/" in t for t in tokens)
    assert any(
        "/MP/%/%/rangeteach_edge/%people/people_msgs::msg::dds_::People_/" in t for t in tokens
    )
    assert any("/MS/%/%/rangeteach_edge/%scan/" in t for t in tokens)


def test_frames_without_a_calibration_are_detected_but_never_uplinked_until_the_yaml_gives_it(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys, caplog: pytest.LogCaptureFixture
) -> None:
    calibration = tmp_path / "calibration.yaml"
    extrinsics = {"front": [list(row) for row in PRESET.rig.cameras[0].T_camera_lidar]}
    calibration.write_text(yaml.safe_dump({"extrinsics": extrinsics}))
    bare = ros2_edge_config(tmp_path, zenoh_link, signing_keys)
    with_yaml = ros2_edge_config(
        tmp_path, zenoh_link, signing_keys, calibration=calibration, mounting_height=0.2
    )
    with ExitStack() as stack:
        robot_side = stack.enter_context(robot_session(zenoh_link.listener))
        trainer = StubTrainer(robot_side, signing_keys.trainer)
        stack.callback(trainer.close)
        robot = SimRos2Robot(robot_side, PRESET, publish_tf=False)
        stack.callback(robot.close)
        robot.start(seed=1, seconds=60.0)
        session = stack.enter_context(bus.open_session(bare.zenoh))
        with caplog.at_level(logging.WARNING), running_edge(bare, session) as agent:
            assert wait_until(lambda: _uncalibrated_and_detected(agent.stats()), 20)
        assert not trainer.keyframes
        with running_edge(with_yaml, session) as agent:
            assert wait_until(lambda: len(trainer.keyframes) >= 2, 20)

    causes = [r.getMessage() for r in caplog.records if "not uplinked" in r.getMessage()]
    assert len(causes) == 2, causes  # once per cause: the camera's extrinsics, the height
    assert any("camera 'front'" in c and "/tf_static" in c for c in causes)
    assert any("mounting height" in c for c in causes)
    assert all(
        kf.rig.cameras[0].T_camera_lidar == matrix_rows(PRESET.rig.cameras[0].transform)
        for kf in trainer.keyframes
    )


def _uncalibrated_and_detected(stats: EdgeStats) -> bool:
    # Keyframes every 0.25 s: 12 are past the 2 s after which a lasting cause is logged.
    return stats.drops.get("keyframe_uncalibrated", 0) >= 12 and stats.scans_detected > 0


def test_garbage_on_every_ros2_topic_is_counted_and_the_edge_keeps_detecting(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    config = ros2_edge_config(tmp_path, zenoh_link, signing_keys, odometry_topic="odom")
    types = RosTypes()
    nan_scan = Scan(1, "laser", 0.0, 0.0157, 0.1, 10.0, np.full(400, np.nan, dtype=np.float32))
    empty_scan = Scan(2, "laser", 0.0, 0.0157, 0.1, 10.0, np.zeros(0, dtype=np.float32))
    bad_box = CameraBoxes(3, "front", np.array([[5, 5, 5, 9]], np.float32), np.ones(1, np.float32))
    with ExitStack() as stack:
        robot_side = stack.enter_context(robot_session(zenoh_link.listener))
        robot = SimRos2Robot(robot_side, PRESET)
        stack.callback(robot.close)
        robot.start(seed=1, seconds=60.0)
        session = stack.enter_context(bus.open_session(config.zenoh))
        agent = stack.enter_context(running_edge(config, session))
        assert wait_until(lambda: agent.stats().scans_detected >= 2, 20)
        for topic, msgtype in (
            ("scan", LASER_SCAN),
            ("front/detections", DETECTION_2D_ARRAY),
            ("front/camera_info", CAMERA_INFO),
            ("/tf_static", TF_MESSAGE),
            ("odom", ODOMETRY),
        ):
            robot.put_raw(topic, msgtype, b"\x00\x01\x00\x00garbage")
            robot.put_raw(topic, msgtype, b"not even cdr")
        robot.put_raw("scan", LASER_SCAN, types.encode(laser_scan(types, empty_scan), LASER_SCAN))
        robot.put_raw("scan", LASER_SCAN, types.encode(laser_scan(types, nan_scan), LASER_SCAN))
        wrong = detections_2d(types, bad_box, "front_optical")
        robot.put_raw(
            "front/detections", DETECTION_2D_ARRAY, types.encode(wrong, DETECTION_2D_ARRAY)
        )
        assert wait_until(lambda: sum(_invalid(agent.stats()).values()) >= 12, 10)
        detected = agent.stats().scans_detected
        assert wait_until(lambda: agent.stats().scans_detected >= detected + 3, 20)
        stats = agent.stats()

    invalid = _invalid(stats)
    assert invalid["source_scan_invalid"] >= 3  # two garbage payloads, the empty scan
    assert invalid["source_boxes_invalid"] >= 3  # ... and the box without area
    assert invalid["source_info_invalid"] >= 2 and invalid["source_tf_invalid"] >= 2
    assert invalid["source_odom_invalid"] >= 2
    assert stats.drops.get("source_odom_invalid", 0) < 10  # the robot's own odometry decodes
    assert stats.drops.get("source_scan_out_of_order", 0) >= 1  # the NaN scan's old stamp


def _invalid(stats: EdgeStats) -> dict[str, int]:
    return {
        k: v for k, v in stats.drops.items() if k.startswith("source_") and k.endswith("_invalid")
    }


def test_no_laser_scan_is_a_clear_error_naming_the_key_and_domain(zenoh_link: ZenohLink) -> None:
    config = EdgeConfig(
        source=SourceConfig(kind="ros2"),
        ros2=Ros2Config(domain_id=7, namespace="/robot1", startup_timeout_s=0.3),
    )
    with (
        bus.open_session(zenoh_link.connector) as session,
        ros_node(config, session) as node,
        pytest.raises(SourceError, match=r"7/robot1/scan/\S+LaserScan_/\*.*ROS_DOMAIN_ID 7"),
    ):
        open_source(config.source, node, config.ros2)


def test_the_ros2_example_config_spells_out_every_setting_and_its_calibration_loads() -> None:
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    config = resolve_config(["--config", str(deploy / "edge-ros2.yaml")], environ={})
    assert config.source.kind == "ros2" and config.ros2_outputs_on()
    defaults = Ros2Config(cameras=config.ros2.cameras)
    assert config.ros2 == defaults  # the example shows the defaults, with one camera
    text = (deploy / "edge-ros2.yaml").read_text()
    assert all(f"\n  {name}:" in text for name in Ros2Config.model_fields)
    calibration = load_calibration(deploy / "calibration-example.yaml")
    assert calibration.camera("stitched") == jrdb_like().rig.cameras[0].model_copy(
        update={"name": "stitched", "T_camera_lidar": calibration.cameras[0].T_camera_lidar}
    )
    np.testing.assert_allclose(
        calibration.cameras[0].T_camera_lidar, jrdb_like().rig.cameras[0].T_camera_lidar, atol=1e-7
    )


def test_the_calibration_yaml_wins_over_tf_and_gives_a_panorama_no_camera_info_describes(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    panorama = jrdb_like()
    turned = mount_camera(
        0.05, 0.0, 0.45, pitch=np.radians(-4.0), yaw=np.radians(1.0), optical=True
    )
    calibration = tmp_path / "calibration.yaml"
    pano = panorama.rig.cameras[0].model_dump(mode="json")
    calibration.write_text(
        yaml.safe_dump({"cameras": [pano], "extrinsics": {"front": [list(r) for r in turned]}})
    )
    cameras = (*ros2_cameras(PRESET), *ros2_cameras(panorama))  # front (CameraInfo), pano
    config = ros2_edge_config(
        tmp_path, zenoh_link, signing_keys, cameras=cameras, calibration=calibration
    )
    with ExitStack() as stack:
        robot_side = stack.enter_context(robot_session(zenoh_link.listener))
        trainer = StubTrainer(robot_side, signing_keys.trainer)
        stack.callback(trainer.close)
        robot = SimRos2Robot(robot_side, PRESET)  # publishes the true extrinsics on /tf_static
        stack.callback(robot.close)
        robot.start(seed=1, seconds=30.0)
        session = stack.enter_context(bus.open_session(config.zenoh))
        stack.enter_context(running_edge(config, session))
        assert wait_until(lambda: len(trainer.keyframes) >= 2, 20)

    for keyframe in trainer.keyframes:
        front, pano_camera = keyframe.rig.cameras
        assert front.T_camera_lidar == turned  # the YAML's, not /tf_static's
        assert pano_camera == panorama.rig.cameras[0]


def test_a_scan_waits_only_for_cameras_that_are_alive_and_behind_it() -> None:
    heard = {"front": 100.0, "rear": 100.0}
    assert boxes_may_come(50, {"front": 60, "rear": 40}, heard, now=100.2)  # rear is behind
    assert not boxes_may_come(50, {"front": 60, "rear": 50}, heard, now=100.2)  # both past it
    assert boxes_may_come(50, {"front": 60}, heard, now=100.2)  # rear sent nothing yet
    silent = 100.0 + CAMERA_SILENT_S
    assert not boxes_may_come(50, {"front": 60, "rear": 40}, {**heard, "rear": 0.0}, now=silent)
    assert not boxes_may_come(50, {}, {}, now=0.0)  # no camera ever heard: no wait
