"""Every Zenoh key expression of rangeteach; nothing else builds keys.

Tree (``{robot}``, ``{camera}``, ``{channel}``, ``{name}`` are checked names)::

    rt/robots/{robot}/scan               ScanMsg, every scan (edge -> anyone)
    rt/robots/{robot}/boxes/{camera}     BoxesMsg
    rt/robots/{robot}/detections         DetectionsMsg
    rt/robots/{robot}/frames             Keyframe, uplink to the trainer
    rt/robots/{robot}/acks               FrameAck, trainer -> edge
    rt/robots/{robot}/events             ModelEvent, what the edge runs and refuses
    rt/models/{channel}/announce         Announce (put, and a queryable)
    rt/models/{channel}/weights/{ver}    queryable, WeightsBundle
    rt/models/{channel}/registry         queryable, RegistryRequest -> RegistryReply
    rt/models/{channel}/progress         RoundProgress, where a fine-tuning round is
    rt/alive/robots/{robot}              liveliness token of an edge
    rt/alive/trainers/{name}             liveliness token of a trainer
"""

from __future__ import annotations

from common.names import check_name

ROOT = "rt"

_ROBOTS = f"{ROOT}/robots"
_MODELS = f"{ROOT}/models"
_ALIVE = f"{ROOT}/alive"

ALL_FRAMES = f"{_ROBOTS}/*/frames"
ALL_EVENTS = f"{_ROBOTS}/*/events"
ALL_ANNOUNCES = f"{_MODELS}/*/announce"
ALL_WEIGHTS = f"{_MODELS}/*/weights/*"
ALL_REGISTRIES = f"{_MODELS}/*/registry"
ALL_PROGRESS = f"{_MODELS}/*/progress"
ALL_ALIVE = f"{_ALIVE}/**"
ALL_ALIVE_ROBOTS = f"{_ALIVE}/robots/*"
ALL_ALIVE_TRAINERS = f"{_ALIVE}/trainers/*"


def robot_scan(robot: str) -> str:
    return f"{_robot(robot)}/scan"


def robot_boxes(robot: str, camera: str) -> str:
    return f"{_robot(robot)}/boxes/{check_name(camera, 'camera')}"


def robot_detections(robot: str) -> str:
    return f"{_robot(robot)}/detections"


def robot_frames(robot: str) -> str:
    return f"{_robot(robot)}/frames"


def robot_acks(robot: str) -> str:
    return f"{_robot(robot)}/acks"


def robot_events(robot: str) -> str:
    return f"{_robot(robot)}/events"


def robot_of(key: str) -> str:
    """The robot name of any ``rt/robots/{robot}/...`` key; ValueError otherwise."""
    return _chunk_after(key, _ROBOTS, "robot")


def model_announce(channel: str) -> str:
    return f"{_channel(channel)}/announce"


def model_weights(channel: str, version: int) -> str:
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise ValueError(f"invalid model version {version!r}: must be an int >= 0")
    return f"{_channel(channel)}/weights/{version}"


def model_weights_all(channel: str) -> str:
    return f"{_channel(channel)}/weights/*"


def model_registry(channel: str) -> str:
    return f"{_channel(channel)}/registry"


def model_progress(channel: str) -> str:
    return f"{_channel(channel)}/progress"


def channel_of(key: str) -> str:
    """The channel name of any ``rt/models/{channel}/...`` key; ValueError otherwise."""
    return _chunk_after(key, _MODELS, "channel")


def version_of(key: str) -> int:
    """The version of an ``rt/models/{channel}/weights/{version}`` key; ValueError otherwise."""
    parts = str(key).split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != _MODELS or parts[3] != "weights":
        raise ValueError(f"{key!r} is not a weights key ({_MODELS}/{{channel}}/weights/{{v}})")
    check_name(parts[2], "channel")
    if not parts[4].isdigit() or len(parts[4]) > 18:
        raise ValueError(f"{key!r}: version {parts[4]!r} is not a non-negative integer")
    return int(parts[4])


def alive_robot(robot: str) -> str:
    return f"{_ALIVE}/robots/{check_name(robot, 'robot')}"


def robot_of_alive(key: str) -> str:
    """The robot name of an ``rt/alive/robots/{robot}`` liveliness key; ValueError otherwise."""
    head = f"{_ALIVE}/robots/"
    if not isinstance(key, str) or not key.startswith(head) or "/" in key[len(head) :]:
        raise ValueError(f"{key!r} is not a robot's liveliness key ({head}{{robot}})")
    return check_name(key[len(head) :], "robot")


def alive_trainer(name: str) -> str:
    return f"{_ALIVE}/trainers/{check_name(name, 'trainer')}"


def _robot(robot: str) -> str:
    return f"{_ROBOTS}/{check_name(robot, 'robot')}"


def _channel(channel: str) -> str:
    return f"{_MODELS}/{check_name(channel, 'channel')}"


def _chunk_after(key: str, prefix: str, what: str) -> str:
    """The chunk right after ``prefix/`` in ``key``, checked as a name."""
    head = f"{prefix}/"
    if not isinstance(key, str) or not key.startswith(head):
        raise ValueError(f"{key!r} is not a key under {prefix}/")
    rest = key[len(head) :].split("/", 1)
    if len(rest) != 2 or not rest[1]:
        raise ValueError(f"{key!r} has nothing after the {what} name")
    return check_name(rest[0], what)
