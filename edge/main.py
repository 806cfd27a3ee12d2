"""``edge-agent``: run a robot's detector, uplink keyframes and follow a model channel.

``main()`` parses the command line and calls ``run(config)``; tests call ``run`` directly.
Settings: ``EdgeConfig`` defaults < ``--config`` YAML (see ``deploy/edge.yaml``) <
``RANGETEACH_EDGE_*`` environment variables (``RANGETEACH_EDGE_SOURCE__SPEED=2``) < flags.
SIGINT and SIGTERM stop the source, finish the MCAP log and close the session.

Exit status: 0 stopped or the source's end; 1 cannot start (the reason printed); 2 invalid
configuration; ``EXIT_WORKER_DIED`` (3) a worker thread raised (logged with its
traceback), so that systemd's ``Restart=on-failure`` starts the agent again.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any, get_args

import zenoh
from pydantic import ValidationError

from common.config import ConfigError, load_config
from common.data.dataset import DatasetError
from common.data.ros.calibration import CalibrationError
from common.data.ros.messages import RosDistro, RosTypes
from common.data.ros.topics import parse_camera as bag_camera
from common.perception.detector import Precision
from common.shutdown import EXIT_WORKER_DIED, stop_on_signals
from common.sim.scenarios import PRESET_NAMES
from common.wire import bus
from common.wire.rmw_zenoh import RosNode
from common.wire.signing import SigningKeyError, write_keypair
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, Ros2Config, SourceConfig
from edge.sources import ReplaySource, SimSource, Source
from edge.sources.base import SourceError
from edge.sources.ros2 import Ros2Source

_log = logging.getLogger("rangeteach.edge")

ENV_PREFIX = "RANGETEACH_EDGE_"
POLL_S = 0.2
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def open_source(
    source: SourceConfig, ros_node: RosNode | None = None, ros2: Ros2Config | None = None
) -> Source:
    """The source ``source`` names; ``ros2`` sources read ``ros2``'s topics through ``ros_node``."""
    match source.kind:
        case "sim":
            return SimSource(
                source.resolved_preset(),
                source.seed,
                speed=source.speed,
                seconds=source.seconds,
                sequence_seconds=source.sequence_seconds,
                tolerance_s=source.tolerance_s,
            )
        case "replay" | "rosbag":
            return ReplaySource(
                source.replay,
                speed=source.speed,
                loop=source.loop,
                tolerance_s=source.tolerance_s,
                topics=source.topics,
            )
        case "ros2":
            if ros_node is None or ros2 is None:
                raise SourceError("source kind ros2 needs the agent's ROS 2 node and settings")
            return Ros2Source(ros_node, ros2, tolerance_s=source.tolerance_s)


def ros_node(config: EdgeConfig, session: zenoh.Session) -> AbstractContextManager[RosNode | None]:
    """The agent's ROS 2 node when it reads or publishes ROS 2 topics, else nothing."""
    if config.source.kind != "ros2" and not config.ros2_outputs_on():
        return nullcontext()
    ros2 = config.ros2
    return RosNode(
        session,
        RosTypes(ros2.distro),
        domain_id=ros2.domain_id,
        namespace=ros2.namespace,
        name=ros2.node,
    )


