"""Every Zenoh key expression of rangeteach; nothing else builds keys.

Tree (``{robot}``, ``{camera}``, ``{channel}``, ``{name}`` are checked names)::

    rt/robots/{robot}/scan               ScanMsg, every scan (edge -> anyone)
    rt/robots/{robot}/boxes/{camera}     BoxesMsg
    rt/robots/{robot}/detections         DetectionsMsg
    rt/robots/{robot}/tracks             TracksMsg, people tracks after each detected scan
    rt/robots/{robot}/frames             Keyframe, uplink to the trainer
    rt/robots/{robot}/acks               FrameAck, trainer -> edge
    rt/robots/{robot}/events             ModelEvent, what the edge runs and refuses
    rt/models/{channel}/announce         Announce (put, and a queryable)
    rt/models/{channel}/weights/{ver}    queryable, WeightsBundle
    rt/models/{channel}/registry         queryable, RegistryRequest -> RegistryReply
    rt/models/{channel}/progress         RoundProgress, where a fine-tuning round is
    rt/alive/robots/{robot}              liveliness token of an edge
    rt/alive/trainers/{name}             liveliness token of a trainer
    rt/alive/channels/{channel}/{name}   liveliness token of the trainer that serves a channel
    rt/sim/{robot}/truth                 SimTruthMsg, the simulated robot's ground truth
    rt/status/robots/{robot}             queryable of an edge, ServiceStatus (rangeteach status)
    rt/status/trainers/{name}            queryable of a trainer, ServiceStatus

A ROS 2 robot's topics over rmw_zenoh (``ros2_*`` below; ``../shared/notes/ros2.md``)::

    {domain}/{topic}/{pkg}::msg::dds_::{Name}_/{hash}      CDR data; hash RIHS01_... or
                                                         TypeHashNotSupported (Humble)
    @ros2_lv/{domain}/{zid}/{nid}/{nid}/NN/%/{ns}/{node}  liveliness: a node
    @ros2_lv/{domain}/{zid}/{nid}/{eid}/MP|MS/%/{ns}/{node}/{topic}/{type}/{hash}/{qos}
                                                         liveliness: a publisher/subscriber

(``topic`` without its leading slash in data keys; ``/`` mangled to ``%`` in tokens.)
"""

from __future__ import annotations

from common.names import check_name

ROOT = "rt"
ALL_KEYS = f"{ROOT}/**"  # everything rangeteach puts, serves and declares

_ROBOTS = f"{ROOT}/robots"
_MODELS = f"{ROOT}/models"
_ALIVE = f"{ROOT}/alive"
_CHANNEL_TOKENS = f"{_ALIVE}/channels"
_SIM = f"{ROOT}/sim"
_STATUS = f"{ROOT}/status"

# Whole subtrees, for a router's access control (common.wire.acl).
ALL_ROBOTS = f"{_ROBOTS}/**"
ALL_MODELS = f"{_MODELS}/**"
ALL_SIM = f"{_SIM}/**"
ALL_ACKS = f"{_ROBOTS}/*/acks"
ALL_FRAMES = f"{_ROBOTS}/*/frames"
ALL_EVENTS = f"{_ROBOTS}/*/events"
ALL_ANNOUNCES = f"{_MODELS}/*/announce"
ALL_WEIGHTS = f"{_MODELS}/*/weights/*"
ALL_REGISTRIES = f"{_MODELS}/*/registry"
ALL_PROGRESS = f"{_MODELS}/*/progress"
ALL_ALIVE = f"{_ALIVE}/**"
ALL_ALIVE_ROBOTS = f"{_ALIVE}/robots/*"
ALL_ALIVE_TRAINERS = f"{_ALIVE}/trainers/*"
ALL_CHANNEL_OWNERS = f"{_CHANNEL_TOKENS}/*/*"
ALL_SIM_TRUTH = f"{_SIM}/*/truth"
ALL_STATUS = f"{_STATUS}/**"


def robot_subtree(robot: str) -> str:
    """Every key a robot puts: its own and no other robot's."""
    return f"{_robot(robot)}/**"


def robot_scan(robot: str) -> str:
    return f"{_robot(robot)}/scan"


def robot_boxes(robot: str, camera: str) -> str:
    return f"{_robot(robot)}/boxes/{check_name(camera, 'camera')}"


def robot_detections(robot: str) -> str:
    return f"{_robot(robot)}/detections"


def robot_tracks(robot: str) -> str:
    return f"{_robot(robot)}/tracks"


def robot_frames(robot: str) -> str:
    return f"{_robot(robot)}/frames"


def robot_acks(robot: str) -> str:
    return f"{_robot(robot)}/acks"


def robot_events(robot: str) -> str:
    return f"{_robot(robot)}/events"


def sim_truth(robot: str) -> str:
    """The simulated robot's ground truth: outside ``rt/robots``, so no edge carries it."""
    return f"{_SIM}/{check_name(robot, 'robot')}/truth"


