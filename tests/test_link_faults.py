"""A robot's link to the trainer cut and restored (``make faults``; CI runs it too).

A real trainer-service and a real edge-agent (the simulated drow-like robot, the light
student) meet only through a TCP proxy on 127.0.0.1 (``tests.tcp_proxy``): the edge is a
Zenoh peer whose one ``connect`` endpoint is the proxy. The test watches each side on a
session of its own, straight to that side's port: a watcher on the edge's (its keyframes,
detections and events, heard whether the link is up or not) and an operator on the
trainer's (its acks, and the operator's signed registry change).

While the link is cut the edge must detect its scans as before, keep what it could not
deliver in its outbox and try to reconnect; meanwhile the operator moves the channel from
version 1 to version 2. Once the link is back, every keyframe of the cut is spooled and
acknowledged, the counts add up (each keyframe made is on the trainer's disk once and
acknowledged, or still waiting in the edge's outbox on disk) and the edge runs version 2.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
import yaml
import zenoh

from common.data.dataset import TOPIC_SCAN_RAW
from common.data.mcaplog import McapLog
from common.data.runlog import TOPIC_DETECTIONS
from common.perception.weights import ModelInfo, load_weights, save_weights
from common.wire import bus, keys
from common.wire.control import sign_request, unsigned_body
from common.wire.messages import (
    DetectionsMsg,
    FrameAck,
    Keyframe,
    ModelEvent,
    RegistryRequest,
    RigCache,
)
from common.wire.registry_client import query_registry
from common.wire.signing import load_private_key, write_keypair
from edge.config import EdgeConfig, FetchConfig, LogConfig, ProbationConfig, SourceConfig
from edge.uplink import OutboxStore
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from tests.services import REPO, announced, service_process, trainer_yaml
from tests.tcp_proxy import TcpProxy
from trainer.registry import ChannelRegistry, DataWindow
from trainer.spool import read_spool_file

ROBOT = "r1"
CHANNEL = "ward"
STUDENT = REPO / "models" / "student-drow-like" / "model"  # a few ms a scan: every scan
KEYFRAME_HZ = 10.0  # of sensor time, 5 a second at half speed: a dozen in a short cut
CUT_KEYFRAMES = 12  # made while the link is down, before it comes back
SETTLE_S = 0.1  # after cut(): a keyframe put just before it may still reach the watcher
WAIT_S = 60.0  # generous: two services and the test share two cores
REFUSALS = frozenset({"refused", "fallback", "probation_refused", "rolled_back_collapse"})


class Heard:
    """What the test's sessions hear; each callback only records (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._keyframes: dict[int, tuple[float, int, str]] = {}  # seq: (first heard, stamp, boot)
        self._detections: list[tuple[float, int | None]] = []  # (heard, model version)
        self._events: list[ModelEvent] = []
        self._acked: set[int] = set()
        self._rigs = RigCache()  # a rig validated once, so that decoding keeps up

    def on_keyframe(self, sample: zenoh.Sample) -> None:
        payload = unsigned_body(sample.payload.to_bytes())
        keyframe = Keyframe.decode(payload, rigs=self._rigs)
        heard = (time.monotonic(), keyframe.frame.scan.stamp_ns, keyframe.boot)
        with self._lock:
            self._keyframes.setdefault(keyframe.seq, heard)

    def on_detections(self, sample: zenoh.Sample) -> None:
        message = DetectionsMsg.decode(sample.payload.to_bytes())
        with self._lock:
            self._detections.append((time.monotonic(), message.model_version))

    def on_event(self, sample: zenoh.Sample) -> None:
        event = ModelEvent.decode(unsigned_body(sample.payload.to_bytes()))
        with self._lock:
            self._events.append(event)

    def on_ack(self, sample: zenoh.Sample) -> None:
        ack = FrameAck.decode(unsigned_body(sample.payload.to_bytes()))
        with self._lock:
            self._acked.update(ack.seqs)

    def keyframes_after(self, since: float) -> dict[int, int]:
        """seq: scan stamp of the keyframes made after ``since`` (monotonic s): newer than
        every one heard before it (an older one heard first after it is a resend of one the
        watcher joined too late to hear)."""
        with self._lock:
            heard = self._keyframes.items()
            before = max((seq for seq, (at, _, _) in heard if at <= since), default=-1)
            return {seq: stamp for seq, (at, stamp, _) in heard if at > since and seq > before}

    def keyframes_heard(self) -> int:
        with self._lock:
            return len(self._keyframes)

    def boots(self) -> set[str]:
        with self._lock:
            return {boot for _, _, boot in self._keyframes.values()}

    def versions_after(self, since: float) -> list[int | None]:
        """The model version of each detections message heard after ``since``."""
        with self._lock:
            return [version for at, version in self._detections if at > since]

    def events(self) -> list[ModelEvent]:
        with self._lock:
            return list(self._events)

    def acked(self) -> set[int]:
        with self._lock:
            return set(self._acked)


