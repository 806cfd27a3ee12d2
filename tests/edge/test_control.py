"""The edge against a hostile control plane, over real Zenoh on 127.0.0.1: forged, unsigned,
expired and replayed announcements, a rogue weights replier, and a trainer key rotation
remembered across a restart."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from common.perception.weights import ScanGeometry
from common.sim.scenarios import budget_robot
from common.wire import bus, keys
from common.wire.control import AuthError, open_signed, sign_announce, sign_rotation
from common.wire.messages import Keyframe, ModelEvent, SignedMessage, WeightsBundle
from common.wire.signing import load_private_key, load_public_key, trust_map, write_keypair
from edge.agent import EdgeAgent
from edge.config import EdgeConfig
from edge.control_state import CONTROL_FILE, ControlState
from edge.main import open_source
from tests.edge.stub_trainer import CHANNEL, ROBOT, Keys, StubTrainer, edge_config
from tests.edge.tiny_models import tiny_model
from tests.hermetic import ZenohLink, wait_until

LIDAR = ScanGeometry.of_lidar(budget_robot().rig.lidar)


@contextmanager
def running(config: EdgeConfig) -> Iterator[EdgeAgent]:
    """An edge agent on its own source and session, closed with them."""
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        yield agent


def runs(agent: EdgeAgent, version: int) -> bool:
    return agent.stats().model_version == version


def dropped(agent: EdgeAgent, cause: str) -> int:
    return agent.stats().drops.get(cause, 0)


def heartbeat_until(
    trainer: StubTrainer, version: int, sha256: str, done: Callable[[], bool]
) -> bool:
    """Announce every half second, as trainer-service's heartbeat does, until ``done``."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        trainer.announce(version, sha256)
        if wait_until(done, 0.5):
            return True
    return False


def test_only_the_trainers_fresh_signed_announcements_steer_the_edge(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    v1, v2 = (tiny_model(v, signing_keys.trainer, geometry=LIDAR) for v in (1, 2))
    trainer.serve(1, v1)
    trainer.serve(2, v2)
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    with running(config) as agent:
        trainer.announce(1, v1.sha256)
        assert wait_until(lambda: runs(agent, 1), 20)
        assert trainer.state is not None
        # A rogue's announcement of v2 with a huge counter: its key is not trusted.
        forged = dataclasses.replace(trainer.state, active=2, sha256=v2.sha256, activation=10**9)
        rogue = sign_announce(forged, signing_keys.rogue).encode()
        trainer.session.put(keys.model_announce(CHANNEL), rogue)
        # The same, unsigned (a bare Announce, as trainers of before signatures sent it).
        trainer.session.put(keys.model_announce(CHANNEL), forged.encode())
        # A genuine announcement, expired (an old one replayed to an edge that lost its state).
        trainer.announce(2, v2.sha256, ttl_s=-1.0)
        assert wait_until(lambda: dropped(agent, "untrusted_announce") >= 1, 10)
        assert wait_until(lambda: dropped(agent, "garbage_announce") >= 1, 10)
        assert wait_until(lambda: dropped(agent, "expired_announce") >= 1, 10)
        assert runs(agent, 1)
        # The real trainer's next announcement is followed: the forged counter left no mark.
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: runs(agent, 2), 20)
    assert [e.kind for e in trainer.events] == ["started", "activated", "activated"]