def robot_of_sim_truth(key: str) -> str:
    return _chunk_after(key, _SIM, "robot")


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


def channel_owner(channel: str, trainer: str) -> str:
    """The token a trainer declares for each channel it serves (trainer.ownership)."""
    return f"{_CHANNEL_TOKENS}/{check_name(channel, 'channel')}/{check_name(trainer, 'trainer')}"


def channel_owners(channel: str) -> str:
    """Every trainer's token for ``channel``."""
    return f"{_CHANNEL_TOKENS}/{check_name(channel, 'channel')}/*"


def channels_owned_by(trainer: str) -> str:
    """Every channel token of ``trainer`` (what a router lets it declare)."""
    return f"{_CHANNEL_TOKENS}/*/{check_name(trainer, 'trainer')}"


def owner_of_channel_token(key: str) -> tuple[str, str]:
    """``(channel, trainer)`` of an ``rt/alive/channels/{channel}/{trainer}`` key;
    ValueError otherwise."""
    parts = str(key).split("/")
    if len(parts) != 5 or "/".join(parts[:3]) != _CHANNEL_TOKENS:
        raise ValueError(f"{key!r} is not a channel owner's token ({_CHANNEL_TOKENS}/{{c}}/{{t}})")
    return check_name(parts[3], "channel"), check_name(parts[4], "trainer")


def status_robot(robot: str) -> str:
    """Where an edge answers ``rangeteach status``."""
    return f"{_STATUS}/robots/{check_name(robot, 'robot')}"


def status_trainer(name: str) -> str:
    """Where a trainer answers ``rangeteach status``."""
    return f"{_STATUS}/trainers/{check_name(name, 'trainer')}"


def service_of_status(key: str) -> tuple[str, str]:
    """``("edge", robot)`` or ``("trainer", name)`` of a status key; ValueError otherwise."""
    parts = str(key).split("/")
    roles = {"robots": "edge", "trainers": "trainer"}
    if len(parts) != 4 or "/".join(parts[:2]) != _STATUS or parts[2] not in roles:
        raise ValueError(f"{key!r} is not a status key ({_STATUS}/robots|trainers/{{name}})")
    return roles[parts[2]], check_name(parts[3], parts[2][:-1])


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


# ---------------------------------------------------------------- ROS 2 over rmw_zenoh

ROS2_LIVELINESS = "@ros2_lv"
ROS2_DEFAULT_QOS = (
    "::,10:,:,:,,"  # reliable, volatile, keep last 10: rmw_zenoh leaves defaults empty
)


def ros2_topic_name(namespace: str, topic: str) -> str:
    """The fully qualified topic: ``scan`` in namespace ``/robot1`` is ``/robot1/scan``;
    an absolute name (``/scan``) ignores the namespace, as ROS resolves names."""
    if not topic or topic.endswith("/") or "//" in topic or " " in topic:
        raise ValueError(f"not a ROS topic name: {topic!r}")
    if topic.startswith("/"):
        return topic
    ns = namespace.strip("/")
    return f"/{ns}/{topic}" if ns else f"/{topic}"


def ros2_topic(domain_id: int, fq_topic: str, dds_type: str, type_hash: str) -> str:
    """The data key of a fully qualified topic; ``type_hash="*"`` matches any hash."""
    return f"{_domain(domain_id)}/{fq_topic.strip('/')}/{dds_type}/{type_hash}"


def ros2_type_hash_of(key: str) -> str:
    """The type hash chunk of a ROS 2 data key (its last chunk)."""
    return key.rsplit("/", 1)[-1]


def ros2_node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    return (
        f"{ROS2_LIVELINESS}/{_domain(domain_id)}/{zid}/{node_id}/{node_id}/NN/%/"
        f"{_mangle(namespace)}/{check_name(node, 'node')}"
    )


def ros2_endpoint_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    *,
    publisher: bool,
    namespace: str,
    node: str,
    fq_topic: str,
    dds_type: str,
    type_hash: str,
    qos: str = ROS2_DEFAULT_QOS,
) -> str:
    kind = "MP" if publisher else "MS"
    return (
        f"{ROS2_LIVELINESS}/{_domain(domain_id)}/{zid}/{node_id}/{entity_id}/{kind}/%/"
        f"{_mangle(namespace)}/{check_name(node, 'node')}/{_mangle(fq_topic)}/{dds_type}/"
        f"{type_hash}/{qos}"
    )


def ros2_liveliness_all(domain_id: int) -> str:
    """Every node and endpoint token of a domain (``**`` alone does not match ``@ros2_lv``)."""
    return f"{ROS2_LIVELINESS}/{_domain(domain_id)}/**"


def _domain(domain_id: int) -> str:
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS_DOMAIN_ID must be in 0..232, got {domain_id}")
    return str(domain_id)


def _mangle(name: str) -> str:
    """A namespace or topic inside a liveliness token: ``/`` -> ``%``; empty -> ``%``."""
    return name.replace("/", "%") if name.strip("/") else "%"
