"""The edge's local model cache: the last few verified versions and the committed one.

Layout under the cache directory::

    versions/v{version}-{sha256[:16]}/{manifest.json, model.safetensors}
                                      {model.onnx, onnx.json}  where the bundle carried it
    committed.json     {"v": 1, "version": k, "sha256": "..."}: what to start from

A version is stored only after it was verified and is written to a temporary sibling that
is renamed into place, so a directory under ``versions/`` is always whole. ``committed.json``
is replaced atomically after a version ran its first scan, so a restart without the trainer
starts from the last version that really worked. Only ``keep`` versions stay (the most
recently used ones, the committed one always among them).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from common.atomicfile import remove_leftovers, replace_file
from common.perception.weights import MANIFEST_FILE, WEIGHTS_FILE, WeightsError, read_manifest

_log = logging.getLogger("rangeteach.edge.cache")

COMMITTED_FILE = "committed.json"
VERSIONS_DIR = "versions"
_TMP_PREFIX = ".incoming-"
_POINTER_VERSION = 1


@dataclass(frozen=True)
class CachedVersion:
    """A whole, once-verified model directory of one registry version."""

    version: int
    sha256: str
    directory: Path


class ModelCache:
    """Versions on local disk; one writer (the agent's model follower) at a time."""

    def __init__(self, directory: Path, keep: int = 3) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(directory)
        self.keep = keep
        self._versions = self.directory / VERSIONS_DIR
        self._versions.mkdir(parents=True, exist_ok=True)
        for leftover in self._versions.glob(f"{_TMP_PREFIX}*"):
            shutil.rmtree(leftover, ignore_errors=True)  # a store cut short by a crash
        remove_leftovers(self.directory / COMMITTED_FILE)  # a commit cut short by one

    def get(self, version: int, sha256: str) -> CachedVersion | None:
        """The cached directory of (version, sha256), if present and its manifest agrees."""
        directory = self._path(version, sha256)
        try:
            manifest = read_manifest(directory)
        except (OSError, WeightsError):
            return None
        if manifest.sha256 != sha256:
            return None
        return CachedVersion(version, sha256, directory)

    def store(
        self,
        version: int,
        sha256: str,
        manifest: bytes,
        weights: bytes,
        extra: Mapping[str, bytes] | None = None,
    ) -> CachedVersion:
        """Write a verified model's files (``extra``: more of them by name, e.g. its ONNX
        file) as one atomic directory (idempotent)."""
        known = self.get(version, sha256)
        if known is not None:
            self._touch(known.directory)
            return known
        final = self._path(version, sha256)
        tmp = Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{final.name}-", dir=self._versions))
        try:
            _write_synced(tmp / WEIGHTS_FILE, weights)
            for name, data in (extra or {}).items():
                _write_synced(tmp / name, data)
            _write_synced(tmp / MANIFEST_FILE, manifest)
            if final.exists():  # a broken leftover of the same name: replace it
                shutil.rmtree(final)
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fsync_directory(self._versions)
        return CachedVersion(version, sha256, final)

    def commit(self, entry: CachedVersion) -> None:
        """Start from ``entry`` from now on, then forget all but the ``keep`` newest."""
        pointer = {"v": _POINTER_VERSION, "version": entry.version, "sha256": entry.sha256}
        replace_file(self.directory / COMMITTED_FILE, json.dumps(pointer).encode())
        self._touch(entry.directory)
        self.prune()

    def committed(self) -> CachedVersion | None:
        """The committed version, or None (nothing committed, or its files are gone)."""
        path = self.directory / COMMITTED_FILE
        try:
            pointer = json.loads(path.read_bytes())
            version, sha256 = pointer["version"], pointer["sha256"]
            if pointer.get("v") != _POINTER_VERSION:
                raise ValueError(f"pointer version {pointer.get('v')!r}")
            if not isinstance(version, int) or not isinstance(sha256, str):
                raise ValueError("version must be an int and sha256 a string")
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as err:
            _log.warning("ignoring unreadable %s: %s", path, err)
            return None
        entry = self.get(version, sha256)
        if entry is None:
            _log.warning("committed version %d (%s) is not in the cache", version, sha256[:12])
        return entry

    def versions(self) -> list[CachedVersion]:
        """Cached versions, most recently used first."""
        entries = [e for e in map(self._entry, self._versions.iterdir()) if e is not None]
        return sorted(
            entries, key=lambda e: (e.directory.stat().st_mtime_ns, e.version), reverse=True
        )

    def discard(self, entry: CachedVersion) -> None:
        """Remove a version that turned out unusable (never the committed one)."""
        committed = self.committed()
        if committed is not None and committed.directory == entry.directory:
            return
        shutil.rmtree(entry.directory, ignore_errors=True)

    def remove_damaged(self, entry: CachedVersion) -> None:
        """Remove a version whose files no longer verify, even the committed one: its
        pointer then names nothing (``committed`` is None) until the version is stored again."""
        _log.warning("cache: removing damaged version %d (%s)", entry.version, entry.sha256[:12])
        shutil.rmtree(entry.directory, ignore_errors=True)

    def prune(self) -> None:
        committed = self.committed()
        keep = self.versions()[: self.keep]
        if committed is not None and committed not in keep:
            keep = [committed, *keep[: self.keep - 1]]
        for entry in self.versions():
            if entry not in keep:
                _log.info("cache: removing version %d (%s)", entry.version, entry.sha256[:12])
                shutil.rmtree(entry.directory, ignore_errors=True)

    def _path(self, version: int, sha256: str) -> Path:
        return self._versions / f"v{version}-{sha256[:16]}"

    def _entry(self, directory: Path) -> CachedVersion | None:
        name = directory.name
        if name.startswith(_TMP_PREFIX) or not name.startswith("v") or "-" not in name:
            return None
        try:
            version = int(name[1:].split("-", 1)[0])
            manifest = read_manifest(directory)
        except (OSError, ValueError):
            return None
        return CachedVersion(version, manifest.sha256, directory)

    @staticmethod
    def _touch(directory: Path) -> None:
        os.utime(directory)


def _write_synced(path: Path, data: bytes) -> None:
    with path.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
