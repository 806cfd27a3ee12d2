"""Key expressions: one builder per key, names that cannot widen or escape a key."""

from __future__ import annotations

import pytest

from common.wire import keys


def test_robot_keys() -> None:
    assert keys.robot_scan("r1") == "rt/robots/r1/scan"
    assert keys.robot_boxes("r1", "pano") == "rt/robots/r1/boxes/pano"
    assert keys.robot_detections("r1") == "rt/robots/r1/detections"
    assert keys.robot_tracks("r1") == "rt/robots/r1/tracks"
    assert keys.robot_frames("r1") == "rt/robots/r1/frames"
    assert keys.robot_acks("r1") == "rt/robots/r1/acks"
    assert keys.robot_events("r1") == "rt/robots/r1/events"
    assert keys.ALL_FRAMES == "rt/robots/*/frames"
    assert keys.ALL_EVENTS == "rt/robots/*/events"


def test_model_and_alive_keys() -> None:
    assert keys.model_announce("site-a") == "rt/models/site-a/announce"
    assert keys.model_weights("site-a", 7) == "rt/models/site-a/weights/7"
    assert keys.model_weights_all("site-a") == "rt/models/site-a/weights/*"
    assert keys.model_registry("site-a") == "rt/models/site-a/registry"
    assert keys.ALL_REGISTRIES == "rt/models/*/registry"
    assert keys.model_progress("site-a") == "rt/models/site-a/progress"
    assert keys.ALL_PROGRESS == "rt/models/*/progress"
    assert keys.alive_robot("r1") == "rt/alive/robots/r1"
    assert keys.alive_trainer("gpu0") == "rt/alive/trainers/gpu0"
    assert keys.ALL_ALIVE == "rt/alive/**"
    assert keys.ALL_ANNOUNCES == "rt/models/*/announce"
    assert keys.ALL_WEIGHTS == "rt/models/*/weights/*"
    assert keys.ALL_ALIVE_ROBOTS == "rt/alive/robots/*"
    assert keys.ALL_ALIVE_TRAINERS == "rt/alive/trainers/*"
    assert keys.channel_owner("site-a", "gpu0") == "rt/alive/channels/site-a/gpu0"
    assert keys.channel_owners("site-a") == "rt/alive/channels/site-a/*"
    assert keys.ALL_CHANNEL_OWNERS == "rt/alive/channels/*/*"


def test_names_are_read_back_from_keys() -> None:
    for key in (keys.robot_scan("jr_2"), keys.robot_boxes("jr_2", "cam"), keys.robot_acks("jr_2")):
        assert keys.robot_of(key) == "jr_2"
    assert keys.channel_of(keys.model_weights("line.A", 3)) == "line.A"
    assert keys.channel_of(keys.model_registry("line.A")) == "line.A"
    assert keys.version_of(keys.model_weights("line.A", 12)) == 12
    assert keys.robot_of_alive(keys.alive_robot("jr_2")) == "jr_2"
    assert keys.owner_of_channel_token(keys.channel_owner("line.A", "gpu0")) == ("line.A", "gpu0")


@pytest.mark.parametrize(
    "key",
    [
        "rt/alive/channels/a",
        "rt/alive/channels/a/t/x",
        "rt/alive/trainers/t1",
        "rt/alive/channels/*/t",
    ],
)
def test_owner_of_channel_token_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.owner_of_channel_token(key)


@pytest.mark.parametrize(
    "key",
    ["rt/alive/robots/", "rt/alive/robots/r1/x", "rt/alive/trainers/t1", "rt/alive/robots/*"],
)
def test_robot_of_alive_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.robot_of_alive(key)


@pytest.mark.parametrize(
    "name", ["", "a/b", "*", "**", "r$", "a b", "é", "..", ".", "x" * 65, "r?x=1", "r#1"]
)
def test_bad_names_are_refused_everywhere(name: str) -> None:
    with pytest.raises(ValueError, match="invalid robot name"):
        keys.robot_scan(name)
    with pytest.raises(ValueError, match="invalid channel name"):
        keys.model_announce(name)
    with pytest.raises(ValueError, match="invalid camera name"):
        keys.robot_boxes("r1", name)
    with pytest.raises(ValueError, match="invalid trainer name"):
        keys.alive_trainer(name)


def test_a_name_of_64_allowed_characters_is_fine() -> None:
    name = "A-z_0.9" * 9 + "x"
    assert len(name) == 64
    assert keys.robot_of(keys.robot_frames(name)) == name


@pytest.mark.parametrize("version", [-1, True, 1.0, "3"])
def test_bad_versions_are_refused(version: object) -> None:
    with pytest.raises(ValueError, match="invalid model version"):
        keys.model_weights("c", version)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "rt/robots/r1",
        "rt/robots//scan",
        "rt/models/c/announce",
        "other/robots/r1/scan",
        "rt/robots/*/scan",
    ],
)
def test_robot_of_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.robot_of(key)


@pytest.mark.parametrize(
    "key",
    [
        "rt/models/c/weights/x",
        "rt/models/c/weights/-1",
        "rt/models/c/announce",
        "rt/models/*/weights/1",
    ],
)
def test_version_of_refuses_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.version_of(key)


def test_channel_of_refuses_robot_keys() -> None:
    with pytest.raises(ValueError):
        keys.channel_of(keys.robot_scan("r1"))


def test_ros2_keys_and_tokens_are_rmw_zenohs() -> None:
    scan = keys.ros2_topic_name("", "scan")
    assert scan == "/scan" and keys.ros2_topic_name("/robot1", "scan") == "/robot1/scan"
    assert keys.ros2_topic_name("/robot1", "/tf_static") == "/tf_static"  # absolute
    laser = "sensor_msgs::msg::dds_::LaserScan_"
    assert keys.ros2_topic(0, "/robot1/scan", laser, "*") == f"0/robot1/scan/{laser}/*"
    node = keys.ros2_node_token(3, "abc", 0, "/robot1", "edge")
    assert node == "@ros2_lv/3/abc/0/0/NN/%/%robot1/edge"
    endpoint = keys.ros2_endpoint_token(
        0,
        "abc",
        0,
        4,
        publisher=True,
        namespace="",
        node="edge",
        fq_topic="/scan",
        dds_type=laser,
        type_hash="TypeHashNotSupported",
    )
    assert (
        endpoint
        == f"@ros2_lv/0/abc/0/4/MP/%/%/edge/%scan/{laser}/TypeHashNotSupported/::,10:,:,:,,"
    )
    for bad in ("", "scan/", "a//b", "with space"):
        with pytest.raises(ValueError):
            keys.ros2_topic_name("", bad)
    with pytest.raises(ValueError):
        keys.ros2_topic(233, "/scan", laser, "*")
