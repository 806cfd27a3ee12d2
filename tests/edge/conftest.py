"""Fixtures of the edge tests: signing keys, and a stub trainer on the link's listener."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from common.wire import bus
from common.wire.signing import load_private_key, write_keypair
from tests.edge.stub_trainer import Keys, StubTrainer
from tests.hermetic import ZenohLink


@pytest.fixture(scope="module")
def signing_keys(tmp_path_factory: pytest.TempPathFactory) -> Keys:
    directory = tmp_path_factory.mktemp("keys")
    trainer_key, trainer_pub = write_keypair(directory, "trainer")
    rogue_key, _ = write_keypair(directory, "rogue")
    return Keys(load_private_key(trainer_key), load_private_key(rogue_key), trainer_pub)


@pytest.fixture
def trainer(zenoh_link: ZenohLink, signing_keys: Keys) -> Iterator[StubTrainer]:
    with zenoh.open(bus.zenoh_config(zenoh_link.listener)) as session:
        test_trainer = StubTrainer(session, signing_keys.trainer)
        yield test_trainer
        test_trainer.close()
