"""Probation on the robot: a new version in shadow, scored against the camera boxes' pseudo-
labels, taken or refused; the watch after it takes over, and the rollback on a collapse.

The decisions are tested as pure functions on made-up detections, then live: the edge agent
over real Zenoh with the simulated budget robot as its sensor, following a stub trainer or a
real trainer-service, with the shipped model and edited copies of it
(``tests.edge.tiny_models``: one that puts every detection 1.4 m off, one whose scores
collapsed, and ones with other bytes but the same detections).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.config import load_config
from common.data.frame import VISIBLE_MIN_POINTS, GroundTruth
from common.perception.comparison import FrameDetections
from common.perception.weights import parse_manifest
from common.wire import bus, keys
from common.wire.cli import format_reply
from common.wire.control import sign_request
from common.wire.messages import (
    Announce,
    DetectionsMsg,
    ModelEvent,
    RegistryRequest,
    SignedMessage,
    StagedVersion,
)
from common.wire.registry_client import query_registry
from common.wire.signing import load_private_key, write_keypair
from edge.agent import EdgeAgent, EdgeStats
from edge.cache import COMMITTED_FILE
from edge.config import EdgeConfig, ProbationConfig
from edge.main import open_source
from edge.probation import (
    DetectionStats,
    ShadowEvidence,
    StatsWindow,
    admission,
    collapse_problem,
    decide,
    shadow_due,
    within_budget,
)
from tests.edge.stub_trainer import CHANNEL, ROBOT, Keys, StubTrainer, edge_config
from tests.edge.tiny_models import (
    SHIPPED,
    TinyModel,
    collapsed,
    displaced,
    edited,
    nudged,
    tiny_model,
)
from tests.hermetic import ZenohLink, ZenohRouter, wait_until
from trainer.registry import DataWindow
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
# Small enough to decide within a test on two shared cores, the rule as on a robot, but
# no loss at all tolerated: on a dozen scans the shipped model's own AP is small.
PROBATION = ProbationConfig(
    every_k=1,
    cpu_share=0.5,
    min_scans=12,
    min_people=12,
    max_scans=120,
    min_blocks=3,
    block_s=1.0,  # the test's robot stays in one place: its seconds stand in for places
    tolerance=0.0,
    watch_scans=8,
)
WAIT_S = 240.0  # generous: the machine is shared; nothing here depends on how fast it is

# ---------------------------------------------------------------- the rules, on made-up data


def test_only_a_rounds_new_version_goes_on_probation() -> None:
    on = ProbationConfig()
    new = {"at_once": False, "same_weights": False, "known_good": False}
    assert admission(on, **new, has_running=True) == "probation"
    assert admission(ProbationConfig(enabled=False), **new, has_running=True) == "watched"
    for trusted in new:  # an operator's pin or rollback, the same weights, a good one again
        assert admission(on, **{**new, trusted: True}, has_running=True) == "direct"
    assert admission(on, **new, has_running=False) == "direct"  # nothing to compare with


def test_the_shadow_takes_at_most_its_share_of_the_detector_thread() -> None:
    for share in (0.1, 0.3, 0.5, 0.8):
        shadow_s = busy_s = 0.0
        for _ in range(500):  # a scan takes 1 (any unit) for each version it runs
            busy_s += 1.0
            if within_budget(shadow_s, busy_s, share):
                shadow_s += 1.0
                busy_s += 1.0
        assert shadow_s <= share * busy_s + 1.0  # over by at most the last run
        # ...and not much under: the budget is used, up to a shadow run on every scan.
        assert shadow_s >= min(share, 0.5) * busy_s - 1.0
    assert [shadow_due(n, 3) for n in range(1, 8)] == [True, False, False, True, False, False, True]


def frame_of(people: list[tuple[float, float]], stamp_s: float) -> GroundTruth:
    xy = np.array(people, dtype=np.float32).reshape(-1, 2)
    visible = np.full(len(xy), VISIBLE_MIN_POINTS)
    return GroundTruth(int(stamp_s * 1e9), np.arange(len(xy)), xy, visible)


def at(truth: GroundTruth, offset: float, score: float = 0.9) -> FrameDetections:
    return truth.xy + np.float32(offset), np.full(len(truth.xy), score, dtype=np.float32)


def evidence(
    scans: int, candidate_offset: Callable[[int], float], people: int = 3, every_s: float = 1.0
) -> ShadowEvidence:
    """Scans ``every_s`` seconds apart of ``people`` each: the running version finds them
    all; the candidate finds them ``candidate_offset(scan)`` m off (0: the same)."""
    found = ShadowEvidence()
    for i in range(scans):
        truth = frame_of([(2.0 + j, float(i % 3)) for j in range(people)], i * every_s)
        found.add(at(truth, candidate_offset(i)), at(truth, 0.0), truth)
    return found


def test_a_version_decides_once_there_is_evidence_enough_and_only_then() -> None:
    config = ProbationConfig(
        min_scans=10, min_people=30, min_blocks=5, block_s=2.0, max_scans=40, resamples=100
    )
    assert decide(evidence(9, lambda i: 0.0), config) is None  # too few scans
    assert decide(evidence(10, lambda i: 0.0, people=2), config) is None  # too few people
    assert decide(evidence(10, lambda i: 0.0, every_s=0.5), config) is None  # 3 places only
    same = decide(evidence(10, lambda i: 0.0), config)
    assert same is not None and same.passed and "no significant loss" in same.reason
    assert same.figures["difference"] == 0.0 and same.figures["people"] == 30.0
    assert same.figures["blocks"] == 5.0 and "10 frames in 5 blocks" in same.reason
    worse = decide(evidence(10, lambda i: 2.0), config)  # every detection 2 m off
    assert worse is not None and not worse.passed and "worse by more than 0.02" in worse.reason
    assert worse.figures["candidate_ap"] < worse.figures["reference_ap"]
    # As good on average as the tolerance allows, but off on a few scans: not sure enough.
    tight = config.model_copy(update={"tolerance": 0.2, "margin": 0.01})
    unsure = decide(evidence(10, lambda i: 2.0 if i < 1 else 0.0), tight)
    assert unsure is not None and not unsure.passed and "could be worse" in unsure.reason
    empty = decide(evidence(40, lambda i: 0.0, people=0), config)
    assert empty is not None and not empty.passed and "too little evidence" in empty.reason
    one_place = decide(evidence(40, lambda i: 0.0, every_s=0.0), config)
    assert one_place is not None and not one_place.passed and "1 blocks" in one_place.reason


def test_a_collapse_is_a_fall_in_confident_detections_or_in_scores() -> None:
    config = ProbationConfig(collapse_rate_ratio=0.2, collapse_top_score_ratio=0.3)
    good = DetectionStats(100, rate=3.0, mean_top_score=0.9)
    assert collapse_problem(good, DetectionStats(100, 2.5, 0.85), config) is None
    assert "rate 0.30 < 0.2 x 3.00" in str(
        collapse_problem(good, DetectionStats(100, 0.3, 0.8), config)
    )
    fallen = collapse_problem(good, DetectionStats(100, 1.0, 0.2), config)
    assert fallen is not None and "mean top score 0.200 < 0.3 x 0.900" in fallen
    empty_place = DetectionStats(100, rate=0.0, mean_top_score=0.3)
    assert collapse_problem(empty_place, DetectionStats(100, 0.0, 0.25), config) is None
    window = StatsWindow(3, score=0.5)
    for scores in ([0.9, 0.6, 0.1], [], [0.4], [0.7]):
        window.add(np.array(scores))
    stats = window.stats()  # the newest three scans
    assert (stats.scans, stats.rate) == (3, 1 / 3)
    assert stats.mean_top_score == pytest.approx((0.0 + 0.4 + 0.7) / 3)


def test_the_deploy_files_spell_out_the_probation() -> None:
    robot = load_config(EdgeConfig, path=DEPLOY / "edge.yaml", environ={}).probation
    assert robot == ProbationConfig()  # the annotated example is the defaults
    demo = load_config(EdgeConfig, path=DEPLOY / "demo-edge.yaml", environ={}).probation
    assert (demo.every_k, demo.cpu_share, demo.min_scans, demo.watch_scans) == (1, 0.6, 20, 20)
    with pytest.raises(ValueError, match="max_scans"):
        ProbationConfig(min_scans=50, max_scans=10)


# ---------------------------------------------------------------- live


@dataclass
class Heard:
    """What a session on the link hears from the edge and the trainer."""

    events: list[ModelEvent] = field(default_factory=list)
    detections: list[DetectionsMsg] = field(default_factory=list)
    announces: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def listen(self, session: zenoh.Session) -> list[zenoh.Subscriber[None]]:
        return [
            session.declare_subscriber(keys.robot_events(ROBOT), self._event),
            session.declare_subscriber(keys.robot_detections(ROBOT), self._detection),
            session.declare_subscriber(keys.model_announce(CHANNEL), self._announce),
        ]

    def kinds(self, version: int) -> list[str]:
        with self.lock:
            return [e.kind for e in self.events if e.version == version]

    def event(self, kind: str, version: int) -> ModelEvent | None:
        with self.lock:
            return next((e for e in self.events if (e.kind, e.version) == (kind, version)), None)

    def versions(self) -> list[int | None]:
        with self.lock:
            return [d.model_version for d in self.detections]

    def _event(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.events.append(ModelEvent.decode(sample.payload.to_bytes()))

    def _detection(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.detections.append(DetectionsMsg.decode(sample.payload.to_bytes()))

    def _announce(self, sample: zenoh.Sample) -> None:
        Announce.decode(SignedMessage.decode(sample.payload.to_bytes()).body)
        with self.lock:
            self.announces += 1


def served(trainer: StubTrainer, version: int, model: TinyModel) -> TinyModel:
    trainer.serve(version, model)
    return model


def committed_version(config: EdgeConfig) -> int | None:
    """The committed version, read as a restart would read it (a ModelCache of its own
    would clear the agent's stores in progress as leftovers of a crash)."""
    pointer = config.cache_dir / COMMITTED_FILE
    return int(json.loads(pointer.read_bytes())["version"]) if pointer.exists() else None


def every_scan_detected(stats: EdgeStats) -> bool:
    """Every scan the loop took got the running version's detections (or had no model yet,
    or was a bad scan): none was lost to the shadow."""
    return stats.scans_taken == (
        stats.scans_detected + stats.scan_errors + stats.scans_without_model
    )


@pytest.fixture
def stub(zenoh_link: ZenohLink, signing_keys: Keys) -> Iterator[tuple[StubTrainer, Heard]]:
    heard = Heard()
    with zenoh.open(bus.zenoh_config(zenoh_link.listener)) as session:
        trainer = StubTrainer(session, signing_keys.trainer)
        subscribers = heard.listen(session)
        yield trainer, heard
        for s in subscribers:
            s.undeclare()  # type: ignore[no-untyped-call]
        trainer.close()


def test_a_version_no_worse_takes_over_after_its_probation_and_the_newest_one_wins(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    stub: tuple[StubTrainer, Heard],
    signing_keys: Keys,
) -> None:
    trainer, heard = stub
    key = signing_keys.trainer
    v1 = served(trainer, 1, edited(key, nudged(0.0)))
    v2 = served(trainer, 2, tiny_model(2, key, poisoned=True))  # NaN scores in shadow
    v3 = served(trainer, 3, edited(key, nudged(1e-6)))
    v4 = served(trainer, 4, edited(key, nudged(2e-6)))
    config = edge_config(tmp_path, zenoh_link, signing_keys, probation=PROBATION)
    trainer.announce(1, v1.sha256)
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert wait_until(lambda: heard.event("activated", 1) is not None, WAIT_S)
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: heard.event("probation_refused", 2) is not None, WAIT_S)
        trainer.announce(3, v3.sha256)
        trainer.announce(4, v4.sha256)  # handed over while v3 is (or would be) on probation
        assert wait_until(lambda: heard.event("activated", 4) is not None, WAIT_S), agent.stats()
        during = agent.stats()
        assert wait_until(lambda: committed_version(config) == 4, WAIT_S)  # after its watch
    stats = agent.stats()

    refused = heard.event("probation_refused", 2)
    assert refused is not None and "failed in shadow" in refused.reason
    assert "non-finite" in refused.reason and refused.channel == CHANNEL
    assert heard.kinds(2) == ["probation_started", "probation_refused"]
    assert "activated" not in heard.kinds(3)  # replaced on probation by the newer v4
    assert heard.kinds(4) == ["probation_started", "probation_passed", "activated"]
    passed = heard.event("probation_passed", 4)
    assert passed is not None and "no significant loss" in passed.reason
    assert passed.figures["difference"] == 0.0 and passed.figures["scans"] >= PROBATION.min_scans
    assert passed.figures["people"] >= PROBATION.min_people
    # v1 gave every detection until v4 took over; no scan was missed meanwhile.
    versions = heard.versions()
    switch = versions.index(4)
    assert set(versions[:switch]) == {1} and set(versions[switch:]) == {4}
    assert switch >= PROBATION.min_scans  # v1's detections of every shadow scan came first
    assert during.shadow_scans >= PROBATION.min_scans and every_scan_detected(stats)
    assert stats.model_version == 4 and stats.probation_version is None


