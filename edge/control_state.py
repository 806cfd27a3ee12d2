"""What the edge accepted from the control plane, kept across restarts: the highest
announcement activation it acted on per channel, and the trainer key rotations it accepted.

Without the first, a restarted edge would take a replayed older (still signed, unexpired)
announcement; without the second it would forget a rotated key and trust a retired one
again. ``control.json`` in the cache directory, replaced atomically::

    {"v": 1, "activations": {"site-a": 17}, "rotations": ["<base64 of a signed rotation>"]}

An unreadable file is a loud warning and a fresh start (the signatures still hold; only
the replay protection across that restart is lost), never a refusal to run.
"""

from __future__ import annotations

import base64
import binascii
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import orjson

from common.atomicfile import replace_file

_log = logging.getLogger("rangeteach.edge.control_state")

CONTROL_FILE = "control.json"
_FORMAT = 1
_MAX_BYTES = 64 * 1024


@dataclass
class ControlState:
    """The edge's control-plane memory (module docstring); ``save`` after each change."""

    path: Path
    activations: dict[str, int] = field(default_factory=dict)
    rotations: list[bytes] = field(default_factory=list)

    @classmethod
    def load(cls, directory: Path) -> ControlState:
        path = Path(directory) / CONTROL_FILE
        if not path.exists():
            return cls(path)
        try:
            activations, rotations = _parse(path.read_bytes())
        except (OSError, ValueError) as err:
            _log.warning("%s unreadable (%s): starting without its replay protection", path, err)
            return cls(path)
        return cls(path, activations, rotations)

    def accept_activation(self, channel: str, activation: int) -> bool:
        """Whether ``activation`` is not older than what was acted on; remembers it."""
        if activation < self.activations.get(channel, -1):
            return False
        if activation != self.activations.get(channel):
            self.activations[channel] = activation
            self.save()
        return True

    def set_rotations(self, rotations: Sequence[bytes]) -> None:
        if list(rotations) != self.rotations:
            self.rotations = list(rotations)
            self.save()

    def save(self) -> None:
        data = {
            "v": _FORMAT,
            "activations": self.activations,
            "rotations": [base64.b64encode(r).decode("ascii") for r in self.rotations],
        }
        try:
            replace_file(self.path, orjson.dumps(data))
        except OSError as err:  # a full disk must not stop the edge following its channel
            _log.error("cannot save %s: %s", self.path, err)


def _parse(data: bytes) -> tuple[dict[str, int], list[bytes]]:
    if len(data) > _MAX_BYTES:
        raise ValueError(f"{len(data)} bytes")
    obj = orjson.loads(data)
    if not isinstance(obj, dict) or obj.get("v") != _FORMAT:
        raise ValueError(f"not format {_FORMAT}")
    activations = obj.get("activations")
    rotations = obj.get("rotations")
    if not isinstance(activations, dict) or not isinstance(rotations, list):
        raise ValueError("activations or rotations missing")
    if not all(
        isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
        for k, v in activations.items()
    ):
        raise ValueError("activations must map channels to integers")
    try:
        links = [base64.b64decode(r, validate=True) for r in rotations]
    except (binascii.Error, TypeError, ValueError) as err:
        raise ValueError(f"rotations: {err}") from None
    return dict(activations), links
