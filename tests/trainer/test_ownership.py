"""Many trainers, one fleet (``trainer.ownership``): each channel is served by the trainer
whose config lists it, shown on the bus by its token and its announcements; a trainer
refuses a channel another live trainer serves; two that claim one at once settle it by
name; a restarted trainer serves its channels again from its disk.

Real Zenoh sessions on 127.0.0.1 meeting through router-mode sessions (the fleet's
topology), in-process trainers that never train.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import orjson
import pytest
import zenoh

from common.data.mcaplog import iter_messages
from common.data.runlog import TOPIC_EVENTS
from common.perception.weights import read_manifest
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.bus import ZenohSettings
from common.wire.messages import (
    Announce,
    Keyframe,
    RegistryReply,
    RegistryRequest,
    SignedMessage,
    WeightsBundle,
)
from common.wire.registry_client import RegistryQueryError, query_registry
from common.wire.signing import write_keypair
from tests.hermetic import ZenohRouter, endpoint, free_port, hermetic, wait_until
from trainer.gate import GateConfig
from trainer.ownership import (
    ChannelConflictError,
    ChannelOwnership,
    owners_of,
    refused_at_start,
)
from trainer.registry import DataWindow
from trainer.rounds import RoundConfig
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
FRAMES = 24  # a round's worth
# Publish whatever the steps did: the gate is tests/trainer/test_gate.py's.
LENIENT = GateConfig(
    guard_s=0.0, min_frames=4, min_people=1, block_s=0.2, tolerance=1.0, margin=1.0
)
NO_ROUNDS = RoundConfig(min_new_frames=10**6, min_frames=10**6)
WAIT_S = 30.0  # generous: a shared CI box


def trainer_config(
    data_dir: Path, name: str, channels: tuple[str, ...], link: ZenohSettings
) -> TrainerServiceConfig:
    key = data_dir / "keys" / "trainer.key"
    if not key.exists():
        write_keypair(data_dir / "keys", "trainer")
    return TrainerServiceConfig(
        name=name,
        channels=channels,
        data_dir=data_dir,
        signing_key=key,
        init_model=INIT_MODEL,
        zenoh=link,
        rounds=NO_ROUNDS,
        device="cpu",
        announce_interval_s=0.3,
    )


class Heard:
    """Every announcement the operator's session hears, as (channel, trainer, activation)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self._seen: list[Announce] = []
        session.declare_subscriber(keys.ALL_ANNOUNCES, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        announce = Announce.decode(SignedMessage.decode(sample.payload.to_bytes()).body)
        with self._lock:
            self._seen.append(announce)

    def trainers(self, channel: str) -> set[str]:
        with self._lock:
            return {a.trainer for a in self._seen if a.channel == channel}

    def clear(self) -> None:
        with self._lock:
            self._seen.clear()

    def latest(self, channel: str) -> Announce | None:
        with self._lock:
            return next((a for a in reversed(self._seen) if a.channel == channel), None)


def owner_tokens(session: zenoh.Session) -> set[str]:
    replies = session.liveliness().get(keys.ALL_CHANNEL_OWNERS, timeout=5.0)
    return {str(r.ok.key_expr) for r in replies if r.ok is not None}


def weights_replies(session: zenoh.Session, channel: str) -> list[zenoh.Reply]:
    """The replies to a get of version 1's weights, asked again while the only reply is a
    timeout, until WAIT_S passes."""
    deadline = time.monotonic() + WAIT_S
    while True:
        replies = list(session.get(keys.model_weights(channel, 1), timeout=5.0))
        timed_out = all(
            r.err is not None and r.err.payload.to_bytes() == b"Timeout" for r in replies
        )
        if not (replies and timed_out) or time.monotonic() >= deadline:
            return replies


def listing_by(session: zenoh.Session, channel: str) -> str | None:
    """The trainer that answered ``list`` on ``channel`` (None: no answer, or two)."""
    try:
        return query_registry(session, channel, RegistryRequest(op="list"), 5.0).trainer
    except RegistryQueryError:
        return None


@pytest.fixture
def fleet(zenoh_router: ZenohRouter) -> Iterator[tuple[ExitStack, ZenohSettings]]:
    """A router, and client settings that reach it."""
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(bus.zenoh_config(zenoh_router.router)))
        yield stack, zenoh_router.clients[0]


