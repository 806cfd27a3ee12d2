"""Writing files whole: replacing one so that readers see the old or the new content, never
a mixture, and creating a secret that must not replace anything."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def replace_file(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary sibling, fsync it and rename it over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_leftovers(path: Path) -> list[Path]:
    """Remove the temporaries of ``replace_file(path, ...)`` that a crash left; the removed."""
    found = sorted(Path(path).parent.glob(f".{Path(path).name}.*.tmp"))
    for leftover in found:
        leftover.unlink(missing_ok=True)
    return found


def write_new(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` with ``mode`` from the start (keys: never readable by others, even
    briefly) and fsync it; FileExistsError if anything is there (never followed or replaced)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
