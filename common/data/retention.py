"""How long finished files stay: the oldest go first once a directory's files are too many
bytes or too old. The spool, the services' logs and the edge's logs are pruned this way;
the file being written is never a candidate (its caller leaves it out).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

_log = logging.getLogger(__name__)
GIB = 1 << 30


class RetentionConfig(BaseModel):
    """Limits of one kind of file; None: no limit of that kind."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_bytes: int | None = Field(default=20 * GIB, ge=1, description="all finished files")
    max_age_s: float | None = Field(default=30 * 86400.0, gt=0.0, description="by mtime")


@dataclass(frozen=True)
class FileStat:
    path: Path
    size: int
    mtime: float


def expired(files: Iterable[FileStat], config: RetentionConfig, now: float) -> list[FileStat]:
    """The files to remove, oldest first: every one older than ``max_age_s``, then the
    oldest until the rest fit in ``max_bytes``."""
    by_age = sorted(files, key=lambda f: f.mtime)
    keep_from = 0
    if config.max_age_s is not None:
        while keep_from < len(by_age) and now - by_age[keep_from].mtime > config.max_age_s:
            keep_from += 1
    if config.max_bytes is not None:
        total = sum(f.size for f in by_age[keep_from:])
        while keep_from < len(by_age) and total > config.max_bytes:
            total -= by_age[keep_from].size
            keep_from += 1
    return by_age[:keep_from]


def stat_files(paths: Iterable[Path]) -> list[FileStat]:
    """The files of ``paths`` that still exist, with their sizes and mtimes."""
    found = []
    for path in paths:
        try:
            st = os.stat(path)
        except FileNotFoundError:
            continue
        found.append(FileStat(Path(path), st.st_size, st.st_mtime))
    return found


def prune_segments(
    directory: Path, writing: Path | None, config: RetentionConfig, what: str
) -> list[Path]:
    """Remove the oldest MCAP segments of a log ``directory`` beyond ``config``'s limits,
    never ``writing`` (the one open); the paths removed."""
    segments = [p for p in directory.glob("*.mcap*") if p != writing]
    return remove(expired(stat_files(segments), config, time.time()), what)


def remove(files: Iterable[FileStat], what: str) -> list[Path]:
    """Delete ``files`` (logged); the paths removed. A file that cannot be removed is
    logged and left, to be tried again next time."""
    removed = []
    for f in files:
        try:
            f.path.unlink()
        except FileNotFoundError:
            continue
        except OSError as err:
            _log.error("%s: cannot remove %s: %s", what, f.path, err)
            continue
        removed.append(f.path)
    if removed:
        _log.warning("%s: removed %d old files (retention): %s ...", what, len(removed), removed[0])
    return removed