@dataclass(frozen=True)
class Services:
    """Both services, linked only through ``proxy``, and the test's two sessions."""

    trainer: subprocess.Popen[bytes]
    edge: subprocess.Popen[bytes]
    proxy: TcpProxy
    operator: zenoh.Session  # straight to the trainer's port
    operator_key: Path
    edge_log: Path  # the edge's stderr
    edge_dir: Path  # its cache (outbox) and run log
    spool_dir: Path  # the trainer's

    @property
    def outbox(self) -> Path:
        """Where the edge's keyframes wait for their ack (its cache_dir's outbox)."""
        return self.edge_dir / "cache" / "outbox"


def two_versions(trainer_dir: Path, work: Path) -> None:
    """The channel as a trainer would have left it: version 1 (the shipped student) active,
    version 2 (the student with other bytes: a round's, say) stored beside it."""
    key = load_private_key(trainer_dir / "keys" / "trainer.key")
    registry = ChannelRegistry(trainer_dir / "registry", CHANNEL, key)
    registry.seed(STUDENT, by="t1")
    network, manifest = load_weights(STUDENT)
    with torch.no_grad():
        next(network.parameters()).add_(1e-6)  # other bytes, the same detections
    info = ModelInfo(**{name: getattr(manifest, name) for name in ModelInfo.model_fields})
    saved = save_weights(work / "v2", network, info)
    registry.add_version(work / "v2", saved, DataWindow(robots=(ROBOT,)))


def edge_yaml(work: Path, *, listen: int, connect: int, trainer_pub: Path) -> Path:
    """The edge's config: listening for the watcher on ``listen``, reaching the trainer
    only through ``connect`` (the proxy)."""
    config = EdgeConfig(
        robot=ROBOT,
        channel=CHANNEL,
        # Half speed: 7.5 scans a second, each detected well within its 133 ms even with
        # other jobs on the cores (a scan the CPU was too busy for is not the link's doing).
        source=SourceConfig(preset="drow-like", seed=3, speed=0.5),
        keyframe_hz=KEYFRAME_HZ,
        zenoh=hermetic(listen=(endpoint(listen),), connect=(endpoint(connect),)),
        cache_dir=work / "cache",
        trusted_keys=(trainer_pub,),
        initial_model=STUDENT,
        log=LogConfig(directory=work / "logs"),
        ack_timeout_s=1.0,  # resend soon after the link is back
        fetch=FetchConfig(timeout_s=5.0, backoff_s=0.2),
        # The channel's versions run at once here (probation: tests/edge/test_probation.py).
        probation=ProbationConfig(enabled=False, watch_scans=0),
    )
    work.mkdir(parents=True, exist_ok=True)
    path = work / "edge.yaml"
    path.write_text(yaml.safe_dump(config.model_dump(mode="json", exclude_defaults=True)))
    return path


