"""A channel's canary set: recordings an operator registers to validate every round on.

They live as MCAP datasets (``rangeteach record``, a converted bag, a recorded robot) in
``canary/`` of the channel's registry directory, so that they travel with the registry's
backups. They never train anything. Every round loads them afresh: a file added, removed or
replaced takes effect at the next round without a restart.
"""

from __future__ import annotations

import logging
from pathlib import Path

from common.atomicfile import replace_file
from trainer.dataset import Recording, load_recording

_log = logging.getLogger(__name__)

CANARY_DIR = "canary"
SUFFIX = ".mcap"


def canary_dir(channel_dir: Path) -> Path:
    return Path(channel_dir) / CANARY_DIR


def load_canary(channel_dir: Path) -> list[Recording]:
    """The channel's canary recordings; one that does not load is left out and logged (a
    file an operator broke must not stop every round)."""
    found = []
    for path in sorted(canary_dir(channel_dir).glob(f"*{SUFFIX}")):
        try:
            found.append(load_recording(path))
        except Exception as err:
            _log.warning("canary %s left out: %s", path, err)
    return found


def add_canary(channel_dir: Path, recording: Path) -> tuple[Path, Recording]:
    """Copy a recording into the canary set after checking it loads and has frames."""
    loaded = load_recording(recording)
    if not loaded.frames:
        raise ValueError(f"{recording} has no frames (scans paired with camera boxes or truth)")
    target = canary_dir(channel_dir) / Path(recording).with_suffix(SUFFIX).name
    if target.exists():
        raise FileExistsError(f"{target} is already in the canary set: remove it first")
    target.parent.mkdir(parents=True, exist_ok=True)
    replace_file(target, Path(recording).read_bytes())  # a round never sees half a file
    return target, loaded


def remove_canary(channel_dir: Path, name: str) -> Path:
    """Remove one recording from the canary set by file name."""
    target = canary_dir(channel_dir) / Path(name).with_suffix(SUFFIX).name
    if not target.is_file():
        have = sorted(p.name for p in canary_dir(channel_dir).glob(f"*{SUFFIX}"))
        raise FileNotFoundError(f"no canary {target.name} (have {have})")
    target.unlink()
    return target