def test_a_staged_version_goes_on_probation_on_its_canary_and_a_halt_recalls_it_at_once(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    stub: tuple[StubTrainer, Heard],
    signing_keys: Keys,
) -> None:
    trainer, heard = stub
    key = signing_keys.trainer
    v1 = served(trainer, 1, edited(key, nudged(0.0)))
    v2 = served(trainer, 2, edited(key, nudged(1e-6)))
    config = edge_config(tmp_path, zenoh_link, signing_keys, probation=PROBATION)
    trainer.announce(1, v1.sha256, by_operator=True)  # an operator rolled the channel back
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert wait_until(lambda: heard.event("activated", 1) is not None, WAIT_S)
        # A round's version staged on this robot: on probation, whoever chose the active one.
        staged = StagedVersion(2, v2.sha256, (ROBOT, "r2"))
        trainer.announce(1, v1.sha256, by_operator=True, staged=staged)
        assert wait_until(lambda: heard.event("activated", 2) is not None, WAIT_S)
        # Another canary failed it: the rollout halts and recalls this one to v1 at once.
        trainer.announce(1, v1.sha256, recalled=(ROBOT, "r2"))
        assert wait_until(lambda: heard.kinds(1).count("activated") == 2, WAIT_S)
    stats = agent.stats()

    assert heard.kinds(2) == ["probation_started", "probation_passed", "activated"]
    assert heard.kinds(1) == ["activated", "activated"]  # back without a probation
    assert stats.model_version == 1 and stats.probation_version is None
    versions = heard.versions()
    back = len(versions) - versions[::-1].index(2)  # after v2's last detections
    assert set(versions[versions.index(2) : back]) == {2} and set(versions[back:]) == {1}
    assert every_scan_detected(stats)


