"""What the edge tests talk to: a stub trainer on a real Zenoh session, the keys, the config.

The stub serves an Announce (signed with its key, as trainer-service signs) and
WeightsBundles from queryables, puts announcements, and records what the edge publishes
(events, detections, keyframes).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.wire import bus, keys
from common.wire.control import sign_announce, sign_message, unsigned_body
from common.wire.messages import (
    Announce,
    DetectionsMsg,
    FrameAck,
    Keyframe,
    ModelEvent,
    SignedMessage,
    StagedVersion,
    WeightsBundle,
)
from edge.config import EdgeConfig, FetchConfig, LogConfig, ProbationConfig, SourceConfig
from tests.edge.tiny_models import TinyModel
from tests.hermetic import ZenohLink

ROBOT = "r1"
CHANNEL = "test"


class StubTrainer:
    """Serves one channel like trainer-service does and records what the edge sends."""

    def __init__(
        self, session: zenoh.Session, key: Ed25519PrivateKey, name: str = "test-trainer"
    ) -> None:
        self.session = session
        self.key = key
        self.name = name
        self.chain: tuple[bytes, ...] = ()  # key rotations sent with every announcement
        self.bundles: dict[int, bytes] = {}
        self.state: Announce | None = None
        self.announce_queries = 0
        self.weights_queries: list[int] = []  # the version each weights query asked for
        self.events: list[ModelEvent] = []
        self.detections: list[DetectionsMsg] = []
        self.keyframes: list[Keyframe] = []
        self._activation = itertools.count(1)
        self._declared: list[
            zenoh.Queryable[None] | zenoh.Subscriber[None] | zenoh.LivelinessToken
        ] = [
            session.declare_queryable(keys.ALL_ANNOUNCES, self._on_announce_query),
            session.declare_queryable(keys.model_weights_all(CHANNEL), self._on_weights_query),
            session.declare_subscriber(keys.robot_events(ROBOT), self._event),
            session.declare_subscriber(keys.robot_detections(ROBOT), self._detection),
            session.declare_subscriber(keys.robot_frames(ROBOT), self._keyframe),
            session.liveliness().declare_token(keys.alive_trainer(name)),
        ]

    def close(self) -> None:
        for declared in self._declared:
            declared.undeclare()  # type: ignore[no-untyped-call]

    def serve(self, version: int, model: TinyModel) -> None:
        self.bundles[version] = WeightsBundle(model.manifest, model.weights, model.onnx).encode()

    def announce(
        self,
        version: int,
        sha256: str,
        *,
        by_operator: bool = False,
        staged: StagedVersion | None = None,
        recalled: tuple[str, ...] = (),
        ttl_s: float = 300.0,
    ) -> None:
        """A new channel state: ``version`` active (an operator's rollback if ``by_operator``),
        ``staged`` on its canaries, the canaries of a halted rollout ``recalled``."""
        self.state = Announce(
            channel=CHANNEL,
            active=version,
            sha256=sha256,
            pins={},
            activation=next(self._activation),
            stamp_ns=time.time_ns(),
            trainer=self.name,
            by_operator=by_operator,
            staged=staged,
            recalled=recalled,
            expires_ns=time.time_ns() + int(ttl_s * 1e9),
        )
        bus.put(
            self.session, keys.model_announce(CHANNEL), self.signed_state(), SignedMessage.ENCODING
        )

    def heartbeat(self) -> None:
        """Put the current state again, as trainer-service does every announce interval."""
        bus.put(
            self.session, keys.model_announce(CHANNEL), self.signed_state(), SignedMessage.ENCODING
        )

    def signed_state(self) -> bytes:
        assert self.state is not None
        return sign_announce(self.state, self.key, self.chain).encode()

    def ack(self, boot: str, seqs: tuple[int, ...]) -> None:
        ack = FrameAck(robot=ROBOT, boot=boot, seqs=seqs).encode()
        signed = sign_message(ack, self.key)  # the edge drops acks it cannot attribute
        bus.put(self.session, keys.robot_acks(ROBOT), signed, SignedMessage.ENCODING)

    def events_of(self, kind: str) -> list[ModelEvent]:
        return [e for e in self.events if e.kind == kind]

    def _on_announce_query(self, query: zenoh.Query) -> None:
        with query:
            self.announce_queries += 1
            if self.state is not None:
                query.reply(keys.model_announce(CHANNEL), self.signed_state())

    def _on_weights_query(self, query: zenoh.Query) -> None:
        with query:
            version = keys.version_of(str(query.key_expr))
            self.weights_queries.append(version)
            if version in self.bundles:
                query.reply(str(query.key_expr), self.bundles[version])
            else:
                query.reply_err(f"no version {version}")

    def _event(self, sample: zenoh.Sample) -> None:
        self.events.append(ModelEvent.decode(unsigned_body(sample.payload.to_bytes())))

    def _detection(self, sample: zenoh.Sample) -> None:
        self.detections.append(DetectionsMsg.decode(sample.payload.to_bytes()))

    def _keyframe(self, sample: zenoh.Sample) -> None:
        self.keyframes.append(Keyframe.decode(unsigned_body(sample.payload.to_bytes())))


@dataclass(frozen=True)
class Keys:
    trainer: Ed25519PrivateKey
    rogue: Ed25519PrivateKey
    trusted: Path


def edge_config(tmp_path: Path, link: ZenohLink, keys_: Keys, **fields: object) -> EdgeConfig:
    base = EdgeConfig(
        robot=ROBOT,
        channel=CHANNEL,
        source=SourceConfig(preset="budget-robot", seed=1),
        zenoh=link.connector,
        cache_dir=tmp_path / "cache",
        trusted_keys=(keys_.trusted,),
        log=LogConfig(directory=tmp_path / "logs"),
        fetch=FetchConfig(timeout_s=2.0, retries=1, backoff_s=0.05),
        # A new version runs at once unless a test puts it on probation (test_probation.py).
        probation=ProbationConfig(enabled=False, watch_scans=0),
    )
    return base.model_copy(update=fields)
