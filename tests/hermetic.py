"""Hermetic Zenoh for tests: real sessions on 127.0.0.1, no scouting, free ports.

Test modules import these directly (``from tests.hermetic import free_port, wait_until``);
the fixtures built from them are in ``conftest.py``.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from common.wire.bus import Mode, ZenohSettings

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def hermetic(
    mode: Mode = "peer", *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()
) -> ZenohSettings:
    """Settings that reach only the given endpoints: no multicast, gossip or shared memory."""
    return ZenohSettings.model_validate(
        {
            "mode": mode,
            "listen": listen,
            "connect": connect,
            "multicast_scouting": False,
            "gossip_scouting": False,
            "shared_memory": False,
        }
    )


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` every 10 ms until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)


@dataclass(frozen=True)
class ZenohLink:
    """Two peers: ``listener`` listens on a free loopback port, ``connector`` connects to it."""

    listener: ZenohSettings
    connector: ZenohSettings


@dataclass(frozen=True)
class ZenohRouter:
    """A Python session in router mode and two clients that reach each other only through it."""

    router: ZenohSettings
    clients: tuple[ZenohSettings, ZenohSettings]
