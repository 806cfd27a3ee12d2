"""The whole system in one process: trainer-service and two edge agents, each with its own
Zenoh session, meeting only through a router (the fleet topology, not peer-to-peer).

The simulated robot (in the edge's process, or as an emulated ROS 2 robot on its own
session) streams keyframes, the trainer spools them, pseudo-labels and fine-tunes (a tiny
round), publishes a signed version, and the edge swaps to it; an
operator rolls back and forward by query and the edge follows; a robot that joins late
gets the channel's active version. With a staged rollout, a version reaches its canary
robot first and every robot once the canary ran it healthy long enough.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.data.sensors import PinholeCamera
from common.perception.weights import MANIFEST_FILE, parse_manifest
from common.sim.scenarios import drow_like
from common.sim_ros2.robot import SimRos2Robot
from common.wire import bus, keys
from common.wire.bus import ZenohSettings
from common.wire.cli import format_reply
from common.wire.control import sign_request, unsigned_body
from common.wire.messages import Announce, ModelEvent, RegistryRequest, SignedMessage
from common.wire.registry_client import query_registry
from common.wire.signing import load_private_key, write_keypair
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, LogConfig, ProbationConfig, Ros2Config, SourceConfig
from edge.main import open_source, ros_node
from tests.clock import ManualClock
from tests.edge.ros2_robot import robot_session, ros2_cameras
from tests.edge.tiny_models import edited, nudged
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from trainer.gate import GateConfig
from trainer.registry import DataWindow
from trainer.rollout import RolloutConfig
from trainer.rounds import RoundConfig
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig

# The shipped student, as in `make demo`: the loop is the same for DROW3 (its rounds:
# tests/trainer/test_service.py), at a tenth of the CPU time a scan.
INIT_MODEL = Path(__file__).resolve().parents[1] / "models" / "student-drow-like" / "model"
CHANNEL = "fleet"
ROBOTS = ("r1", "r2", "r2-late")  # every robot of these tests, each with its own key
REFUSALS = ("refused", "fetch_failed", "fallback", "probation_refused", "rolled_back_collapse")
ROUNDS = RoundConfig(
    min_new_frames=24,
    min_frames=24,
    max_steps=2,
    batch_size=4,
    # Publish what two steps made: this tests the plumbing (tests/trainer/test_gate.py the gate).
    gate=GateConfig(
        guard_s=0.0, min_frames=4, min_people=1, block_s=0.2, tolerance=1.0, margin=1.0
    ),
)


class Events:
    """Every robot's ModelEvents, heard by the operator's session."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: list[ModelEvent] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._events.append(ModelEvent.decode(unsigned_body(sample.payload.to_bytes())))

    def activated(self, robot: str, version: int) -> bool:
        return bool(self.activations(robot, version))

    def activations(self, robot: str, version: int) -> list[ModelEvent]:
        with self._lock:
            return [
                e
                for e in self._events
                if e.robot == robot and e.kind == "activated" and e.version == version
            ]

    def refused(self) -> list[ModelEvent]:
        with self._lock:
            return [e for e in self._events if e.kind in REFUSALS]


def trainer_config(data_dir: Path, link: ZenohSettings, key: Path) -> TrainerServiceConfig:
    return TrainerServiceConfig(
        name="gpu-box",
        channels=(CHANNEL,),
        data_dir=data_dir,
        signing_key=key,
        operator_keys=(key.with_name("operator.pub"),),
        # Each robot signs its keyframes and events with its own key (fleet below).
        robot_keys={robot: key.with_name(f"{robot}.pub") for robot in ROBOTS},
        truth_robots=ROBOTS,  # simulated: their truth validates
        init_model=INIT_MODEL,
        zenoh=link,
        rounds=ROUNDS,
        device="cpu",
        announce_interval_s=0.5,
        ack_interval_s=0.05,
    )


def edge_config(robot: str, work: Path, link: ZenohSettings, public_key: Path) -> EdgeConfig:
    return EdgeConfig(
        robot=robot,
        channel=CHANNEL,
        source=SourceConfig(preset="drow-like", seed=len(robot), speed=3.0),
        keyframe_hz=15.0,
        zenoh=link,
        cache_dir=work / robot / "models",
        trusted_keys=(public_key,),
        signing_key=public_key.with_name(f"{robot}.key"),
        initial_model=INIT_MODEL,
        log=LogConfig(directory=work / robot / "logs"),
        # The drow-like robot's narrow camera labels a person every few seconds: probation
        # (tests/edge/test_probation.py) would take minutes. New versions run at once here,
        # watched against the version they replace.
        probation=ProbationConfig(enabled=False, watch_scans=10),
    )


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[tuple[ExitStack, ZenohSettings, Path, Path]]:
    """A router; client settings reaching it; the trainer's key pair."""
    port = endpoint(free_port())
    private, public = write_keypair(tmp_path / "keys", "trainer")
    write_keypair(tmp_path / "keys", "operator")
    for robot in ROBOTS:
        write_keypair(tmp_path / "keys", robot)
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(bus.zenoh_config(hermetic("router", listen=(port,)))))
        yield stack, hermetic("client", connect=(port,)), private, public


