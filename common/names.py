"""The one rule for names: robots, cameras, boots, channels, trainers, keys, log prefixes.

A name is 1-64 characters of ``[A-Za-z0-9_.-]``, not ``.`` or ``..``. Names become Zenoh key
chunks (``common.wire.keys``) and file names, so a name can never widen a subscription,
address another robot's keys or leave its folder.
"""

from __future__ import annotations

import re

_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_name(name: str, what: str) -> str:
    """``name`` if it is a valid key chunk ([A-Za-z0-9_.-], 1-64 chars), else ValueError.

    Wildcards (``*``, ``$``), separators (``/``) and spaces are refused, so a name can never
    widen a subscription or address another robot's keys.
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in (".", ".."):
        raise ValueError(f"invalid {what} name {name!r}: use 1-64 of [A-Za-z0-9_.-]")
    return name