def test_a_collapsed_version_is_rolled_back_to_the_last_known_good_and_held_back(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    stub: tuple[StubTrainer, Heard],
    signing_keys: Keys,
) -> None:
    trainer, heard = stub
    key = signing_keys.trainer
    v1 = served(trainer, 1, edited(key, nudged(0.0)))
    v2 = served(trainer, 2, edited(key, collapsed))
    v3 = served(trainer, 3, edited(key, nudged(1e-6)))
    # No probation: the watch alone must catch it (a collapse the cameras' views never show
    # would pass a probation too).
    watch_only = PROBATION.model_copy(update={"enabled": False})
    config = edge_config(tmp_path, zenoh_link, signing_keys, probation=watch_only)

    def committed() -> int | None:
        return committed_version(config)

    def detected_by(version: int) -> int:
        return heard.versions().count(version)

    def lately(version: int) -> int:
        """Detections by ``version`` since another version's last one."""
        versions = heard.versions()
        return next((i for i, v in enumerate(reversed(versions)) if v != version), len(versions))

    trainer.announce(1, v1.sha256)
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert wait_until(lambda: detected_by(1) >= watch_only.watch_scans, WAIT_S)
        assert committed() == 1
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: heard.event("rolled_back_collapse", 2) is not None, WAIT_S)
        assert committed() == 1  # a watched version is committed only after its watch
        for _ in range(2):  # the channel still names v2 (as its heartbeats would): held back
            trainer.announce(2, v2.sha256)
        # A newer version is taken as usual, and watched once v1 has a baseline again.
        assert wait_until(lambda: lately(1) >= watch_only.watch_scans, WAIT_S)
        trainer.announce(3, v3.sha256)
        assert wait_until(lambda: committed() == 3, WAIT_S)
        trainer.announce(2, v2.sha256, by_operator=True)  # an operator chooses it: taken
        assert wait_until(lambda: detected_by(2) >= 2 * watch_only.watch_scans, WAIT_S)
    stats = agent.stats()

    rolled = heard.event("rolled_back_collapse", 2)
    assert rolled is not None and "collapsed" in rolled.reason and "back to v1" in rolled.reason
    assert rolled.figures["rate"] == 0.0 and rolled.figures["baseline_rate"] > 0.0
    assert rolled.figures["mean_top_score"] < 1e-6 < rolled.figures["baseline_mean_top_score"]
    assert heard.kinds(2) == ["activated", "rolled_back_collapse", "activated"]
    assert heard.kinds(3) == ["activated"]  # watched and passed: the check spares a good one
    activated = heard.event("activated", 3)
    assert activated is not None and "watched before it is committed" in activated.reason
    versions = heard.versions()
    first, back = versions.index(2), versions.index(1, versions.index(2))
    assert back - first == watch_only.watch_scans  # the collapsed version ran its watch only
    assert set(versions[back : versions.index(3)]) == {1}
    assert committed() == 2 and stats.model_version == 2  # the operator's choice is final
    assert every_scan_detected(stats)


