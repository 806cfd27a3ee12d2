"""Fixtures shared by every room's tests: Zenoh peers that reach only each other."""

from __future__ import annotations

import pytest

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
