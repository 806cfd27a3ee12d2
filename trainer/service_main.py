"""``trainer-service``: spool robots' keyframes, fine-tune in rounds, serve signed versions.

``main()`` parses the command line and calls ``run(config)``; tests call ``run`` directly.
Settings: ``TrainerServiceConfig`` defaults < ``--config`` YAML (see ``deploy/trainer.yaml``)
< ``RANGETEACH_TRAINER_*`` environment variables (``RANGETEACH_TRAINER_ROUNDS__MAX_STEPS=50``)
< flags. SIGINT and SIGTERM end a running round at its next step, finish the MCAP files and
close the session. Exit status: 0 stopped; 2 cannot start (invalid configuration, no key,
a damaged audit log: the reason printed); ``EXIT_WORKER_DIED`` (3) a worker thread raised
(logged with its traceback), so that systemd's ``Restart=on-failure`` starts it again.

Offline: ``--replay FILES...`` trains rounds from recorded edge logs, spool files or any
dataset file into the registry, without a network. ``--generate-key DIR`` writes the
trainer's Ed25519 key pair (``DIR/trainer.key``, 0600, and ``DIR/trainer.pub`` for the
edges' ``trusted_keys``) and exits; ``--rotate-key OLD_KEY NEW_PUB OUT`` writes the record
by which the old key hands over to a new one (``common.wire.control``) and exits.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import zenoh
from pydantic import ValidationError

from common.config import ConfigError, load_config
from common.data.mcaplog import DatasetError
from common.data.ros.topics import TopicMapping, add_topic_arguments, mapping_from_args
from common.data.runlog import RunLog
from common.shutdown import EXIT_WORKER_DIED, stop_on_signals
from common.wire.control import sign_rotation
from common.wire.signing import SigningKeyError, load_private_key, load_public_key, write_keypair
from trainer.lidars import report_selection, select_lidar
from trainer.rounds import ChannelTrainer, RoundResult, active_teacher, replay_rounds
from trainer.service import TrainerService, open_registry
from trainer.service_config import TrainerServiceConfig
from trainer.spool import load_frames

_log = logging.getLogger("rangeteach.trainer")

ENV_PREFIX = "RANGETEACH_TRAINER_"
KEY_NAME = "trainer"
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
POLL_S = 0.2


def run(config: TrainerServiceConfig, *, stop: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set or a signal arrives (then 0), or a worker thread dies
    (then ``EXIT_WORKER_DIED``)."""
    stop = stop or threading.Event()
    with stop_on_signals(stop), TrainerService(config) as service:
        while not stop.is_set() and not service.died.wait(POLL_S):
            continue
    return EXIT_WORKER_DIED if service.died.is_set() else 0


def replay(
    config: TrainerServiceConfig, files: Sequence[Path], topics: TopicMapping | None = None
) -> list[RoundResult]:
    """Rounds over recorded frames (any recording; ``topics`` map a ROS bag's), as if they
    had arrived live, into the registry."""
    registry = open_registry(config)
    frames = [f for path in files for f in load_frames(path, topics)]
    _log.info("replaying %d frames of %d files", len(frames), len(files))
    results: list[RoundResult] = []
    with RunLog(config.log_dir, config.name, None) as events:

        def event(kind: str, payload: Mapping[str, Any]) -> None:
            events.write_event(time.time_ns(), kind, payload)

        # A student channel's rounds come after all of its teacher's and distil the
        # version those left active.
        for channel in config.round_order():
            channel_registry = registry.channel(channel)
            teacher = config.channel_teacher.get(channel)
            trainer = ChannelTrainer(
                channel_registry,
                config.rounds_of(channel),
                workdir=config.rounds_dir,
                trainer=config.name,
                device=config.device,
                events=event,
                rollout=config.rollout_of(channel),
                teacher=partial(active_teacher, registry, teacher),
            )
            ours = [f for f in frames if config.trains_on(channel, f.robot)]
            active = channel_registry.manifest(channel_registry.active())
            selection = select_lidar(ours, active.scan_geometry)
            report_selection(channel, selection, event)
            results += replay_rounds(trainer, selection.frames, config.rounds_of(channel))
    return results


