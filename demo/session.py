"""The operator's side of Zenoh in the demo: a free port and one-reply queries."""

from __future__ import annotations

import socket

import zenoh


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on now (the trainer will)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def query_one(session: zenoh.Session, selector: str, timeout_s: float) -> tuple[bool, bytes]:
    """The first reply to a get: (True, payload) or (False, error payload).

    TimeoutError when nobody answers, which is what a missing queryable looks like.
    """
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            return True, reply.ok.payload.to_bytes()
        if reply.err is not None:
            return False, reply.err.payload.to_bytes()
    raise TimeoutError(f"no reply to {selector} within {timeout_s:.0f} s")
