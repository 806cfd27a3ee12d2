"""The operator's registry client: one Zenoh query to the trainer that serves a channel.

A request goes to ``rt/models/{channel}/registry`` (``common.wire.keys``) and is answered
with the channel's whole state (``RegistryReply``, naming the trainer that answered) or a
clear error (``RegistryError``). Only a channel's owner declares its registry queryable
(``trainer.ownership``), so one trainer answers; every reply is taken (no consolidation),
and more than one is an error that names each replier: two trainers serve the channel, and
each of them ran a change. A rollback or pin is a new audited activation on the trainer;
the edges follow its announcement. ``rangeteach models
list|show|rollback|pin|unpin|promote|halt`` (``common.wire.cli``) and the demo's operator
ask through it.
"""

from __future__ import annotations

import zenoh

from common.wire.keys import model_registry
from common.wire.messages import MessageError, RegistryError, RegistryReply, RegistryRequest


class RegistryQueryError(ValueError):
    """The registry refused a request, no trainer answered it, or more than one did."""


def query_registry(
    session: zenoh.Session, channel: str, request: RegistryRequest, timeout_s: float
) -> RegistryReply:
    """Send ``request`` to the trainer serving ``channel``; its reply, or RegistryQueryError."""
    key = model_registry(channel)
    replies = list(
        session.get(
            f"{key}?{request.to_parameters()}",
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,  # replies share a key: keep each
            timeout=timeout_s,
        )
    )
    if not replies:
        raise RegistryQueryError(f"no trainer answered on {key} within {timeout_s:g} s")
    if len(replies) > 1:
        raise RegistryQueryError(
            f"{key}: {len(replies)} trainers answered ({'; '.join(map(_describe, replies))}): "
            "a channel must be in one trainer's channels, and each of them ran this request"
        )
    return _read(key, replies[0])


def _read(key: str, reply: zenoh.Reply) -> RegistryReply:
    if reply.ok is None:
        text = "empty error reply" if reply.err is None else _error_text(reply)
        raise RegistryQueryError(f"{key}: {text}")
    try:
        return RegistryReply.decode(reply.ok.payload.to_bytes())
    except MessageError as bad:
        raise RegistryQueryError(f"{key}: unreadable reply: {bad}") from bad


def _describe(reply: zenoh.Reply) -> str:
    """One replier, for the operator: its name and what it holds, or its error."""
    if reply.ok is None:
        return f"an error: {_error_text(reply)}"
    try:
        answer = RegistryReply.decode(reply.ok.payload.to_bytes())
    except MessageError:
        return "an unreadable reply"
    trainer = answer.trainer or "a trainer of before RegistryReply 4"
    return f"{trainer}: active version {answer.active}"


def _error_text(reply: zenoh.Reply) -> str:
    """What an error reply says ("" for none)."""
    if reply.err is None:
        return ""
    payload = reply.err.payload.to_bytes()
    try:
        return RegistryError.decode(payload).error
    except MessageError:
        return payload.decode("utf-8", errors="replace")
