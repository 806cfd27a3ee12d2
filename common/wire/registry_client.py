"""The operator's registry client: one Zenoh query to the trainer that serves a channel.

A request goes to ``rt/models/{channel}/registry`` (``common.wire.keys``) and is answered
with the channel's whole state (``RegistryReply``) or a clear error (``RegistryError``). A
rollback or pin is a new audited activation on the trainer; the edges follow its
announcement. ``rangeteach models list|show|rollback|pin|unpin|promote|halt``
(``common.wire.cli``) and the demo's operator ask through it.
"""

from __future__ import annotations

import zenoh

from common.wire.keys import model_registry
from common.wire.messages import MessageError, RegistryError, RegistryReply, RegistryRequest


class RegistryQueryError(ValueError):
    """The registry refused a request, or no trainer answered it."""


def query_registry(
    session: zenoh.Session, channel: str, request: RegistryRequest, timeout_s: float
) -> RegistryReply:
    """Send ``request`` to the trainer serving ``channel``; its reply, or RegistryQueryError."""
    key = model_registry(channel)
    replies = list(session.get(f"{key}?{request.to_parameters()}", timeout=timeout_s))
    if not replies:
        raise RegistryQueryError(f"no trainer answered on {key} within {timeout_s:g} s")
    ok, err = replies[0].ok, replies[0].err
    if ok is None:
        text = "empty error reply" if err is None else _error_text(err.payload.to_bytes())
        raise RegistryQueryError(f"{key}: {text}")
    try:
        return RegistryReply.decode(ok.payload.to_bytes())
    except MessageError as bad:
        raise RegistryQueryError(f"{key}: unreadable reply: {bad}") from bad


def _error_text(payload: bytes) -> str:
    try:
        return RegistryError.decode(payload).error
    except MessageError:
        return payload.decode("utf-8", errors="replace")