@contextmanager
def linked_services(work: Path, heard: Heard) -> Iterator[Services]:
    """A trainer-service with two versions and an edge-agent reaching it through a proxy,
    each heard by a session of the test's; both processes are reaped however it ends."""
    trainer_dir, edge_dir = work / "trainer", work / "edge"
    trainer_port = free_port()
    operator_key, operator_pub = write_keypair(work / "keys", "operator")
    overrides = {"init_model": str(STUDENT), "operator_keys": [str(operator_pub)]}
    config = trainer_yaml(
        trainer_dir, trainer_port, channel=CHANNEL, robots=(ROBOT,), overrides=overrides
    )
    two_versions(trainer_dir, work)
    with ExitStack() as stack:
        trainer = stack.enter_context(
            service_process("trainer.service_main", config, log=work / "trainer.log")
        )
        operator = stack.enter_context(
            bus.open_session(hermetic(connect=(endpoint(trainer_port),)))
        )
        operator.declare_subscriber(keys.robot_acks(ROBOT), heard.on_ack)
        assert wait_until(lambda: announced(operator, CHANNEL) is not None, WAIT_S)
        proxy = stack.enter_context(TcpProxy(trainer_port))
        edge_port = free_port()
        edge_config = edge_yaml(
            edge_dir,
            listen=edge_port,
            connect=proxy.port,
            trainer_pub=trainer_dir / "keys" / "trainer.pub",
        )
        edge_log = work / "edge.log"
        edge = stack.enter_context(service_process("edge.main", edge_config, log=edge_log))
        watcher = stack.enter_context(bus.open_session(hermetic(connect=(endpoint(edge_port),))))
        watcher.declare_subscriber(keys.robot_frames(ROBOT), heard.on_keyframe)
        watcher.declare_subscriber(keys.robot_detections(ROBOT), heard.on_detections)
        watcher.declare_subscriber(keys.robot_events(ROBOT), heard.on_event)
        yield Services(
            trainer, edge, proxy, operator, operator_key, edge_log, edge_dir, trainer_dir / "spool"
        )


def move_channel(operator: zenoh.Session, version: int, key: Path) -> None:
    """The operator makes ``version`` the channel's active one (a signed rollback)."""
    request = RegistryRequest(op="rollback", version=version, reason="link fault test")
    signed = sign_request(request, CHANNEL, load_private_key(key))
    assert query_registry(operator, CHANNEL, signed, timeout_s=10.0).active == version


@dataclass(frozen=True)
class Cut:
    """What the edge did while its link was down."""

    keyframes: dict[int, int]  # seq: scan stamp, made and put while cut
    acked: set[int]  # of those, acknowledged before the link came back
    versions: list[int | None]  # of the detections heard meanwhile
    reconnects: int  # connections the edge tried through the proxy meanwhile


def cut_link(services: Services, heard: Heard) -> Cut:
    """Cut the link; while it is down, move the channel to version 2 and wait for the edge
    to make ``CUT_KEYFRAMES`` keyframes and try to reconnect. The link stays cut."""
    proxy = services.proxy
    proxy.cut()
    since = time.monotonic() + SETTLE_S
    move_channel(services.operator, 2, services.operator_key)

    def enough() -> bool:
        return len(heard.keyframes_after(since)) >= CUT_KEYFRAMES and proxy.stats().refused >= 1

    assert wait_until(enough, WAIT_S)
    keyframes = heard.keyframes_after(since)
    return Cut(
        keyframes,
        set(keyframes) & heard.acked(),
        heard.versions_after(since),
        proxy.stats().refused,
    )


def stop(process: subprocess.Popen[bytes]) -> int:
    """SIGTERM ``process``; its exit status."""
    os.kill(process.pid, signal.SIGTERM)
    return process.wait(timeout=60)


def final_stats(stderr: str) -> dict[str, int | None]:
    """The integer counters of the edge's last stats line (what it logs as it stops)."""
    line = stderr[stderr.rindex(f"edge {ROBOT} stopped: EdgeStats(") :].splitlines()[0]
    return {
        name: None if value == "None" else int(value)
        for name, value in re.findall(r"(\w+)=(None|-?\d+)(?=[,)])", line)
    }


def spooled_seqs(spool_dir: Path, boot: str) -> list[int]:
    """Every keyframe of the edge's ``boot`` in the trainer's spool, repeats included."""
    return [
        read.seq for path in spool_dir.glob(f"{boot}-*.mcap*") for read in read_spool_file(path)
    ]


def waiting_in(outbox: Path) -> set[int]:
    """The seqs of the keyframes in a running edge's outbox on disk (read, never changed)."""
    seqs = set()
    for path in outbox.glob("*.rtkf"):
        try:
            seqs.add(Keyframe.decode(path.read_bytes()).seq)
        except FileNotFoundError:
            continue  # acknowledged meanwhile
    return seqs