def run(config: EdgeConfig, *, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set, a signal arrives, the source is exhausted (then 0) or a
    worker thread dies (then ``EXIT_WORKER_DIED``)."""
    stop = stop or threading.Event()
    _log.info("resolved config: %s", config.model_dump_json())
    with (
        bus.open_session(config.zenoh) as session,
        ros_node(config, session) as node,
        open_source(config.source, node, config.ros2) as source,
        stop_on_signals(stop),
    ):
        _log.info("zenoh identity: %s", bus.session_identity(session))
        with EdgeAgent(config, session, source, node) as agent:
            next_stats = time.monotonic() + config.stats_interval_s
            while not stop.is_set() and not agent.wait(POLL_S):
                if time.monotonic() >= next_stats:
                    _log.info("stats: %s", agent.stats())
                    next_stats += config.stats_interval_s
    return EXIT_WORKER_DIED if agent.died else 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-agent", description=__doc__)
    p.add_argument("--config", type=Path, help="YAML overrides (see deploy/edge.yaml)")
    p.add_argument("--robot", help="this robot's name (keys rt/robots/ROBOT/...)")
    p.add_argument("--channel", help="the model channel to follow")
    p.add_argument("--source", choices=("sim", "replay", "ros2", "rosbag"))
    p.add_argument("recordings", type=Path, nargs="*", help="replay, rosbag: what to play")
    p.add_argument("--replay", type=Path, nargs="+", metavar="FILE", help="recordings to replay")
    p.add_argument("--loop", action="store_true", default=None, help="replay: start over")
    p.add_argument("--preset", choices=PRESET_NAMES, help="sim: the simulated robot")
    p.add_argument("--seed", type=int, help="sim")
    p.add_argument("--speed", type=float, help="x real time")
    p.add_argument("--seconds", type=float, help="sim: stop after this much sensor time")
    p.add_argument("--keyframe-hz", type=float, help="keyframes uplinked per sensor second")
    p.add_argument("--connect", nargs="+", metavar="ENDPOINT", help="e.g. tcp/10.0.0.2:7447")
    p.add_argument("--listen", nargs="+", metavar="ENDPOINT")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 (deploy/zenoh-*.json5)")
    p.add_argument("--log-dir", type=Path, help="where the MCAP run log goes")
    p.add_argument("--cache-dir", type=Path, help="local model cache")
    p.add_argument("--initial-model", type=Path, help="weights directory if nothing is cached")
    p.add_argument("--trusted-key", type=Path, nargs="+", metavar="PUB", help="Ed25519 PEM")
    p.add_argument("--signing-key", type=Path, metavar="KEY", help="this robot's Ed25519 key")
    p.add_argument(
        "--generate-key",
        type=Path,
        metavar="DIR",
        help="write this robot's key pair DIR/ROBOT.key (0600) and ROBOT.pub (for the trainer's "
        "robot_keys), exit",
    )
    p.add_argument("--precision", choices=get_args(Precision))
    # --scan-topic, --camera, --calibration and --mounting-height map a bag too (rosbag).
    ros = p.add_argument_group("ROS 2 (--source ros2 or rosbag, and the ROS 2 outputs)")
    ros.add_argument("--ros-domain", type=int, metavar="ID", help="ROS_DOMAIN_ID")
    ros.add_argument("--ros-namespace", metavar="NS")
    ros.add_argument("--ros-distro", choices=get_args(RosDistro), help="key format published")
    ros.add_argument("--scan-topic", metavar="TOPIC", help="sensor_msgs/LaserScan")
    ros.add_argument(
        "--camera",
        action="append",
        metavar="NAME=DETECTIONS[:CAMERA_INFO]",
        help="a camera's Detection2DArray topic and its CameraInfo topic (repeat per camera)",
    )
    ros.add_argument("--calibration", type=Path, metavar="YAML", help="wins over CameraInfo/TF")
    ros.add_argument("--mounting-height", type=float, metavar="M", help="scan plane above ground")
    ros.add_argument("--ros-outputs", choices=("auto", "on", "off"))
    return p


def cli_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The flags, as EdgeConfig fields (dotted: nested; None: not given)."""
    given = {
        "robot": args.robot,
        "channel": args.channel,
        "source.kind": args.source,
        "source.replay": args.replay or args.recordings or None,
        "source.loop": args.loop,
        "source.preset": args.preset,
        "source.seed": args.seed,
        "source.speed": args.speed,
        "source.seconds": args.seconds,
        "keyframe_hz": args.keyframe_hz,
        "zenoh.connect": args.connect,
        "zenoh.listen": args.listen,
        "zenoh.config_file": args.zenoh_config,
        "log.directory": args.log_dir,
        "cache_dir": args.cache_dir,
        "initial_model": args.initial_model,
        "trusted_keys": args.trusted_key,
        "signing_key": args.signing_key,
        "precision": args.precision,
        "ros2.domain_id": args.ros_domain,
        "ros2.namespace": args.ros_namespace,
        "ros2.distro": args.ros_distro,
        "ros2.scan_topic": args.scan_topic,
        "ros2.cameras": None if args.camera is None else [parse_camera(c) for c in args.camera],
        "ros2.calibration": args.calibration,
        "ros2.mounting_height": args.mounting_height,
        "ros2.outputs.enabled": args.ros_outputs,
        "source.topics.scan_topic": args.scan_topic,
        "source.topics.cameras": (
            None if args.camera is None else [bag_camera(c).model_dump() for c in args.camera]
        ),
        "source.topics.calibration": args.calibration,
        "source.topics.mounting_height": args.mounting_height,
    }
    return given


def parse_camera(text: str) -> dict[str, str | None]:
    """``front=/front/detections:/front/camera_info`` -> a Ros2Camera's fields."""
    name, sep, topics = text.partition("=")
    if not sep or not name or not topics:
        raise ConfigError(f"--camera {text!r}: use NAME=DETECTIONS[:CAMERA_INFO]")
    detections, _, info = topics.partition(":")
    return {"name": name, "detections_topic": detections, "camera_info_topic": info or None}


def resolve_config(
    argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None
) -> EdgeConfig:
    """The layered config of a command line (ConfigError or ValidationError if invalid)."""
    args = parser().parse_args(argv)
    return load_config(
        EdgeConfig,
        path=args.config,
        env_prefix=ENV_PREFIX,
        cli=cli_overrides(args),
        environ=environ,
    )


def _generate_key(directory: Path, robot: str) -> int:
    try:
        private, public = write_keypair(directory, robot)
    except (FileExistsError, OSError, ValueError) as err:
        print(f"edge-agent: {err}", file=sys.stderr)
        return 2
    print(f"wrote {private} (keep it on {robot}) and {public} (the trainer's robot_keys)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    zenoh.init_log_from_env_or("error")
    try:
        config = resolve_config(argv)
    except (ConfigError, ValidationError) as err:
        print(f"edge-agent: invalid configuration: {err}", file=sys.stderr)
        return 2
    generate = parser().parse_args(argv).generate_key
    if generate is not None:
        return _generate_key(generate, config.robot)
    try:
        return run(config)
    except (
        OSError,
        SigningKeyError,
        DatasetError,
        CalibrationError,
        SourceError,
        zenoh.ZError,
    ) as err:
        print(f"edge-agent: cannot start: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
