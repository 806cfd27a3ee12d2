"""Fixtures shared by every room's tests: Zenoh peers that reach only each other, disk
faults."""

from __future__ import annotations

import errno
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.disk_faults import FailingFsync
from tests.hermetic import ZenohLink, ZenohRouter, endpoint, free_port, hermetic


@pytest.fixture
def zenoh_link() -> ZenohLink:
    port = endpoint(free_port())
    # The connector listens on an ephemeral loopback port, not Zenoh's default of every interface.
    connector = hermetic(listen=(endpoint(0),), connect=(port,))
    return ZenohLink(listener=hermetic(listen=(port,)), connector=connector)


@pytest.fixture
def zenoh_router() -> ZenohRouter:
    port = endpoint(free_port())
    client = hermetic("client", connect=(port,))
    return ZenohRouter(router=hermetic("router", listen=(port,)), clients=(client, client))


@pytest.fixture
def failing_fsync(monkeypatch: pytest.MonkeyPatch) -> Callable[[Path], FailingFsync]:
    """``failing_fsync(directory)``: a FailingFsync (EIO) in place of ``os.fsync`` for the
    test."""

    def install(directory: Path, error: int = errno.EIO) -> FailingFsync:
        fault = FailingFsync(directory, os.fsync, error)
        monkeypatch.setattr(os, "fsync", fault)
        return fault

    return install