def logged_stamps(log_dir: Path, topic: str) -> set[int]:
    """The stamps of ``topic``'s messages in the finished segments of an edge's run log."""
    stamps: set[int] = set()
    for path in sorted(log_dir.glob("*.mcap")):
        with McapLog(path) as log:
            stamps.update(m.log_time_ns for m in log.messages((topic,)))
    return stamps


@pytest.mark.faults
def test_a_cut_link_loses_no_keyframe_or_scan_and_the_edge_catches_up_after_it(
    tmp_path: Path,
) -> None:
    heard = Heard()
    with linked_services(tmp_path, heard) as services:
        # Linked: the edge runs the channel's version 1 and its keyframes are acknowledged.
        assert wait_until(lambda: 1 in heard.versions_after(0.0), WAIT_S)
        assert wait_until(lambda: len(heard.acked()) >= 5 and heard.keyframes_heard() >= 3, WAIT_S)

        cut = cut_link(services, heard)
        assert cut.acked == set()  # the link was down: nothing of the cut reached the trainer
        assert cut.reconnects >= 1  # the edge kept trying
        assert set(cut.versions) == {1}  # detecting all along, with what it had
        assert sorted(cut.keyframes) == list(range(min(cut.keyframes), max(cut.keyframes) + 1))

        # Restored: the keyframes of the cut arrive and the edge takes version 2.
        restored = time.monotonic()
        services.proxy.restore()
        assert wait_until(lambda: set(cut.keyframes) <= heard.acked(), WAIT_S)
        assert wait_until(lambda: not set(cut.keyframes) & waiting_in(services.outbox), WAIT_S)
        assert wait_until(lambda: 2 in heard.versions_after(restored), WAIT_S)
        assert stop(services.edge) == 0
        assert stop(services.trainer) == 0  # stopping, it spools and acks what arrived

    stats = final_stats(services.edge_log.read_text())
    check_keyframes_add_up(services, heard, cut, stats)
    check_every_scan_of_the_cut_detected(services.edge_dir / "logs", cut)
    assert stats["scans_without_model"] == stats["detector_errors"] == 0

    # The edge caught up with the operator's choice, with no refusal on the way.
    assert stats["model_version"] == 2
    assert ("activated", 2) in [(e.kind, e.version) for e in heard.events()]
    assert [e for e in heard.events() if e.kind in REFUSALS] == []


def check_keyframes_add_up(
    services: Services, heard: Heard, cut: Cut, stats: dict[str, int | None]
) -> None:
    """Each keyframe the edge made is on the trainer's disk once and acknowledged, or still
    waiting in the edge's outbox on disk; the cut's were resent and delivered."""
    pending = {kept.seq for kept in OutboxStore(services.outbox).load(ROBOT)[0]}
    made = set(range(stats["keyframes"] or 0))
    (boot,) = heard.boots()
    spooled, acked = spooled_seqs(services.spool_dir / ROBOT, boot), heard.acked()
    assert sorted(spooled) == sorted(set(spooled))  # resends were deduplicated
    assert set(spooled) == acked  # on the trainer's disk is acknowledged, and the reverse
    assert made == acked | pending  # every keyframe made: delivered, or waiting on disk
    assert set(cut.keyframes) <= acked - pending  # the cut's: delivered, off the outbox
    assert stats["keyframes_evicted"] == 0 and stats["outbox_pending"] == len(pending)
    assert (stats["keyframes_resent"] or 0) >= len(cut.keyframes)  # each, after the cut


def check_every_scan_of_the_cut_detected(log_dir: Path, cut: Cut) -> None:
    """The run log holds every scan the edge read (``/scan/raw``) and one ``/detections``
    per scan it detected: each of the cut's scans has both."""
    first, last = min(cut.keyframes.values()), max(cut.keyframes.values())
    in_cut = {s for s in logged_stamps(log_dir, TOPIC_SCAN_RAW) if first <= s <= last}
    assert len(in_cut) >= len(cut.keyframes)
    assert in_cut <= logged_stamps(log_dir, TOPIC_DETECTIONS)
