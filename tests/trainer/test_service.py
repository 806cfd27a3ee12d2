"""The trainer service over real Zenoh on 127.0.0.1: keyframes from the simulator in, spooled
and acknowledged, a round, a signed version announced and served, rollback by query, bad
requests answered with errors, a restart mid-round, offline replay."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import orjson
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.data.mcaplog import iter_messages
from common.data.runlog import TOPIC_EVENTS
from common.perception.weights import ScanGeometry, load_weights_bytes, verify_onnx
from common.shutdown import EXIT_WORKER_DIED
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.control import AuthError, open_signed, sign_message, sign_request, unsigned_body
from common.wire.messages import (
    Announce,
    AuditEntry,
    EventKind,
    FrameAck,
    Keyframe,
    ModelEvent,
    RegistryError,
    RegistryReply,
    RegistryRequest,
    RoundProgress,
    SignedMessage,
    WeightsBundle,
)
from common.wire.signing import (
    key_id,
    load_private_key,
    load_public_key,
    trust_map,
    verify_manifest,
    write_keypair,
)
from tests.disk_faults import FailingFsync
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from trainer import service_main
from trainer.gate import GateConfig
from trainer.registry import DataWindow
from trainer.rounds import RoundConfig
from trainer.service import TrainerService, open_registry
from trainer.service_config import TrainerServiceConfig
from trainer.spool import read_spool_file

INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"
CHANNEL = "ward"
ROBOT = "r1"
FRAMES = 24  # 18 to train on, the newest 6 held out
# Publish whatever two steps did: this tests the plumbing (tests/trainer/test_gate.py the gate).
LENIENT = GateConfig(
    guard_s=0.0, min_frames=4, min_people=1, block_s=0.2, tolerance=1.0, margin=1.0
)
ROUNDS = RoundConfig(
    min_new_frames=FRAMES,
    min_frames=FRAMES,
    max_steps=2,
    batch_size=4,
    loss="huber",  # not the defaults: the manifest shows the round trained as configured
    mixup=False,
    weight_average=0.9,
    freeze_batchnorm=True,
    gate=LENIENT,
)


@pytest.fixture(scope="module")
def keyframes() -> list[Keyframe]:
    preset = drow_like()
    frames = simulate_frames(preset, seed=5, seconds=6.0)[::3][:FRAMES]
    assert len(frames) == FRAMES
    return [Keyframe(ROBOT, "boot1", seq, preset.rig, f) for seq, f in enumerate(frames)]


def make_config(data_dir: Path, port: int, rounds: RoundConfig = ROUNDS) -> TrainerServiceConfig:
    private, _ = write_keypair(data_dir / "keys", "trainer")
    _, alice = write_keypair(data_dir / "keys", "alice")
    return TrainerServiceConfig(
        name="t1",
        channels=(CHANNEL,),
        data_dir=data_dir,
        signing_key=private,
        operator_keys=(alice,),
        unsigned_robots=("*",),  # the robots' own signatures: test_robots_...
        truth_robots=(ROBOT,),
        init_model=INIT_MODEL,
        zenoh=hermetic(listen=(endpoint(port),)),
        rounds=rounds,
        device="cpu",
        announce_interval_s=0.5,
        ack_interval_s=0.05,
    )


@dataclass
class Client:
    """The test's side of the link: an edge-like session that records what it hears."""

    session: zenoh.Session
    announces: list[Announce] = field(default_factory=list)
    acked: set[int] = field(default_factory=set)
    progress: list[RoundProgress] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_announce(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.announces.append(
                Announce.decode(SignedMessage.decode(sample.payload.to_bytes()).body)
            )

    def on_progress(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.progress.append(RoundProgress.decode(sample.payload.to_bytes()))

    def on_ack(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.acked.update(FrameAck.decode(unsigned_body(sample.payload.to_bytes())).seqs)

    def latest(self) -> Announce | None:
        with self.lock:
            return self.announces[-1] if self.announces else None

    def send(self, keyframe: Keyframe) -> None:
        payload = keyframe.encode()
        bus.put(
            self.session, keys.robot_frames(keyframe.robot), payload, Keyframe.ENCODING, bulk=True
        )

    def get(self, selector: str) -> list[zenoh.Reply]:
        return list(self.session.get(selector, timeout=5.0))


def client_session(port: int) -> zenoh.Session:
    return bus.open_session(hermetic(connect=(endpoint(port),)))


def connect(session: zenoh.Session) -> Client:
    client = Client(session)
    session.declare_subscriber(keys.model_announce(CHANNEL), client.on_announce)
    session.declare_subscriber(keys.robot_acks(ROBOT), client.on_ack)
    session.declare_subscriber(keys.model_progress(CHANNEL), client.on_progress)
    # Declarations travel once the link is up: a served announce query says it is.
    assert wait_until(lambda: bool(client.get(keys.model_announce(CHANNEL))), 5.0)
    return client


@dataclass
class Running:
    service: TrainerService
    client: Client
    config: TrainerServiceConfig


@pytest.fixture(scope="module")
def trained(
    tmp_path_factory: pytest.TempPathFactory, keyframes: list[Keyframe]
) -> Iterator[Running]:
    """A service that received every keyframe (plus garbage and a resend) and ran a round."""
    port = free_port()
    config = make_config(tmp_path_factory.mktemp("trainer"), port)
    with TrainerService(config) as service, client_session(port) as session:
        client = connect(session)
        frames_key = keys.robot_frames(ROBOT)
        bus.put(client.session, frames_key, b"\x00garbage", Keyframe.ENCODING)
        bus.put(client.session, "rt/robots/r1/frames", b"RTKF\x01\x00\xff\xff\xff\xff", "x")
        for keyframe in keyframes:
            client.send(keyframe)
        client.send(keyframes[0])  # a resend: dropped, but acked again
        assert wait_until(lambda: len(service.results) == 1, 60.0), service.stats()
        yield Running(service, client, config)


def test_every_keyframe_is_spooled_acked_and_deduplicated(
    trained: Running, keyframes: list[Keyframe]
) -> None:
    assert wait_until(lambda: trained.client.acked == set(range(FRAMES)), 5.0)
    stats = trained.service.stats()
    assert stats["spooled"] == FRAMES
    assert stats["duplicates"] == 1
    assert stats["drops"]["garbage"] == 2
    # Acked means on disk: an independent reader finds every acked frame.
    on_disk = {f.seq for p in trained.service.spool.files() for f in read_spool_file(p)}
    assert on_disk >= trained.client.acked


def test_a_keyframe_is_acked_only_once_a_file_that_never_failed_holds_it(
    tmp_path: Path, keyframes: list[Keyframe], failing_fsync: Callable[[Path], FailingFsync]
) -> None:
    port = free_port()
    config = make_config(tmp_path, port)  # 24 new frames for a round: none runs here
    fsync = failing_fsync(config.spool_dir)
    with TrainerService(config) as service, client_session(port) as session:
        client = connect(session)
        client.send(keyframes[0])
        assert wait_until(lambda: client.acked == {0}, 10.0), service.stats()
        fsync.on = True  # the disk fails under the open spool file
        client.send(keyframes[1])
        assert wait_until(lambda: fsync.failures > 0, 10.0), service.stats()
        fsync.on = False
        client.send(keyframes[2])
        assert wait_until(lambda: 2 in client.acked, 10.0), service.stats()
        assert 1 not in client.acked  # its ack would have come first
        assert service.stats()["drops"]["spool_failed"] == 1
        client.send(keyframes[1])  # the edge's resend, after its ack timeout
        assert wait_until(lambda: client.acked == {0, 1, 2}, 10.0), service.stats()
        # After a failed fsync a file's later fsyncs prove nothing: what was acked since
        # is in files that never failed one.
        failed = {p.resolve() for p in fsync.failed}
        trusted = [p for p in service.spool.files() if p.resolve() not in failed]
        assert sorted(f.seq for p in trusted for f in read_spool_file(p)) == [1, 2]
        assert service.stats()["spooled"] == 3


def test_a_round_publishes_a_signed_version_that_clients_fetch_and_verify(
    trained: Running,
) -> None:
    [result] = trained.service.results
    assert (result.outcome, result.parent, result.version) == ("published", 1, 2)
    assert result.window.frames == 18 and result.window.val_frames == 6
    assert result.window.val_source == "ground_truth"
    assert len(result.losses) == 2
    assert wait_until(lambda: (a := trained.client.latest()) is not None and a.active == 2, 5.0)
    announce = trained.client.latest()
    assert announce is not None and announce.trainer == "t1"

    [reply] = trained.client.get(keys.model_weights(CHANNEL, 2))
    assert reply.ok is not None
    bundle = WeightsBundle.decode(reply.ok.payload.to_bytes())
    public = load_public_key(trained.config.key_path.with_suffix(".pub"))
    _, manifest = load_weights_bytes(bundle.manifest, bundle.weights)
    verify_manifest(manifest, [public])
    assert manifest.sha256 == announce.sha256
    # The ONNX file travels with the weights, covered by the signature through its sha256.
    assert bundle.onnx is not None and manifest.onnx is not None
    verify_onnx(manifest, bundle.onnx)
    assert manifest.parent == "1"
    assert {"AP0.5", "parent_AP0.5", "train_frames"} <= set(manifest.metrics)
    schedule = manifest.training["schedule"]
    assert isinstance(schedule, dict)
    assert (schedule["cls_loss"], schedule["mixup"]) == ("huber", None)
    assert schedule["weight_average"] == 0.9 and schedule["freeze_batchnorm"] is True
    assert DataWindow.model_validate(manifest.training["data_window"]).robots == (ROBOT,)
    assert manifest.scan_geometry == ScanGeometry.of_lidar(drow_like().rig.lidar)


def test_a_round_reports_its_progress_on_the_bus(trained: Running) -> None:
    with trained.client.lock:
        seen = [(p.round, p.parent, p.phase, p.step, p.steps, p.version)
                for p in trained.client.progress]  # fmt: skip
    assert seen == [
        (1, 1, "training", 1, 2, None),
        (1, 1, "training", 2, 2, None),
        (1, 1, "validating", 0, 2, None),
        (1, 1, "validating", 1, 2, None),
        (1, 1, "published", 2, 2, 2),
    ]
    assert trained.client.progress[-1].reason.startswith("newest: AP0.5 ")


def registry_query(client: Client, channel: str, parameters: str) -> zenoh.Reply:
    [reply] = client.get(f"{keys.model_registry(channel)}?{parameters}")
    return reply


def operator_key(config: TrainerServiceConfig, name: str = "alice") -> Ed25519PrivateKey:
    return load_private_key(config.data_dir / "keys" / f"{name}.key")


def test_rollback_by_query_is_audited_idempotent_and_announced(trained: Running) -> None:
    client, alice = trained.client, operator_key(trained.config)
    assert wait_until(lambda: (a := client.latest()) is not None and a.active == 2, 5.0)
    request = RegistryRequest(op="rollback", version=1, reason="regressed at night")
    for _ in range(2):  # the second (signed anew) is a no-op
        signed = sign_request(request, CHANNEL, alice)
        reply = registry_query(client, CHANNEL, signed.to_parameters())
        assert reply.ok is not None
        state = RegistryReply.decode(reply.ok.payload.to_bytes())
        assert state.active == 1
    assert state.audit is not None
    rollbacks = [e for e in state.audit if e.action == "rollback"]
    alice_id = key_id(alice.public_key())
    assert [(e.from_version, e.to_version, e.by) for e in rollbacks] == [
        (2, 1, f"alice ({alice_id})")
    ]
    assert wait_until(lambda: (a := client.latest()) is not None and a.active == 1, 3.0)
    back = sign_request(RegistryRequest(op="rollback", version=2), CHANNEL, alice)
    assert registry_query(client, CHANNEL, back.to_parameters()).ok is not None
    assert wait_until(lambda: (a := client.latest()) is not None and a.active == 2, 3.0)


def test_registry_changes_need_an_allow_listed_fresh_signature(
    trained: Running, tmp_path: Path
) -> None:
    client, alice = trained.client, operator_key(trained.config)
    mallory = load_private_key(write_keypair(tmp_path, "mallory")[0])
    rollback = RegistryRequest(op="rollback", version=1, reason="mine now")
    replayed = sign_request(
        rollback.model_copy(update={"op": "halt", "version": None}), CHANNEL, alice
    )
    assert registry_query(client, CHANNEL, replayed.to_parameters()).err is not None  # no rollout
    now = time.time_ns()
    attacks = {
        "unsigned": (rollback, "must be signed by an operator key"),
        "unknown key": (sign_request(rollback, CHANNEL, mallory), "unknown key"),
        "other channel": (sign_request(rollback, "elsewhere", alice), "changed after signing"),
        "edited": (
            sign_request(rollback, CHANNEL, alice).model_copy(update={"version": 2}),
            "changed after signing",
        ),
        "stale": (sign_request(rollback, CHANNEL, alice, stamp_ns=now - 120 * 10**9), "stale"),
        "replayed": (replayed, "replayed request"),
    }
    before = trained.service.registry.channel(CHANNEL).state
    for name, (request, expected) in attacks.items():
        reply = registry_query(client, CHANNEL, request.to_parameters())
        assert reply.err is not None, name
        assert expected in RegistryError.decode(reply.err.payload.to_bytes()).error, name
    assert trained.service.registry.channel(CHANNEL).state == before
    assert trained.service.drops.counts()["unauthorised_registry_request"] >= len(attacks)
    # Reading needs no key.
    assert registry_query(client, CHANNEL, "op=list").ok is not None


def refusals(service: TrainerService) -> list[AuditEntry]:
    return [e for e in service.registry.channel(CHANNEL).audit() if e.action == "refused"]


def test_a_robots_refusal_is_marked_in_the_audit_log_and_changes_nothing(
    trained: Running,
) -> None:
    service, client = trained.service, trained.client
    registry = service.registry.channel(CHANNEL)
    state, sha = registry.state, registry.manifest(1).sha256

    def report(robot: str, kind: EventKind, sha256: str, channel: str | None = CHANNEL) -> None:
        event = ModelEvent(robot, 1, kind, 1, sha256, "AP0.5 -0.2", channel=channel)
        bus.put(client.session, keys.robot_events(robot), event.encode(), ModelEvent.ENCODING)

    report("r9", "probation_started", sha)  # not a refusal: nothing to mark
    report("r9", "probation_refused", "0" * 64)  # not the version the channel has
    report("r9", "probation_refused", sha, channel="elsewhere")  # a channel of another trainer
    bus.put(client.session, keys.robot_events("r9"), b"{garbage", ModelEvent.ENCODING)
    wrong = ModelEvent("r8", 1, "probation_refused", 1, sha, "", channel=CHANNEL).encode()
    bus.put(client.session, keys.robot_events("r9"), wrong, ModelEvent.ENCODING)
    expected = {"garbage_event": 1, "wrong_robot_event": 1, "refusal_not_ours": 2}
    drops = service.drops.counts
    assert wait_until(lambda: all(drops().get(k) == n for k, n in expected.items()), 5.0)
    assert refusals(service) == []
    for _ in range(2):  # the edge reports once a boot; a repeat is not marked twice
        report("r9", "probation_refused", sha)
    report("r9", "rolled_back_collapse", sha)
    assert wait_until(lambda: len(refusals(service)) == 1, 5.0)
    [marked] = refusals(service)
    assert (marked.robot, marked.to_version, marked.by) == ("r9", 1, "robot r9")
    assert marked.reason == "probation_refused: AP0.5 -0.2"
    assert registry.state == state  # a mark, not an activation


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        (f"{keys.model_registry(CHANNEL)}?op=rollback;version=9", "must be signed"),
        (f"{keys.model_registry(CHANNEL)}?op=show;version=9", "no version 9"),
        (f"{keys.model_registry(CHANNEL)}?op=explode", "op"),
        (f"{keys.model_registry(CHANNEL)}?op=show;version=two", "not a non-negative integer"),
        (f"{keys.model_registry(CHANNEL)}?op=pin;version=1", "robot"),
        (keys.model_weights(CHANNEL, 9), "no version 9"),
    ],
)
def test_bad_requests_get_clear_error_replies(trained: Running, key: str, expected: str) -> None:
    [reply] = trained.client.get(key)
    assert reply.ok is None and reply.err is not None
    assert expected in RegistryError.decode(reply.err.payload.to_bytes()).error


@pytest.mark.parametrize(
    "key",
    [
        f"{keys.model_registry('nope')}?op=list",
        keys.model_announce("nope"),
        "rt/models/nope/weights/1",
    ],
)
def test_a_channel_served_elsewhere_is_not_answered_here(trained: Running, key: str) -> None:
    # Only a channel's owner declares its queryables (trainer.ownership): no reply at all.
    assert trained.client.get(key) == []


def test_a_worker_thread_that_dies_ends_the_service_with_exit_3(
    tmp_path: Path, failing_fsync: Callable[[Path], FailingFsync]
) -> None:
    port = free_port()
    config = make_config(tmp_path, port)
    stop, exits = threading.Event(), list[int]()
    runner = threading.Thread(target=lambda: exits.append(service_main.run(config, stop=stop)))
    runner.start()
    try:
        with client_session(port) as session:
            announce = keys.model_announce(CHANNEL)
            assert wait_until(lambda: bool(list(session.get(announce, timeout=1.0))), 60.0)
            [reply] = list(session.get(announce, timeout=5.0))
            assert reply.ok is not None
            signed = SignedMessage.decode(reply.ok.payload.to_bytes())
            sha256 = Announce.decode(signed.body).sha256
            # The registry's disk fails: marking a robot's refusal cannot append to the
            # audit log, which nothing on the events thread expects.
            failing_fsync(config.registry_dir).on = True
            event = ModelEvent("r9", 1, "refused", 1, sha256, "bad weights", channel=CHANNEL)
            bus.put(session, keys.robot_events("r9"), event.encode(), ModelEvent.ENCODING)
            runner.join(60.0)
    finally:
        stop.set()
        runner.join()
    assert exits == [EXIT_WORKER_DIED] == [3]
    [log] = (tmp_path / "logs").glob("t1-*.mcap")
    died = [orjson.loads(m.data)["payload"] for m in iter_messages(log) if b"worker_died" in m.data]
    assert [d["thread"] for d in died] == ["trainer-events"]
    assert "Input/output error" in died[0]["error"]


def test_robots_count_only_as_configured_and_acks_carry_the_trainers_signature(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    port = free_port()
    signed_pub = write_keypair(tmp_path / "robots", "r2")[1]
    r2 = load_private_key(tmp_path / "robots" / "r2.key")
    impostor = Ed25519PrivateKey.generate()
    config = make_config(tmp_path / "trainer", port).model_copy(
        update={
            "robot_keys": {"r2": signed_pub},  # r2 signs
            "unsigned_robots": (ROBOT,),  # r1's transport vouches for it
            "truth_robots": (),  # and neither is simulated: truth is dropped
            "max_frame_bytes": 64 * 1024,
        }
    )
    trainer_pub = load_public_key(config.key_path.with_suffix(".pub"))
    acks: list[bytes] = []
    with TrainerService(config) as service, client_session(port) as session:
        connect(session)
        for robot in ("r1", "r2"):
            session.declare_subscriber(
                keys.robot_acks(robot), lambda s: acks.append(s.payload.to_bytes())
            )

        def frame(robot: str, seq: int) -> Keyframe:
            return dataclasses.replace(keyframes[seq], robot=robot, boot="b", seq=seq)

        def put_frame(robot: str, payload: bytes) -> None:
            bus.put(session, keys.robot_frames(robot), payload, Keyframe.ENCODING, bulk=True)

        put_frame("r1", frame("r1", 0).encode())  # bare, vouched for
        put_frame("r2", sign_message(frame("r2", 1).encode(), r2))  # signed by its key
        put_frame("r2", frame("r2", 2).encode())  # bare, but r2 must sign
        put_frame("r2", sign_message(frame("r2", 3).encode(), impostor))  # another key
        put_frame("r3", frame("r3", 4).encode())  # nobody vouches for r3
        put_frame("r1", b"\0" * (65 * 1024))  # over max_frame_bytes
        drops = service.drops.counts
        expected = {"untrusted_frame": 3, "oversized_frame": 1, "truth_ignored": 2}
        assert wait_until(lambda: all(drops().get(k) == n for k, n in expected.items()), 10.0)
        assert wait_until(lambda: service.stats()["spooled"] == 2, 5.0)
        assert wait_until(lambda: len(acks) >= 2, 5.0)
        assert all(
            read.frame.truth is None for p in service.spool.files() for read in read_spool_file(p)
        )
        for ack in acks:  # signed by the trainer's key: an edge can attribute it
            FrameAck.decode(open_signed(ack, trust_map([trainer_pub])))
        with pytest.raises(AuthError):
            open_signed(acks[0], trust_map([impostor.public_key()]))


def test_a_restart_mid_round_keeps_every_frame_and_version(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    port = free_port()
    slow = ROUNDS.model_copy(update={"max_steps": 100_000})
    config = make_config(tmp_path, port, slow)
    service = TrainerService(config)
    service.start()
    try:
        with client_session(port) as session:
            restart_mid_round(service, connect(session), keyframes)
    finally:
        service.stop()  # a no-op once stopped


def restart_mid_round(service: TrainerService, client: Client, keyframes: list[Keyframe]) -> None:
    config = service.config
    for keyframe in keyframes:
        client.send(keyframe)
    assert wait_until(lambda: service.round_channel == CHANNEL, 30.0)
    stopping = time.monotonic()
    service.stop()  # mid-round: ends at the next step, publishes nothing
    assert time.monotonic() - stopping < 10.0
    assert wait_until(lambda: client.acked == set(range(FRAMES)), 2.0)

    client.announces.clear()
    with TrainerService(config) as restarted:
        assert len(restarted.spool) == FRAMES
        assert restarted.registry.channel(CHANNEL).versions() == [1]
        # The active version is announced again at once.
        assert wait_until(lambda: (a := client.latest()) is not None and a.active == 1, 3.0)
        client.send(keyframes[5])
        assert wait_until(lambda: restarted.spool.duplicates == 1, 5.0)


def test_a_round_of_two_ddp_processes_publishes_while_the_service_ingests_and_answers(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    port = free_port()
    ddp = ROUNDS.model_copy(update={"processes": 2, "threads_per_process": 1})
    config = make_config(tmp_path, port, ddp)
    job = config.rounds_dir / CHANNEL / "round" / "job.json"
    with TrainerService(config) as service, client_session(port) as session:
        client = connect(session)
        for keyframe in keyframes:
            client.send(keyframe)
        assert wait_until(job.exists, 30.0), service.stats()
        # The job trains in its own processes; the service's threads go on meanwhile.
        late = dataclasses.replace(keyframes[0], seq=FRAMES)
        client.send(late)
        assert wait_until(lambda: FRAMES in client.acked, 10.0)
        assert [r.ok is not None for r in client.get(keys.model_announce(CHANNEL))] == [True]
        assert service.results == []  # all of it while the round ran
        assert wait_until(lambda: len(service.results) == 1, 120.0), service.stats()
        [result] = service.results
        assert (result.outcome, result.version, len(result.losses)) == ("published", 2, 2)
        manifest = service.registry.channel(CHANNEL).manifest(2)
        assert str(manifest.training["command"]).endswith(", 2 DDP processes")


def test_replay_trains_offline_and_a_regressing_candidate_is_rejected(
    tmp_path: Path, trained: Running
) -> None:
    files = [str(p) for p in trained.service.spool.files()]
    config_path = tmp_path / "trainer.yaml"
    config_path.write_text(
        "rounds:\n  min_new_frames: 24\n  min_frames: 24\n  max_steps: 1\n  batch_size: 4\n"
        "  gate: {guard_s: 0, min_frames: 4, min_people: 1, block_s: 0.2, margin: 1.0,\n"
        "         tolerance: -1.0}\n"  # must beat the parent by a whole AP point
    )
    write_keypair(tmp_path / "keys", "trainer")
    argv = [
        "--config",
        str(config_path),
        "--channel",
        CHANNEL,
        "--data-dir",
        str(tmp_path),
        "--signing-key",
        str(tmp_path / "keys" / "trainer.key"),
        "--init-model",
        str(INIT_MODEL),
        "--device",
        "cpu",
        "--replay",
        *files,
    ]
    assert service_main.main(argv) == 0
    config = TrainerServiceConfig(
        data_dir=tmp_path, channels=(CHANNEL,), signing_key=tmp_path / "keys" / "trainer.key"
    )
    registry = open_registry(config)
    assert registry.channel(CHANNEL).versions() == [1]
    kinds = [
        orjson.loads(m.data)["kind"]
        for path in config.log_dir.glob("*.mcap")
        for m in iter_messages(path, [TOPIC_EVENTS])
    ]
    assert kinds == ["channel_lidar", "round_started", "candidate_rejected"]