def results_table(results: Sequence[RoundResult]) -> str:
    """One line per round: outcome, versions, the gate metric of candidate and parent."""
    lines = [f"{'channel':<16} {'outcome':<10} {'parent':>6} {'version':>7}  verdict"]
    for r in results:
        version = "-" if r.version is None else str(r.version)
        lines.append(f"{r.channel:<16} {r.outcome:<10} {r.parent:>6} {version:>7}  {r.reason}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="trainer-service",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", type=Path, help="YAML overrides (see deploy/trainer.yaml)")
    p.add_argument("--channel", action="append", help="a model channel to serve (repeatable)")
    p.add_argument("--data-dir", type=Path, help="registry, spool and logs go here")
    p.add_argument("--signing-key", type=Path, help="Ed25519 private key (PEM)")
    p.add_argument(
        "--robot-key",
        action="append",
        metavar="ROBOT=PUB",
        help="a robot's public key: its keyframes and events count signed by it (repeat)",
    )
    p.add_argument(
        "--operator-key",
        type=Path,
        nargs="+",
        metavar="PUB",
        help="operators' public keys allowed to change the registry (operator_keys)",
    )
    p.add_argument("--init-model", type=Path, help="weights directory seeding a new channel")
    p.add_argument("--connect", nargs="+", metavar="ENDPOINT", help="e.g. tcp/10.0.0.1:7447")
    p.add_argument("--listen", nargs="+", metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 (deploy/zenoh-*.json5)")
    p.add_argument("--device", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument(
        "--replay",
        type=Path,
        nargs="+",
        metavar="RECORDING",
        help="train offline on rangeteach MCAP files, rosbag2 or ROS 1 bags",
    )
    p.add_argument("--generate-key", type=Path, metavar="DIR", help="write a key pair, exit")
    p.add_argument(
        "--rotate-key",
        nargs=3,
        type=Path,
        metavar=("OLD_KEY", "NEW_PUB", "OUT"),
        help="write OUT: the old private key hands over to the new public key (list OUT in "
        "key_rotations, sign with the new key, keep the old .pub in trusted_keys), exit",
    )
    add_topic_arguments(p)
    return p


def robot_keys(pairs: Sequence[str]) -> dict[str, str]:
    """``["r7=keys/r7.pub", ...]`` -> ``{"r7": "keys/r7.pub"}``; ConfigError if malformed."""
    keys: dict[str, str] = {}
    for pair in pairs:
        robot, sep, path = pair.partition("=")
        if not sep or not robot or not path:
            raise ConfigError(f"--robot-key {pair!r}: use ROBOT=PUB")
        keys[robot] = path
    return keys


def cli_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The flags, as TrainerServiceConfig fields (dotted: nested; None: not given)."""
    return {
        "channels": args.channel,
        "data_dir": args.data_dir,
        "signing_key": args.signing_key,
        "operator_keys": args.operator_key,
        "robot_keys": None if args.robot_key is None else robot_keys(args.robot_key),
        "init_model": args.init_model,
        "device": args.device,
        "zenoh.connect": args.connect,
        "zenoh.listen": args.listen,
        "zenoh.config_file": args.zenoh_config,
    }


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    zenoh.init_log_from_env_or("error")
    args = parser().parse_args(argv)
    if args.generate_key is not None:
        try:
            private, public = write_keypair(args.generate_key, KEY_NAME)
        except (FileExistsError, OSError, ValueError) as err:
            print(f"trainer-service: {err}", file=sys.stderr)
            return 2
        print(f"wrote {private} (keep it secret) and {public} (give it to the edges)")
        return 0
    if args.rotate_key is not None:
        return _rotate_key(*args.rotate_key)
    try:
        config = load_config(
            TrainerServiceConfig, path=args.config, env_prefix=ENV_PREFIX, cli=cli_overrides(args)
        )
    except (ConfigError, ValidationError) as err:
        print(f"trainer-service: invalid configuration: {err}", file=sys.stderr)
        return 2
    try:
        if args.replay:
            print(results_table(replay(config, args.replay, mapping_from_args(args))))
            return 0
        return run(config)
    except (SigningKeyError, ValueError, OSError, DatasetError) as err:
        print(f"trainer-service: {err}", file=sys.stderr)
        return 2


def _rotate_key(old: Path, new: Path, out: Path) -> int:
    try:
        link = sign_rotation(load_private_key(old), load_public_key(new))
        with out.open("xb") as f:  # never replace a record an edge may already hold
            f.write(link)
    except (FileExistsError, OSError, ValueError) as err:
        print(f"trainer-service: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {out}: list it in key_rotations, set signing_key to {new.with_suffix('.key')} "
        f"and add {old.with_suffix('.pub')} to trusted_keys"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