def test_a_worse_version_is_refused_on_probation_and_the_trainer_marks_it(
    tmp_path: Path, zenoh_link: ZenohLink, zenoh_router: ZenohRouter, signing_keys: Keys
) -> None:
    # Three parties (trainer, edge, operator) meet through a router, as a fleet does.
    client = zenoh_router.clients[0]
    private, public = write_keypair(tmp_path / "keys", "trainer")
    operator_private, operator_public = write_keypair(tmp_path / "keys", "operator")
    trainer_config = TrainerServiceConfig(
        name="t1",
        channels=(CHANNEL,),
        data_dir=tmp_path / "trainer",
        signing_key=private,
        operator_keys=(operator_public,),
        unsigned_robots=(ROBOT,),
        truth_robots=(ROBOT,),
        init_model=SHIPPED,
        zenoh=client,
        device="cpu",
        announce_interval_s=0.5,
    )
    config = edge_config(
        tmp_path,
        zenoh_link,
        signing_keys,
        zenoh=client,
        trusted_keys=(public,),
        probation=PROBATION,
    )
    worse = edited(None, displaced).write(tmp_path / "displaced")
    heard = Heard()
    with (
        zenoh.open(bus.zenoh_config(zenoh_router.router)),
        TrainerService(trainer_config) as service,
        bus.open_session(client) as operator,
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
    ):
        subscribers = heard.listen(operator)
        registry = service.registry.channel(CHANNEL)
        with EdgeAgent(config, session, source) as agent:
            assert wait_until(lambda: heard.event("activated", 1) is not None, WAIT_S)
            # A round's candidate, published as a round would (an activation, not a rollback).
            manifest = parse_manifest((worse / "manifest.json").read_bytes())
            version = registry.add_version(worse, manifest, DataWindow(robots=(ROBOT,)))
            registry.activate(version, by="t1", reason="a round's candidate")
            assert wait_until(lambda: heard.event("probation_refused", 2) is not None, WAIT_S)
            assert wait_until(lambda: any(e.action == "refused" for e in registry.audit()), 10.0)
            seen = heard.announces
            assert wait_until(lambda: heard.announces >= seen + 3, 10.0)  # still announced
            shown = format_reply(
                query_registry(operator, CHANNEL, RegistryRequest(op="show", version=2), 10.0),
                "show",
                2,
            )
            # An operator who rolls the channel back and forth to it overrules the robot.
            operator_key = load_private_key(operator_private)
            for target in (1, 2):
                rollback = RegistryRequest(op="rollback", version=target)
                signed = sign_request(rollback, CHANNEL, operator_key)
                query_registry(operator, CHANNEL, signed, 10.0)
            assert wait_until(lambda: heard.event("activated", 2) is not None, WAIT_S)
        stats = agent.stats()
        for s in subscribers:
            s.undeclare()  # type: ignore[no-untyped-call]

    refused = heard.event("probation_refused", 2)
    assert refused is not None and "worse by more than 0" in refused.reason
    assert refused.figures["candidate_ap"] < refused.figures["reference_ap"]
    assert refused.figures["low"] < 0.0 and refused.figures["scans"] >= PROBATION.min_scans
    assert heard.kinds(2) == ["probation_started", "probation_refused", "activated"]
    versions = heard.versions()
    took_over = versions.index(2)
    assert set(versions[:took_over]) == {1}  # v1 detected every scan while v2 was refused
    assert took_over >= PROBATION.min_scans and every_scan_detected(stats)
    marks = [e for e in registry.audit() if e.action == "refused"]
    assert [(e.robot, e.to_version, e.by) for e in marks] == [(ROBOT, 2, f"robot {ROBOT}")]
    assert "probation_refused: AP0.5" in marks[0].reason
    assert f"{ROBOT} refused version 2 (by robot {ROBOT}): probation_refused" in shown
    assert "their own reports" in shown