# ---------------------------------------------------------------- the rules alone


def test_tokens_name_owners_and_a_channel_another_trainer_holds_is_refused() -> None:
    tokens = [keys.channel_owner("a", "t2"), keys.channel_owner("a", "t0"), "rt/alive/x"]
    owners, garbage = owners_of([*tokens, keys.channel_owner("b", "t1")])
    assert owners == {"a": {"t0", "t2"}, "b": {"t1"}} and garbage == ["rt/alive/x"]
    # Our own name is our own token (a previous run's, not yet seen gone): no conflict.
    assert refused_at_start(("a", "b", "c"), "t1", owners) == {"a": "t0"}


def test_the_smaller_name_keeps_a_channel_both_claimed() -> None:
    small, large = ChannelOwnership("t1", ("a", "b"), {}), ChannelOwnership("t2", ("a",), {})
    assert small.claimed("a", "t2") == "keep" and small.served() == ("a", "b")
    assert large.claimed("a", "t1") == "yield" and large.served() == ()
    assert large.refused() == {"a": "t1"} and "served by live trainer t1" in large.problems()[0]
    assert large.claimed("a", "t1") == "ignore"  # yielded already
    assert small.claimed("c", "t0") == "ignore"  # not served here
    assert small.claimed("a", "t1") == "ignore"  # our own


# ---------------------------------------------------------------- trainers on the bus


def test_two_trainers_meet_through_a_router_and_each_serves_only_its_own_channels(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings]
) -> None:
    stack, link = fleet
    t1 = stack.enter_context(TrainerService(trainer_config(tmp_path / "t1", "t1", ("a",), link)))
    t2 = stack.enter_context(TrainerService(trainer_config(tmp_path / "t2", "t2", ("b",), link)))
    operator = stack.enter_context(bus.open_session(link))
    heard = Heard(operator)
    # The assignment is on the bus: one token per channel, and the owner in each announcement.
    expected = {keys.channel_owner("a", "t1"), keys.channel_owner("b", "t2")}
    assert wait_until(lambda: owner_tokens(operator) == expected, WAIT_S)
    assert wait_until(lambda: heard.trainers("a") == {"t1"} and heard.trainers("b") == {"t2"})
    # Each channel's registry is answered by its owner alone (no error from the other).
    assert wait_until(lambda: listing_by(operator, "a") == "t1", WAIT_S)
    assert listing_by(operator, "b") == "t2"
    # An edge of each channel gets its weights from its owner only (asking again, as an
    # edge does, where a loaded box let a first ask time out).
    for channel, owner in (("a", t1), ("b", t2)):
        replies = weights_replies(operator, channel)
        assert len(replies) == 1 and replies[0].ok is not None
        bundle = WeightsBundle.decode(replies[0].ok.payload.to_bytes())
        assert bundle.manifest == owner.registry.channel(channel).files(1).manifest_bytes
    assert t1.health() == [] and t2.health() == []
    assert heard.trainers("a") == {"t1"} and heard.trainers("b") == {"t2"}


