"""A mixed fleet on one channel: the channel trains on one LiDAR, counts the frames of the
others, and an edge of another LiDAR refuses its version (real Zenoh on 127.0.0.1, the
simulator as the sensors)."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh

from common.data.mcaplog import iter_messages
from common.data.runlog import TOPIC_EVENTS
from common.perception.weights import ScanGeometry
from common.sim.scenarios import Preset, budget_robot, drow_like, jrdb_like
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.messages import Keyframe, ModelEvent
from common.wire.signing import write_keypair
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, LogConfig, SourceConfig
from edge.main import open_source
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from trainer.gate import GateConfig
from trainer.lidars import select_lidar
from trainer.rounds import RoundConfig
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig
from trainer.spool import SpooledFrame

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
CHANNEL = "ward"
WIDE, BUDGET = "r1", "r2"  # drow-like (450 beams) and budget-robot (400 beams)
WIDE_FRAMES, BUDGET_FRAMES = 24, 12  # r1: 18 to train on, its newest 6 held out
ROUNDS = RoundConfig(
    min_new_frames=WIDE_FRAMES + BUDGET_FRAMES,  # the round sees both robots' frames
    min_frames=WIDE_FRAMES + BUDGET_FRAMES,
    max_steps=2,
    batch_size=4,
    # Publish what two steps made: this tests which data.
    gate=GateConfig(
        guard_s=0.0, min_frames=4, min_people=1, block_s=0.2, tolerance=1.0, margin=1.0
    ),
)


def spooled(robot: str, preset: Preset, count: int, seed: int) -> list[SpooledFrame]:
    frames = simulate_frames(preset, seed=seed, seconds=count / 2.0)[::3][:count]
    assert len(frames) == count
    return [SpooledFrame(robot, "boot1", seq, preset.rig, f) for seq, f in enumerate(frames)]


@pytest.fixture(scope="module")
def wide() -> list[SpooledFrame]:
    return spooled(WIDE, drow_like(), WIDE_FRAMES, seed=5)


@pytest.fixture(scope="module")
def budget() -> list[SpooledFrame]:
    return spooled(BUDGET, budget_robot(), BUDGET_FRAMES, seed=6)


def test_a_channel_without_a_lidar_takes_the_one_with_most_frames_whatever_their_order(
    wide: list[SpooledFrame], budget: list[SpooledFrame]
) -> None:
    drow = ScanGeometry.of_lidar(drow_like().rig.lidar)
    for frames in (budget + wide, wide + budget, budget[:6] + wide + budget[6:]):
        selection = select_lidar(frames, None)
        assert selection.lidar == drow
        assert {f.robot for f in selection.frames} == {WIDE}
        assert selection.skipped == {BUDGET: BUDGET_FRAMES}
        assert "most frames of 2" in selection.chosen and "400 beams" in selection.chosen
    tie = select_lidar(wide[:BUDGET_FRAMES] + budget, None)
    assert tie.lidar is not None and tie.lidar.beams == 400  # ties: the fewer beams


def test_a_channel_with_a_lidar_keeps_it_even_when_its_frames_are_few(
    wide: list[SpooledFrame], budget: list[SpooledFrame]
) -> None:
    lidar = ScanGeometry.of_lidar(budget_robot().rig.lidar)
    selection = select_lidar(wide + budget, lidar)
    assert selection.lidar == lidar and selection.chosen == ""
    assert selection.frames == budget and selection.skipped == {WIDE: WIDE_FRAMES}
    none = select_lidar(wide, ScanGeometry.of_lidar(jrdb_like().rig.lidar))
    assert none.frames == [] and none.skipped == {WIDE: WIDE_FRAMES}
    assert (
        "1091 beams" in none.skipped_reason() and f"{WIDE}: {WIDE_FRAMES}" in none.skipped_reason()
    )


class ModelEvents:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: list[ModelEvent] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._events.append(ModelEvent.decode(sample.payload.to_bytes()))

    def of(self, kind: str) -> list[ModelEvent]:
        with self._lock:
            return [e for e in self._events if e.kind == kind]


def logged_events(log_dir: Path) -> list[dict[str, Any]]:
    return [
        orjson.loads(m.data)
        for path in sorted(log_dir.glob("*.mcap"))
        for m in iter_messages(path, [TOPIC_EVENTS])
    ]


def test_a_mixed_fleet_trains_the_channels_lidar_and_the_other_lidar_refuses_the_version(
    tmp_path: Path, wide: list[SpooledFrame], budget: list[SpooledFrame]
) -> None:
    port = endpoint(free_port())
    link = hermetic("client", connect=(port,))  # through a router: peers do not forward
    private, public = write_keypair(tmp_path / "keys", "trainer")
    config = TrainerServiceConfig(
        name="t1",
        channels=(CHANNEL,),  # no channel_robots: every robot's keyframes come to the channel
        data_dir=tmp_path / "trainer",
        signing_key=private,
        unsigned_robots=("*",),
        truth_robots=(WIDE, BUDGET),  # simulated: their truth validates
        init_model=INIT_MODEL,  # a generic seed: no scan_geometry
        zenoh=link,
        rounds=ROUNDS,
        device="cpu",
        announce_interval_s=0.5,
        ack_interval_s=0.05,
    )
    heard = ModelEvents()
    with (
        zenoh.open(bus.zenoh_config(hermetic("router", listen=(port,)))),
        TrainerService(config) as service,
        bus.open_session(link) as session,
    ):
        session.declare_subscriber(keys.robot_events(BUDGET), heard.on_sample)
        assert wait_until(lambda: bool(list(session.get(keys.model_announce(CHANNEL)))), 5.0)
        for f in budget + wide:  # the fewer first: the choice is not the first frames'
            keyframe = Keyframe(f.robot, f.boot, f.seq, f.rig, f.frame)
            key = keys.robot_frames(f.robot)
            bus.put(session, key, keyframe.encode(), Keyframe.ENCODING, bulk=True)
        assert wait_until(lambda: len(service.results) == 1, 60.0), service.stats()

        # Today's failure was a round on mixed beams ("failed"); now it trains r1's only.
        [result] = service.results
        assert result.outcome == "published" and result.version == 2, result.reason
        assert result.window.robots == (WIDE,)
        assert (result.window.frames, result.window.val_frames) == (18, 6)
        drow = ScanGeometry.of_lidar(drow_like().rig.lidar)
        assert service.registry.channel(CHANNEL).manifest(2).scan_geometry == drow

        # The budget robot follows the channel: it refuses version 2 and keeps its model,
        # and its keyframes are counted as of another LiDAR, never new to the channel.
        edge = EdgeConfig(
            robot=BUDGET,
            channel=CHANNEL,
            source=SourceConfig(preset="budget-robot", seed=1, speed=3.0),
            zenoh=link,
            cache_dir=tmp_path / "edge" / "models",
            trusted_keys=(public,),
            initial_model=INIT_MODEL,
            log=LogConfig(directory=tmp_path / "edge" / "logs"),
        )
        with (
            open_source(edge.source) as source,
            bus.open_session(edge.zenoh) as edge_session,
            EdgeAgent(edge, edge_session, source) as agent,
        ):
            assert wait_until(lambda: bool(heard.of("refused")), 20.0), agent.stats()
            assert wait_until(lambda: bool(service.stats()["other_lidar"][CHANNEL]), 20.0)
            edge_stats = agent.stats()
        [(robot, uplinked)] = service.stats()["other_lidar"][CHANNEL].items()
        assert robot == BUDGET and uplinked > 0
        [refusal] = heard.of("refused")
        assert refusal.version == 2
        assert "trained for 450 beams" in refusal.reason and "400 beams" in refusal.reason
        assert edge_stats.model_version is None and not heard.of("activated")
        assert len(service.results) == 1 and service.stats()["rounds"] == 1

    events = logged_events(config.log_dir)
    [chosen] = [e["payload"] for e in events if e["kind"] == "channel_lidar"]
    assert chosen["lidar"] == drow.model_dump(mode="json")
    assert "most frames of 2" in chosen["chosen"]
    [skipped] = [e["payload"] for e in events if e["kind"] == "frames_skipped"]
    assert skipped["skipped"] == {BUDGET: BUDGET_FRAMES} and skipped["reason"] == "another LiDAR"