def start_edge(stack: ExitStack, config: EdgeConfig) -> EdgeAgent:
    source = stack.enter_context(open_source(config.source))
    session = stack.enter_context(bus.open_session(config.zenoh))
    return stack.enter_context(EdgeAgent(config, session, source))


def rollback(session: zenoh.Session, version: int, trainer_key: Path) -> float:
    """Roll the channel to ``version`` by a query the operator signs; the time it was sent."""
    sent = time.monotonic()
    operator = load_private_key(trainer_key.with_name("operator.key"))
    request = sign_request(
        RegistryRequest(op="rollback", version=version, reason="checking"), CHANNEL, operator
    )
    reply = query_registry(session, CHANNEL, request, timeout_s=10.0)
    assert reply.active == version
    return sent


def test_keyframes_become_a_version_the_edges_follow_through_rollbacks(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings, Path, Path]
) -> None:
    stack, client, private, public = fleet
    events = Events()
    operator = stack.enter_context(bus.open_session(client))
    operator.declare_subscriber(keys.ALL_EVENTS, events.on_sample)
    service = stack.enter_context(TrainerService(trainer_config(tmp_path / "t", client, private)))
    first = start_edge(stack, edge_config("r1", tmp_path, client, public))

    # Keyframes -> spool -> pseudo-labels -> a round -> version 2, signed and announced.
    assert wait_until(lambda: events.activated("r1", 2), 120.0), (service.stats(), first.stats())
    assert service.registry.channel(CHANNEL).active() == 2
    assert len(service.spool) >= ROUNDS.min_new_frames
    assert first.stats().model_version == 2

    # The operator rolls back and forward; the edge follows each time.
    for version in (1, 2):
        sent = rollback(operator, version, private)
        assert wait_until(partial(events.activated, "r1", version), 10.0)
        assert time.monotonic() - sent < 10.0
    operator_key = load_private_key(private.with_name("operator.key"))
    again = sign_request(RegistryRequest(op="rollback", version=2), CHANNEL, operator_key)
    same = query_registry(operator, CHANNEL, again, 10.0)
    assert same.note == "version 2 is already active"
    audit = [(e.action, e.to_version) for e in same.audit or ()]
    assert audit[-2:] == [("rollback", 1), ("rollback", 2)]  # the repeat added nothing

    # A robot that joins now gets the active version, not the one it shipped with.
    late = start_edge(stack, edge_config("r2-late", tmp_path, client, public))
    assert wait_until(lambda: events.activated("r2-late", 2), 30.0), late.stats()
    assert events.refused() == []
    assert first.stats().scans_detected > 0 and late.stats().scans_detected > 0


def test_a_ros2_robots_keyframes_become_a_version_its_edge_runs(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings, Path, Path]
) -> None:
    """The same loop with the robot's sensors as ROS 2 topics (tests/edge/test_ros2.py) and
    the simulator's ground truth reaching the trainer on its own key, not through the edge."""
    stack, client, private, public = fleet
    events = Events()
    operator = stack.enter_context(bus.open_session(client))
    operator.declare_subscriber(keys.ALL_EVENTS, events.on_sample)
    trainer = trainer_config(tmp_path / "t", client, private).model_copy(update={"sim_truth": True})
    service = stack.enter_context(TrainerService(trainer))
    robot_side = stack.enter_context(robot_session(client))
    robot = SimRos2Robot(robot_side, drow_like(), speed=3.0, truth_robot="r1")
    stack.callback(robot.close)
    robot.start(seed=2, seconds=300.0, sequence_seconds=10.0)  # a new place every 10 s
    config = edge_config("r1", tmp_path, client, public).model_copy(
        update={
            "source": SourceConfig(kind="ros2"),
            "ros2": Ros2Config(cameras=ros2_cameras(drow_like()), box_wait_s=0.05),
        }
    )
    session = stack.enter_context(bus.open_session(config.zenoh))
    node = stack.enter_context(ros_node(config, session))
    source = stack.enter_context(open_source(config.source, node, config.ros2))
    edge = stack.enter_context(EdgeAgent(config, session, source, node))

    assert wait_until(lambda: events.activated("r1", 2), 120.0), (service.stats(), edge.stats())
    window = service.registry.channel(CHANNEL).manifest(2).training["data_window"]
    assert isinstance(window, dict) and window["robots"] == ["r1"]
    assert window["val_source"] == "ground_truth"  # the simulator's, joined by stamp
    spooled = service.spool.frames()
    joined = sum(f.frame.truth is not None for f in spooled)
    # A keyframe can overtake its scan's truth (two publishers, two routes): it is spooled
    # without one and counted missing; on a loaded machine a few do.
    assert joined >= 0.9 * len(spooled)
    truth_stats = service.stats()["sim_truth"]
    assert truth_stats["attached"] == joined and truth_stats["missing"] == len(spooled) - joined
    # The trainer labelled with the calibration the edge learnt from CameraInfo and TF.
    (camera,) = spooled[-1].rig.cameras
    true_camera = drow_like().rig.cameras[0]
    assert isinstance(camera, PinholeCamera) and isinstance(true_camera, PinholeCamera)
    assert (camera.fx, camera.cx, camera.dist) == (true_camera.fx, true_camera.cx, true_camera.dist)
    assert np.allclose(camera.T_camera_lidar, true_camera.T_camera_lidar, atol=1e-9)