def test_a_trainer_refuses_a_channel_another_live_trainer_serves(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings]
) -> None:
    stack, link = fleet
    t1 = stack.enter_context(TrainerService(trainer_config(tmp_path / "t1", "t1", ("ward",), link)))
    operator = stack.enter_context(bus.open_session(link))
    assert wait_until(lambda: keys.channel_owner("ward", "t1") in owner_tokens(operator), WAIT_S)
    # t0 would win a tie-break, but t1 was there first: t0 refuses ward, serves lobby.
    config = trainer_config(tmp_path / "t0", "t0", ("ward", "lobby"), link)
    t0 = stack.enter_context(TrainerService(config))
    assert t0.served_channels == ("lobby",) and t0.refused_channels == {"ward": "t1"}
    assert not (config.registry_dir / "ward").exists()  # not even seeded
    assert any("channel ward is served by live trainer t1" in p for p in t0.health())
    assert t0.drops.counts()["channel_owned_elsewhere"] == 1
    heard = Heard(operator)
    assert wait_until(lambda: listing_by(operator, "lobby") == "t0", WAIT_S)
    assert listing_by(operator, "ward") == "t1"  # one answer, the owner's
    assert wait_until(lambda: heard.trainers("ward") == {"t1"} and bool(heard.trainers("lobby")))
    assert owner_tokens(operator) == {
        keys.channel_owner("ward", "t1"),
        keys.channel_owner("lobby", "t0"),
    }
    assert t1.served_channels == ("ward",) and t1.health() == []
    # A trainer left with no channel of its own does not start (trainer-service: exit 2).
    alone = TrainerService(trainer_config(tmp_path / "t3", "t3", ("ward",), link))
    with pytest.raises(ChannelConflictError, match=r"no channel to serve.*ward.*t1"):
        alone.start()
    assert listing_by(operator, "ward") == "t1"


def test_two_trainers_that_claimed_a_channel_at_once_leave_it_to_the_smaller_name(
    tmp_path: Path,
) -> None:
    """Each starts behind its own router, seeing nobody (a partition, or a simultaneous
    start); once a third router joins the two, each hears the other's token."""
    ports = [endpoint(free_port()) for _ in range(2)]
    with ExitStack() as stack:
        for port in ports:
            stack.enter_context(zenoh.open(bus.zenoh_config(hermetic("router", listen=(port,)))))
        links = [hermetic("client", connect=(port,)) for port in ports]
        t2 = stack.enter_context(
            TrainerService(trainer_config(tmp_path / "t2", "t2", ("ward", "lobby"), links[0]))
        )
        t1 = stack.enter_context(
            TrainerService(trainer_config(tmp_path / "t1", "t1", ("ward",), links[1]))
        )
        assert t1.served_channels == ("ward",) and t2.served_channels == ("ward", "lobby")
        bridge = hermetic("router", listen=(endpoint(free_port()),), connect=tuple(ports))
        stack.enter_context(zenoh.open(bus.zenoh_config(bridge)))
        assert wait_until(lambda: t2.served_channels == ("lobby",), WAIT_S), t2.drops.counts()
        assert t2.refused_channels == {"ward": "t1"}
        assert set(t2.stats()["other_lidar"]) == {"lobby"}  # ward's keyframes count no more
        assert any("channel ward is served by live trainer t1" in p for p in t2.health())
        assert wait_until(lambda: "channel_claimed_elsewhere" in t1.drops.counts(), WAIT_S)
        assert t1.served_channels == ("ward",) and t1.health() == []
        # From either side, ward is t1's alone now: its token, its announcements, its answers.
        operator = stack.enter_context(bus.open_session(links[0]))
        heard = Heard(operator)
        assert wait_until(lambda: listing_by(operator, "ward") == "t1", WAIT_S)
        assert keys.channel_owner("ward", "t2") not in owner_tokens(operator)
        assert wait_until(lambda: heard.latest("ward") is not None)
        heard.clear()
        assert wait_until(
            lambda: heard.latest("ward") is not None and bool(heard.trainers("lobby"))
        )
        assert heard.trainers("ward") == {"t1"}


