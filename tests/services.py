"""Real service processes for the fault tests: a trainer-service's config, a process that is
always reaped, and what a trainer announces."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import orjson
import zenoh

from common.wire import keys
from common.wire.messages import Announce, SignedMessage
from common.wire.signing import write_keypair
from tests.hermetic import endpoint

REPO = Path(__file__).resolve().parents[1]
INIT_MODEL = REPO / "models" / "drow3-drow-like" / "model"


def trainer_yaml(
    data_dir: Path,
    port: int,
    *,
    channel: str,
    robots: tuple[str, ...],
    overrides: Mapping[str, Any] | None = None,
) -> Path:
    """A trainer-service config under ``data_dir``: its own key, listening on ``port``,
    trusting ``robots`` unsigned, rounds off unless ``overrides`` says otherwise."""
    key, _ = write_keypair(data_dir / "keys", "trainer")
    config: dict[str, Any] = {
        "name": "t1",
        "channels": [channel],
        "data_dir": str(data_dir),
        "signing_key": str(key),
        "init_model": str(INIT_MODEL),
        "unsigned_robots": list(robots),
        "device": "cpu",
        "ack_interval_s": 0.05,
        "announce_interval_s": 0.5,
        "rounds": {"min_new_frames": 10**9, "min_frames": 10**9},
        "zenoh": {
            "mode": "peer",
            "listen": [endpoint(port)],
            "multicast_scouting": False,
            "gossip_scouting": False,
        },
    }
    config.update(overrides or {})
    path = data_dir / "trainer.yaml"
    path.write_bytes(orjson.dumps(config))  # JSON is YAML
    return path


@contextmanager
def service_process(
    module: str, config: Path, *, log: Path | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m module --config config``, killed and reaped however the block ends;
    its stderr goes to ``log`` (for a failing test to show), else nowhere."""
    with open(log or "/dev/null", "ab") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", module, "--config", str(config)],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
        try:
            yield process
        finally:
            if process.poll() is None:
                process.kill()
            process.wait(timeout=30)


def announced(session: zenoh.Session, channel: str) -> Announce | None:
    """The channel's state as a trainer answers it now, or None (no trainer answered)."""
    for reply in session.get(keys.model_announce(channel), timeout=1.0):
        if reply.ok is not None:
            return Announce.decode(SignedMessage.decode(reply.ok.payload.to_bytes()).body)
    return None