class Staged:
    """Counts the channel's announcements of a staged version, heard by the operator."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.count = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        body = SignedMessage.decode(sample.payload.to_bytes()).body
        staged = Announce.decode(body).staged is not None
        with self._lock:
            self.count += staged

    def heard(self) -> int:
        with self._lock:
            return self.count


def test_a_staged_version_reaches_its_canary_first_then_every_robot(
    tmp_path: Path, fleet: tuple[ExitStack, ZenohSettings, Path, Path]
) -> None:
    stack, client, private, public = fleet
    events, staged = Events(), Staged()
    operator = stack.enter_context(bus.open_session(client))
    operator.declare_subscriber(keys.ALL_EVENTS, events.on_sample)
    operator.declare_subscriber(keys.model_announce(CHANNEL), staged.on_sample)
    clock = ManualClock()  # the trainer's: robot-minutes pass when the test says so
    rollout = RolloutConfig(canary_robots=("r1",), min_healthy_robot_minutes=30.0)
    config = trainer_config(tmp_path / "t", client, private).model_copy(
        update={"rollout": rollout, "rounds": RoundConfig()}  # no round runs meanwhile
    )
    service = stack.enter_context(TrainerService(config, clock=clock))
    edges = [
        start_edge(stack, edge_config(robot, tmp_path, client, public).model_copy(
            update={"keyframe_hz": 0.5}))
        for robot in ("r1", "r2")
    ]  # fmt: skip
    assert wait_until(lambda: events.activated("r1", 1) and events.activated("r2", 1), 60.0)
    # The watch of a version needs the statistics of the one it replaces: scans of v1 first.
    detected = edges[1].stats().scans_detected + edges[1].config.probation.watch_scans

    # A round's candidate, staged as a round with this rollout stages it.
    registry = service.registry.channel(CHANNEL)
    candidate = edited(None, nudged(1e-6)).write(tmp_path / "candidate")
    manifest = parse_manifest((candidate / MANIFEST_FILE).read_bytes())
    version = registry.add_version(candidate, manifest, DataWindow(robots=("r1", "r2")))
    registry.stage(version, ["r1"], by=config.name, reason="a round's candidate")
    assert wait_until(lambda: events.activated("r1", 2), 60.0)

    def running_it() -> tuple[str, ...]:
        summary = query_registry(operator, CHANNEL, RegistryRequest(op="list"), 10.0).staged
        return () if summary is None else summary.running

    assert wait_until(lambda: running_it() == ("r1",), 10.0)  # the trainer heard r1
    seen = staged.heard()
    assert wait_until(lambda: staged.heard() >= seen + 3, 10.0)  # r2 heard them too ...
    assert not events.activated("r2", 2)  # ... and keeps the active version
    clock.advance(29 * 60.0)
    listing = query_registry(operator, CHANNEL, RegistryRequest(op="list"), 10.0)
    assert listing.active == 1 and listing.staged is not None
    assert "29.0 of 30 healthy robot-minutes (running it now: r1)" in format_reply(listing, "list")

    assert wait_until(lambda: edges[1].stats().scans_detected > detected, 60.0)
    clock.advance(1 * 60.0)  # 30 robot-minutes of r1 on it: promoted, for r2 too
    assert wait_until(lambda: events.activated("r2", 2), 60.0)
    [r2_took_it] = events.activations("r2", 2)
    assert "watched before it is committed" in r2_took_it.reason  # a round's, not an operator's
    assert len(events.activations("r1", 2)) == 1  # the canary already ran it
    listing = query_registry(operator, CHANNEL, RegistryRequest(op="list"), 10.0)
    assert listing.active == 2 and listing.staged is None
    stage, promote = [e for e in listing.audit or () if e.action in ("stage", "promote")]
    assert (stage.to_version, stage.robots, promote.to_version, promote.by) == (
        2,
        ("r1",),
        2,
        config.name,
    )
    assert promote.reason.startswith("30.0 healthy robot-minutes on canaries r1 (30 needed)")
    assert events.refused() == []