def test_a_trainer_that_yields_a_channel_mid_round_ends_the_round_and_publishes_nothing(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings]
) -> None:
    stack, link = fleet
    endless = RoundConfig(
        min_new_frames=FRAMES, min_frames=FRAMES, passes=10_000, batch_size=4, gate=LENIENT
    )
    config = trainer_config(tmp_path / "t1", "t1", ("ward", "lobby"), link).model_copy(
        update={
            "rounds": endless,
            "unsigned_robots": ("*",),
            "truth_robots": ("r1",),
            "channel_robots": {"lobby": ("r2",)},  # lobby gets no round here
        }
    )
    t1 = stack.enter_context(TrainerService(config))
    ward = t1.registry.channel("ward")
    robot = stack.enter_context(bus.open_session(link))
    preset = drow_like()
    frames = simulate_frames(preset, seed=5, seconds=6.0)[::3][:FRAMES]
    for seq, frame in enumerate(frames):
        keyframe = Keyframe("r1", "boot1", seq, preset.rig, frame)
        bus.put(robot, keys.robot_frames("r1"), keyframe.encode(), Keyframe.ENCODING, bulk=True)
    assert wait_until(lambda: t1.round_channel == "ward", WAIT_S), t1.stats()
    # A trainer of a smaller name claims ward (it started behind a partition): t1 yields.
    claim = robot.liveliness().declare_token(keys.channel_owner("ward", "t0"))
    assert wait_until(lambda: t1.served_channels == ("lobby",), WAIT_S)
    assert wait_until(lambda: t1.round_channel is None, WAIT_S)  # not 10,000 passes later
    assert t1.results == [] and ward.versions() == [1]
    assert not t1.died.is_set()  # its rounds go on, for lobby
    claim.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
    t1.stop()
    events = [
        orjson.loads(m.data)
        for path in config.log_dir.glob("*.mcap")
        for m in iter_messages(path, [TOPIC_EVENTS])
    ]
    abandoned = [e["payload"] for e in events if e["kind"] == "round_abandoned"]
    assert abandoned == [{"channel": "ward", "reason": "channel yielded"}]


def test_a_restarted_trainer_serves_its_channels_again_from_its_disk(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings]
) -> None:
    stack, link = fleet
    config = trainer_config(tmp_path / "t1", "t1", ("ward", "lobby"), link)
    operator = stack.enter_context(bus.open_session(link))
    with TrainerService(config) as first:
        registry = first.registry.channel("ward")
        manifest = read_manifest(registry.version_dir(1)).model_copy(update={"parent": "1"})
        registry.add_version(registry.version_dir(1), manifest, DataWindow(robots=("r1",)))
        registry.rollback(2, by="alice", reason="checking")
        before = first.registry.announce("ward")
    # Its previous run's token, still up (a process killed where Zenoh has not seen it go):
    # our own name, so no conflict.
    lingering = stack.enter_context(bus.open_session(link))
    token = lingering.liveliness().declare_token(keys.channel_owner("ward", "t1"))
    assert wait_until(lambda: keys.channel_owner("ward", "t1") in owner_tokens(operator), WAIT_S)
    heard = Heard(operator)
    with TrainerService(config) as again:
        assert again.served_channels == ("ward", "lobby") and again.health() == []
        assert wait_until(lambda: heard.latest("ward") is not None, WAIT_S)
        announce = heard.latest("ward")
        assert announce is not None
        assert (announce.trainer, announce.active, announce.activation) == (
            "t1",
            2,
            before.activation,
        )
        reply = query_registry(operator, "ward", RegistryRequest(op="list"), 5.0)
        assert (reply.trainer, reply.active, [v.version for v in reply.versions]) == (
            "t1",
            2,
            [1, 2],
        )
    token.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10


def test_the_operator_hears_of_two_trainers_answering_for_one_channel(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings]
) -> None:
    """A trainer of before ownership answers every channel: the client names both."""
    stack, link = fleet
    stack.enter_context(TrainerService(trainer_config(tmp_path / "t1", "t1", ("ward",), link)))
    older = stack.enter_context(bus.open_session(link))
    old_reply = RegistryReply("ward", 7, {}, [])  # no trainer: before RegistryReply 4

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(keys.model_registry("ward"), old_reply.encode())

    queryable = older.declare_queryable(keys.ALL_REGISTRIES, answer)
    operator = stack.enter_context(bus.open_session(link))
    request = RegistryRequest(op="list")
    with pytest.raises(RegistryQueryError, match="2 trainers answered") as raised:
        assert wait_until(lambda: listing_by(operator, "ward") is None, WAIT_S)
        query_registry(operator, "ward", request, 5.0)
    assert "t1: active version 1" in str(raised.value)
    assert "a trainer of before RegistryReply 4: active version 7" in str(raised.value)
    queryable.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
