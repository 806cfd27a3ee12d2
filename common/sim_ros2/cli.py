"""``rangeteach sim serve``: the simulated robot as its own process, a ROS 2 robot over rmw_zenoh.

    rangeteach sim serve --preset jrdb-like --speed 3 [--ros-domain D] [--namespace NS]
        [--listen tcp/127.0.0.1:7447 | --connect ENDPOINT...] [--config deploy/sim-robot.yaml]

Publishes what ``common.sim_ros2.robot`` lists (LaserScan, Detection2DArray, CameraInfo,
``/tf_static``, odometry) until stopped (SIGINT, SIGTERM) or ``--seconds`` of sensor time
have played. Settings: ``SimServeConfig`` defaults < ``--config`` YAML <
``RANGETEACH_SIM_ROBOT_*`` environment variables < flags; the resolved config is logged.
"""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path
from typing import Any, get_args

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.config import ConfigError, deep_merge, load_config
from common.data.ros.messages import RosDistro
from common.shutdown import stop_on_signals
from common.sim.scenarios import PRESET_NAMES, Preset, PresetName, preset
from common.sim_ros2.robot import SimRos2Robot
from common.wire import bus
from common.wire.bus import ZenohSettings
from common.wire.messages import RobotName
from common.wire.rmw_zenoh import with_timestamping

log = logging.getLogger("rangeteach.sim.serve")

ENV_PREFIX = "RANGETEACH_SIM_ROBOT_"
POLL_S = 0.5


class SimServeConfig(BaseModel):
    """The simulated ROS 2 robot: which robot, how fast, on which ROS 2 graph."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: PresetName = "jrdb-like"
    preset_overrides: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    speed: float = Field(default=1.0, gt=0.0, le=1000.0, description="x real time")
    seconds: float | None = Field(default=None, gt=0.0, description="None: until stopped")
    sequence_seconds: float = Field(default=60.0, gt=0.0, description="one place and crowd")
    distro: RosDistro = "jazzy"
    domain_id: int = Field(default=0, ge=0, le=232, description="ROS_DOMAIN_ID")
    namespace: str = Field(default="", pattern=r"^(/?[A-Za-z0-9_]+)*/?$")
    publish_tf: bool = True
    truth_robot: RobotName | None = Field(
        default=None,
        description="publish the ground truth on rt/sim/{this}/truth: the edge's robot name",
    )
    # As rmw_zenoh's sessions: a peer, multicast scouting off (it meets whom it is told to).
    zenoh: ZenohSettings = ZenohSettings(
        mode="peer", listen=("tcp/127.0.0.1:7447",), multicast_scouting=False
    )

    def resolved_preset(self) -> Preset:
        return Preset.model_validate(
            deep_merge(preset(self.preset).model_dump(), self.preset_overrides)
        )


def serve(config: SimServeConfig, stop: threading.Event) -> int:
    """Publish until ``stop`` is set or a finite run has played out."""
    log.info("resolved config: %s", config.model_dump_json())
    with zenoh.open(with_timestamping(bus.zenoh_config(config.zenoh))) as session:
        robot = SimRos2Robot(
            session,
            config.resolved_preset(),
            distro=config.distro,
            domain_id=config.domain_id,
            namespace=config.namespace,
            speed=config.speed,
            publish_tf=config.publish_tf,
            truth_robot=config.truth_robot,
        )
        try:
            robot.start(
                seed=config.seed, seconds=config.seconds, sequence_seconds=config.sequence_seconds
            )
            log.info("serving %s on ROS_DOMAIN_ID %d", config.preset, config.domain_id)
            while not stop.is_set() and not robot.wait(POLL_S):
                pass
        finally:
            robot.close()
        log.info("stopped after %d scans", robot.scans_published)
    return 0


def register_serve(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "serve", help="the simulated robot as a ROS 2 robot over rmw_zenoh", description=__doc__
    )
    parser.add_argument("--config", type=Path, help="YAML overrides (see deploy/sim-robot.yaml)")
    parser.add_argument("--preset", choices=PRESET_NAMES)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--speed", type=float, help="x real time")
    parser.add_argument("--seconds", type=float, help="stop after this much sensor time")
    parser.add_argument("--sequence-seconds", type=float, help="one place and crowd")
    parser.add_argument("--ros-domain", type=int, metavar="ID", help="ROS_DOMAIN_ID")
    parser.add_argument("--namespace", metavar="NS")
    parser.add_argument("--ros-distro", choices=get_args(RosDistro), help="key format")
    parser.add_argument("--listen", nargs="+", metavar="ENDPOINT")
    parser.add_argument("--connect", nargs="+", metavar="ENDPOINT")
    parser.add_argument(
        "--truth-robot", metavar="ROBOT", help="publish ground truth for this robot's keyframes"
    )
    parser.set_defaults(run=_run)


def resolve_serve_config(
    args: argparse.Namespace, environ: dict[str, str] | None = None
) -> SimServeConfig:
    cli = {
        "preset": args.preset,
        "seed": args.seed,
        "speed": args.speed,
        "seconds": args.seconds,
        "sequence_seconds": args.sequence_seconds,
        "domain_id": args.ros_domain,
        "namespace": args.namespace,
        "distro": args.ros_distro,
        "zenoh.listen": args.listen,
        "zenoh.connect": args.connect,
        "truth_robot": args.truth_robot,
    }
    return load_config(
        SimServeConfig, path=args.config, env_prefix=ENV_PREFIX, cli=cli, environ=environ
    )


def _run(args: argparse.Namespace) -> int:
    try:
        config = resolve_serve_config(args)
    except (ConfigError, ValidationError) as err:
        print(f"rangeteach sim serve: invalid configuration: {err}")
        return 2
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            return serve(config, stop)
        except zenoh.ZError as err:
            print(f"rangeteach sim serve: cannot start: {err}")
            return 1