def test_a_rogue_weights_replier_cannot_get_a_genuine_version_refused(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    v1 = tiny_model(1, signing_keys.trainer, geometry=LIDAR)
    fake = tiny_model(9, signing_keys.rogue, geometry=LIDAR)
    forged = WeightsBundle(fake.manifest, fake.weights).encode()

    def rogue_reply(query: zenoh.Query) -> None:
        with query:
            query.reply(str(query.key_expr), forged)

    # The rogue answers first and alone: its bytes are not v1's, so v1 is fetched again.
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    rogue = trainer.session.declare_queryable(keys.model_weights(CHANNEL, 1), rogue_reply)
    with running(config) as agent:
        trainer.announce(1, v1.sha256)
        assert wait_until(lambda: bool(trainer.events_of("fetch_failed")), 10)
        # Then the trainer serves v1 beside the rogue: the genuine reply wins.
        trainer.serve(1, v1)
        assert heartbeat_until(trainer, 1, v1.sha256, lambda: runs(agent, 1))
        assert dropped(agent, "forged_weights_reply") >= 1
    rogue.undeclare()  # type: ignore[no-untyped-call]
    assert not trainer.events_of("refused")


def test_a_key_rotation_and_the_highest_activation_survive_a_restart(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    new_private, _ = write_keypair(tmp_path / "keys", "trainer-2026")
    new = load_private_key(new_private)
    v1 = tiny_model(1, signing_keys.trainer, geometry=LIDAR)
    v2 = tiny_model(2, new, geometry=LIDAR)  # signed by the new key only
    trainer.serve(1, v1)
    trainer.serve(2, v2)
    config = edge_config(tmp_path, zenoh_link, signing_keys)  # trusts the old key only
    with running(config) as agent:
        trainer.announce(1, v1.sha256)
        assert wait_until(lambda: runs(agent, 1), 20)
        old_announce = trainer.signed_state()
        # The trainer rotates: it signs with the new key and sends the old key's handover.
        trainer.key = new
        trainer.chain = (sign_rotation(signing_keys.trainer, new.public_key()),)
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: runs(agent, 2), 20)

    # Restarted, and the trainer is quiet: the edge still trusts the new key and no more the
    # old one, and remembers the activation it acted on.
    trainer.chain = ()
    with running(config) as agent:
        assert wait_until(lambda: runs(agent, 2), 20)
        trainer.session.put(keys.model_announce(CHANNEL), old_announce)  # the old key's
        assert wait_until(lambda: dropped(agent, "untrusted_announce") >= 1, 10)
        # The new key's, of an activation older than the one acted on: a replay.
        assert trainer.state is not None
        older = dataclasses.replace(
            trainer.state, activation=1, stamp_ns=time.time_ns(), active=1, sha256=v1.sha256
        )
        replay = sign_announce(older, new).encode()
        trainer.session.put(keys.model_announce(CHANNEL), replay)
        assert wait_until(lambda: dropped(agent, "stale_announce") >= 1, 10)
        assert runs(agent, 2)
    assert SignedMessage.decode(old_announce).chain == ()


def test_the_edges_control_memory_survives_a_restart_and_a_corrupt_file(tmp_path: Path) -> None:
    state = ControlState.load(tmp_path)
    assert state.accept_activation("site-a", 4)
    assert not state.accept_activation("site-a", 3)
    state.set_rotations([b"\x00link"])
    again = ControlState.load(tmp_path)
    assert (again.activations, again.rotations) == ({"site-a": 4}, [b"\x00link"])
    assert not again.accept_activation("site-a", 3) and again.accept_activation("site-b", 0)
    (tmp_path / CONTROL_FILE).write_bytes(b"{torn")
    fresh = ControlState.load(tmp_path)
    assert (fresh.activations, fresh.rotations) == ({}, [])


def test_an_edge_with_a_key_signs_its_keyframes_and_events(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    robot_key, robot_pub = write_keypair(tmp_path / "robot", ROBOT)
    trusted = trust_map([load_public_key(robot_pub)])
    raw: list[tuple[str, bytes]] = []
    for key in (keys.robot_frames(ROBOT), keys.robot_events(ROBOT)):
        trainer.session.declare_subscriber(
            key, lambda s: raw.append((str(s.key_expr), s.payload.to_bytes()))
        )
    config = edge_config(tmp_path, zenoh_link, signing_keys, signing_key=robot_key)
    with running(config):
        assert wait_until(lambda: bool(trainer.keyframes) and bool(trainer.events), 20)
    frames = [Keyframe.decode(open_signed(p, trusted)) for k, p in raw if k.endswith("/frames")]
    events = [ModelEvent.decode(open_signed(p, trusted)) for k, p in raw if k.endswith("/events")]
    assert frames and events and {f.robot for f in frames} == {e.robot for e in events} == {ROBOT}
    with pytest.raises(AuthError):  # and only its key's signature holds
        open_signed(raw[0][1], trust_map([signing_keys.rogue.public_key()]))
