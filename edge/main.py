"""``edge-agent``: run a robot's detector, uplink keyframes and follow a model channel.

``main()`` parses the command line and calls ``run(config)``; tests call ``run`` directly.
Settings: ``EdgeConfig`` defaults < ``--config`` YAML (see ``deploy/edge.yaml``) <
``RANGETEACH_EDGE_*`` environment variables (``RANGETEACH_EDGE_SOURCE__SPEED=2``) < flags.
SIGINT and SIGTERM stop the source, finish the MCAP log and close the session.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, get_args

import zenoh
from pydantic import ValidationError

from common.config import ConfigError, load_config
from common.data.dataset import DatasetError
from common.data.ros.topics import add_topic_arguments, topic_overrides
from common.perception.detector import Precision
from common.shutdown import stop_on_signals
from common.sim.scenarios import PRESET_NAMES
from common.wire import bus
from common.wire.signing import SigningKeyError
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, SourceConfig
from edge.sources import ReplaySource, SimSource, Source

_log = logging.getLogger("rangeteach.edge")

ENV_PREFIX = "RANGETEACH_EDGE_"
POLL_S = 0.2
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def open_source(config: SourceConfig) -> Source:
    match config.kind:
        case "sim":
            return SimSource(
                config.resolved_preset(),
                config.seed,
                speed=config.speed,
                seconds=config.seconds,
                sequence_seconds=config.sequence_seconds,
                tolerance_s=config.tolerance_s,
            )
        case "replay" | "rosbag":
            return ReplaySource(
                config.replay,
                speed=config.speed,
                loop=config.loop,
                tolerance_s=config.tolerance_s,
                topics=config.topics,
            )


def run(config: EdgeConfig, *, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set, a signal arrives or the source is exhausted."""
    stop = stop or threading.Event()
    _log.info("resolved config: %s", config.model_dump_json())
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        stop_on_signals(stop),
    ):
        _log.info("zenoh identity: %s", bus.session_identity(session))
        with EdgeAgent(config, session, source) as agent:
            next_stats = time.monotonic() + config.stats_interval_s
            while not stop.is_set() and not agent.wait(POLL_S):
                if time.monotonic() >= next_stats:
                    _log.info("stats: %s", agent.stats())
                    next_stats += config.stats_interval_s
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-agent", description=__doc__)
    p.add_argument("--config", type=Path, help="YAML overrides (see deploy/edge.yaml)")
    p.add_argument("--robot", help="this robot's name (keys rt/robots/ROBOT/...)")
    p.add_argument("--channel", help="the model channel to follow")
    p.add_argument("--source", choices=get_args(SourceConfig.model_fields["kind"].annotation))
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
    p.add_argument("--precision", choices=get_args(Precision))
    add_topic_arguments(p)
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
        "precision": args.precision,
        **topic_overrides(args, "source.topics."),
    }
    return given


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


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    zenoh.init_log_from_env_or("error")
    try:
        config = resolve_config(argv)
    except (ConfigError, ValidationError) as err:
        print(f"edge-agent: invalid configuration: {err}", file=sys.stderr)
        return 2
    try:
        return run(config)
    except (OSError, SigningKeyError, DatasetError, zenoh.ZError) as err:
        print(f"edge-agent: cannot start: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
