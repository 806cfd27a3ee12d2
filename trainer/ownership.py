"""Which of its configured channels a trainer serves: static config, checked on the bus.

Ownership is the configuration's (``TrainerServiceConfig.channels``); the bus only shows it
and catches a conflict, it never elects anyone. A trainer declares the liveliness token
``rt/alive/channels/{channel}/{trainer}`` (``common.wire.keys.channel_owner``) for each
channel it serves, and declares that channel's announce, weights and registry queryables
only then, so a query reaches the owner and nobody else.

- At start it asks for the tokens up (a liveliness get): a channel whose token another
  live trainer holds is **refused** (not served, not seeded, a health problem). No channel
  left to serve is a failed start (``ChannelConflictError``, exit 2: a restart repeats it).
- Two trainers that start together both see nobody. Each then hears the other's token
  (a liveliness subscriber) and a fixed rule settles it: the lexically smaller trainer name
  keeps the channel, the other **yields** it (stops serving it, ends a round of it at the
  next step without publishing, a health problem). This is a tie-break of an operator's
  mistake (one channel in two configs), not an election.
- A token that goes away hands nothing over: the registry lives on its owner's disk, and
  a stand-by taking a channel over would serve another history (a partition would make two
  owners). Failover is a restart of the owner, or an operator moving the channel (and its
  registry directory) to another trainer's config.

A token of this trainer's own name is never a conflict: names are unique in a fleet, so it
is this trainer's own (or its previous run's, until Zenoh sees that run gone).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping, Sequence
from typing import Literal

from common.wire import keys

Claim = Literal["ignore", "keep", "yield"]


class ChannelConflictError(ValueError):
    """None of a trainer's channels is free: each is served by another live trainer."""


def owners_of(token_keys: Iterable[str]) -> tuple[dict[str, set[str]], list[str]]:
    """Channel -> the trainers whose tokens are up, and the keys that are not owner tokens."""
    owners: dict[str, set[str]] = {}
    garbage: list[str] = []
    for key in token_keys:
        try:
            channel, trainer = keys.owner_of_channel_token(key)
        except ValueError:
            garbage.append(key)
            continue
        owners.setdefault(channel, set()).add(trainer)
    return owners, garbage


def keeps(me: str, other: str) -> bool:
    """The tie-break of two trainers serving one channel: the lexically smaller name keeps it."""
    return me < other


def refused_at_start(
    channels: Sequence[str], me: str, owners: Mapping[str, set[str]]
) -> dict[str, str]:
    """Configured channel -> the other live trainer that serves it (the smallest name if
    several); channels not named are free."""
    refused = {}
    for channel in channels:
        others = owners.get(channel, set()) - {me}
        if others:
            refused[channel] = min(others)
    return refused


def conflict_problem(channel: str, other: str) -> str:
    """What health and the log say of a channel this trainer does not serve."""
    return (
        f"channel {channel} is served by live trainer {other}, not here: a channel belongs in "
        "one trainer's channels (remove it from one config and restart that trainer)"
    )


class ChannelOwnership:
    """The channels this trainer serves and those it refused or yielded (thread-safe)."""

    def __init__(self, me: str, channels: Sequence[str], refused: Mapping[str, str]) -> None:
        self.me = me
        self._lock = threading.Lock()
        self._served = tuple(c for c in channels if c not in refused)
        self._refused = dict(refused)

    def served(self) -> tuple[str, ...]:
        with self._lock:
            return self._served

    def serves(self, channel: str) -> bool:
        with self._lock:
            return channel in self._served

    def refused(self) -> dict[str, str]:
        """Channel -> the trainer that serves it instead of this one."""
        with self._lock:
            return dict(self._refused)

    def claimed(self, channel: str, other: str) -> Claim:
        """Another trainer's token for ``channel`` appeared: ``keep`` it (this name wins the
        tie-break), ``yield`` it (no longer served here), or ``ignore`` (ours, or a channel
        not served here)."""
        with self._lock:
            if other == self.me or channel not in self._served:
                return "ignore"
            if keeps(self.me, other):
                return "keep"
            self._served = tuple(c for c in self._served if c != channel)
            self._refused[channel] = other
            return "yield"

    def problems(self) -> list[str]:
        return [conflict_problem(c, other) for c, other in sorted(self.refused().items())]
