"""Disk faults at the OS boundary, for tests of what a service does when its disk fails.

A small filesystem to fill needs root, so the faults come from the two calls every
durable write of this project ends in:

- ``FailingFsync`` (the ``failing_fsync`` fixture of ``tests/conftest.py`` puts one in place of
  ``os.fsync`` for a test): ``os.fsync`` of a file under one directory fails (EIO, as a dying disk
  reports a write-back it could not do; or ENOSPC) while it is on. Every other file syncs.
- ``file_size_limit``: the kernel itself refuses every write that would grow a file of this
  process past a size (RLIMIT_FSIZE: EFBIG; Python ignores the SIGXFSZ that comes with it),
  a full disk as a writer sees it. It holds for every file of the process, so keep the
  block to the writes under test.
"""

from __future__ import annotations

import os
import resource
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


class FailingFsync:
    """``os.fsync`` fails with ``error`` for files under ``directory`` while ``on``;
    ``failed`` names each file whose fsync failed (a set: the same file may fail often)."""

    def __init__(self, directory: Path, fsync: Callable[[int], None], error: int) -> None:
        self.directory = Path(directory).resolve()
        self.error = error
        self.on = False
        self._fsync = fsync
        self._lock = threading.Lock()
        self._failed: list[Path] = []

    @property
    def failed(self) -> set[Path]:
        with self._lock:
            return set(self._failed)

    @property
    def failures(self) -> int:
        with self._lock:
            return len(self._failed)

    def __call__(self, fd: int) -> None:
        path = Path(os.readlink(f"/proc/self/fd/{fd}"))
        if self.on and path.is_relative_to(self.directory):
            with self._lock:
                self._failed.append(path)
            raise OSError(self.error, os.strerror(self.error), str(path))
        self._fsync(fd)


@contextmanager
def file_size_limit(size: int) -> Iterator[None]:
    """Writes that would grow any file of this process past ``size`` bytes fail (EFBIG)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
