"""The edge agent over real Zenoh on 127.0.0.1 against a test trainer: swaps, refusals, uplink.

The test trainer (``tests.edge.stub_trainer``) is a Zenoh session in the test that serves an
Announce and WeightsBundles from queryables, puts announcements, and listens to what the
edge publishes. New versions run at once here; probation is ``test_probation.py``'s.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
from collections import Counter
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from pydantic import ValidationError

from common.data.dataset import read_frames
from common.data.mcaplog import McapLog
from common.data.runlog import TOPIC_DETECTIONS, TOPIC_EVENTS, TOPIC_TRACKS
from common.data.sensors import Rig
from common.perception.int8 import INT8_FILE, INT8_INFO_FILE, Int8Info, quantised_ops, read_int8
from common.perception.onnx_backend import read_onnx
from common.perception.tracking.tracker import TrackerParams
from common.perception.weights import ScanGeometry, read_manifest
from common.shutdown import EXIT_WORKER_DIED
from common.sim.export import write_sequence
from common.sim.scenarios import budget_robot, drow_like
from common.sim.simulation import SequenceSimulator, simulate_frames
from common.wire import bus, keys
from common.wire.control import sign_message
from common.wire.messages import FrameAck, Keyframe, TracksMsg
from edge.agent import EdgeAgent
from edge.cache import ModelCache
from edge.config import EdgeConfig, LogConfig, SourceConfig, TrackingConfig
from edge.main import open_source, resolve_config, run
from edge.sources import SimSource, Source, SourceFrame
from edge.uplink import KeyframeDecimator, Outbox, OutboxStore
from tests.clock import ManualClock
from tests.edge.stub_trainer import CHANNEL, ROBOT, Keys, StubTrainer, edge_config
from tests.edge.tiny_models import TinyModel, tiny_model
from tests.hermetic import ZenohLink, endpoint, hermetic, wait_until


def logged_topics(segments: list[Path]) -> Counter[str]:
    counts: Counter[str] = Counter()
    for path in segments:
        with McapLog(path) as log:
            counts.update(m.topic for m in log.messages())
    return counts


def has_event_about(trainer: StubTrainer, version: int) -> bool:
    return any(e.version == version for e in trainer.events)


def versions_seen(trainer: StubTrainer, version: int | None) -> int:
    return sum(d.model_version == version for d in trainer.detections)


def test_swaps_to_a_new_signed_version_without_missing_a_scan_then_restarts_from_it(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    robots_lidar = ScanGeometry.of_lidar(budget_robot().rig.lidar)
    v1 = tiny_model(1, signing_keys.trainer, geometry=robots_lidar)
    initial = tiny_model(0, None).write(tmp_path / "initial")
    config = edge_config(tmp_path, zenoh_link, signing_keys, initial_model=initial)
    with (
        zenoh.open(bus.zenoh_config(zenoh_link.listener)) as trainer_session,
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
    ):
        trainer = StubTrainer(trainer_session, signing_keys.trainer)
        trainer.serve(1, v1)
        with EdgeAgent(config, session, source) as agent:
            assert wait_until(lambda: versions_seen(trainer, None) >= 3, 20)
            assert trainer.announce_queries >= 1
            trainer.announce(1, v1.sha256)
            assert wait_until(lambda: versions_seen(trainer, 1) >= 3, 20)
            # A trainer that appears (a restarted one, say) is told what runs here.
            appeared = StubTrainer(trainer_session, signing_keys.trainer, name="restarted")
            assert wait_until(lambda: bool(trainer.events_of("running")), 10)
            appeared.close()
        stats = agent.stats()
        assert wait_until(lambda: len(trainer.detections) == stats.scans_detected, 2)
        trainer.close()

    assert [(e.kind, e.version) for e in trainer.events] == [
        ("started", None),
        ("activated", 1),
        ("running", 1),
    ]
    assert trainer.events[-1].sha256 == v1.sha256
    assert stats.scans_taken == stats.scans_detected > 0  # every scan the loop took
    assert stats.rested_s == 0.0  # detector_duty 1: the loop never rests
    versions = [d.model_version for d in trainer.detections]
    switch = versions.index(1)
    assert set(versions[:switch]) == {None} and set(versions[switch:]) == {1}
    stamps = [d.stamp_ns for d in trainer.detections]
    assert stamps == sorted(stamps)
    assert stats.swaps == 1 and stats.last_activation_ms is not None
    assert stats.loop_overhead_ms_p50 is not None  # its size is bench.ros2_latency's
    committed = ModelCache(config.cache_dir).committed()
    assert committed is not None and (committed.version, committed.sha256) == (1, v1.sha256)
    logged = logged_topics(agent.log_segments)
    assert logged["/scan/raw"] == stats.frames_read  # every scan, also those not detected
    assert logged[TOPIC_DETECTIONS] == stats.scans_detected and logged[TOPIC_EVENTS] == 3
    replayed = [f for path in agent.log_segments for f in read_frames(path)]
    assert len(replayed) == stats.frames_read and any(f.boxes for f in replayed)

    # The trainer is gone: a restarted edge without an initial model runs what it committed.
    restart = config.model_copy(update={"initial_model": None})
    with (
        open_source(restart.source) as source,
        bus.open_session(restart.zenoh) as session,
        EdgeAgent(restart, session, source) as restarted,
    ):
        assert restarted.stats().model_version == 1
        assert wait_until(lambda: restarted.stats().scans_detected >= 2, 10)


def test_tracks_of_every_detected_scan_are_published_and_logged_in_the_scans_frame(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    initial = tiny_model(0, None).write(tmp_path / "initial")
    # Every detection a track at once: the tiny model's scores say nothing about people.
    tracking = TrackingConfig(tracker=TrackerParams(min_score=0.0, confirm_hits=1))
    source = SourceConfig(preset="budget-robot", seed=1, seconds=3.0)
    config = edge_config(
        tmp_path, zenoh_link, signing_keys, initial_model=initial, source=source, tracking=tracking
    )
    heard: list[bytes] = []
    with zenoh.open(bus.zenoh_config(zenoh_link.listener)) as trainer_session:
        trainer = StubTrainer(trainer_session, signing_keys.trainer)
        tracks_sub = trainer_session.declare_subscriber(
            keys.robot_tracks(ROBOT), lambda sample: heard.append(sample.payload.to_bytes())
        )
        with (
            open_source(config.source) as sensors,
            bus.open_session(config.zenoh) as session,
            EdgeAgent(config, session, sensors) as agent,
        ):
            assert agent.wait(60)
            stats = agent.stats()
            assert wait_until(
                lambda: len(heard) == len(trainer.detections) == stats.scans_tracked, 5
            )
        tracks_sub.undeclare()  # type: ignore[no-untyped-call]
        trainer.close()

    assert stats.scans_tracked == stats.scans_detected >= 2
    assert stats.tracking_ms_p50 is not None
    messages = [TracksMsg.decode(data) for data in heard]
    # One message per detected scan, at the scan's stamp, whatever scans the slot dropped.
    assert [m.stamp_ns for m in messages] == [d.stamp_ns for d in trainer.detections]
    assert all(m.frame_id == "laser" and m.odom_pose is not None for m in messages)
    assert all(m.robot == ROBOT and m.model_version is None for m in messages)
    # Each detection went to a track of its own, assigned or born.
    pairs = list(zip(messages, trainer.detections, strict=True))
    assert all(len(m.ids) >= len(d.scores) for m, d in pairs)
    assert sum(len(m.ids) for m in messages) > 0
    assert logged_topics(agent.log_segments)[TOPIC_TRACKS] == stats.scans_tracked


def test_tracking_off_publishes_no_tracks(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    initial = tiny_model(0, None).write(tmp_path / "initial")
    config = edge_config(
        tmp_path,
        zenoh_link,
        signing_keys,
        initial_model=initial,
        tracking=TrackingConfig(enabled=False),
    )
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert wait_until(lambda: agent.stats().scans_detected >= 3, 20)
        stats = agent.stats()
    assert stats.scans_tracked == 0 and stats.tracking_ms_p50 is None
    assert logged_topics(agent.log_segments)[TOPIC_TRACKS] == 0


def test_a_detector_on_a_duty_cycle_rests_as_long_as_it_worked(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    initial = tiny_model(0, None).write(tmp_path / "initial")
    config = edge_config(
        tmp_path, zenoh_link, signing_keys, initial_model=initial, detector_duty=0.5
    )
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert wait_until(lambda: agent.stats().scans_detected >= 3, 20)
        stats = agent.stats()
    # At duty 0.5 it rests as long as each scan took, at least its detector call.
    assert stats.detector_ms_p50 is not None
    assert stats.rested_s >= 0.5 * stats.scans_detected * stats.detector_ms_p50 / 1e3 > 0.0


def corrupted(model: TinyModel) -> TinyModel:
    flipped = bytearray(model.weights)
    flipped[-1] ^= 0xFF
    return replace(model, weights=bytes(flipped))


def reply_garbage(query: zenoh.Query) -> None:
    with query:
        query.reply(keys.model_announce(CHANNEL), b"{not json")


def test_bad_weights_and_garbage_never_run_while_detections_continue(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    key, rogue = signing_keys.trainer, signing_keys.rogue
    other_lidar = ScanGeometry.of_lidar(drow_like().rig.lidar)  # 450 beams, not the robot's 400
    # Bytes that are not the announced version's may be a rogue replier's: fetched again
    # later, never refused. Signed, genuine bytes that cannot run here are refused.
    offers = {
        2: (corrupted(tiny_model(2, key)), "fetch_failed", "the manifest is of weights"),
        3: (tiny_model(3, None), "fetch_failed", "unsigned"),
        4: (tiny_model(4, rogue), "fetch_failed", "unknown key"),
        5: (tiny_model(5, key, geometry=other_lidar), "refused", "450 beams"),
        6: (tiny_model(6, key, poisoned=True), "fallback", "non-finite detections"),
    }
    for version, (model, _, _) in offers.items():
        trainer.serve(version, model)
    trainer.bundles[7] = b"RTWB garbage"
    another = trainer.session.declare_queryable(keys.model_announce(CHANNEL), reply_garbage)
    initial = tiny_model(0, key).write(tmp_path / "initial")  # signed: checked at start
    config = edge_config(tmp_path, zenoh_link, signing_keys, initial_model=initial)
    trainer.announce(2, offers[2][0].sha256)  # before the edge starts: it must ask for it
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        for version, (model, kind, reason) in offers.items():
            if version != 2:
                trainer.announce(version, model.sha256)
            assert wait_until(partial(has_event_about, trainer, version), 10)
            assert trainer.events[-1].kind == kind and reason in trainer.events[-1].reason
        trainer.announce(7, "0" * 64)
        assert wait_until(
            lambda: any(e.version == 7 for e in trainer.events_of("fetch_failed")), 10
        )
        for key_expr in (keys.model_announce(CHANNEL), keys.robot_acks(ROBOT)):
            trainer.session.put(key_expr, b"\x00 not a message")
        seen = len(trainer.detections)
        assert wait_until(lambda: len(trainer.detections) >= seen + 3, 10)
        garbage = {"garbage_announce", "garbage_announce_reply", "garbage_ack"}
        assert wait_until(lambda: garbage <= agent.stats().drops.keys())
    stats = agent.stats()
    another.undeclare()  # type: ignore[no-untyped-call]

    assert stats.model_version is None and stats.model_sha256 is not None
    assert {d.model_version for d in trainer.detections} == {None}
    assert stats.scans_taken == stats.scans_detected  # v6's scan was redone by the initial model
    assert stats.detector_errors == 1 and stats.swaps == 1
    assert stats.drops["garbage_weights_reply"] == 2  # first try and one retry
    assert stats.drops["forged_weights_reply"] == 3  # versions 2, 3 and 4
    assert [e.kind for e in trainer.events].count("activated") == 0
    assert ModelCache(config.cache_dir).versions() == []  # refused weights never stored


def test_the_onnx_file_travels_signed_and_runs_and_a_tampered_one_never_runs(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    key = signing_keys.trainer
    robots_lidar = ScanGeometry.of_lidar(budget_robot().rig.lidar)
    good = tiny_model(1, key, geometry=robots_lidar, onnx=True)
    assert good.onnx is not None
    flipped = bytearray(good.onnx)
    flipped[len(flipped) // 2] ^= 0xFF
    offers = {
        # The signed manifest names other ONNX bytes than the bundle carries.
        2: (replace(tiny_model(2, key, onnx=True), onnx=bytes(flipped)), "ONNX sha256"),
        # ONNX bytes beside a manifest that names none: nothing signed them.
        3: (replace(tiny_model(3, key), onnx=good.onnx), "does not name"),
    }
    for version, (model, _) in offers.items():
        trainer.serve(version, model)
    trainer.serve(1, good)
    initial = tiny_model(0, key).write(tmp_path / "initial")
    config = edge_config(tmp_path, zenoh_link, signing_keys, initial_model=initial)
    config = config.model_copy(update={"precision": "onnx"})
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source),
    ):
        for version, (model, reason) in offers.items():
            trainer.announce(version, model.sha256)
            assert wait_until(partial(has_event_about, trainer, version), 10)
            # Not the signed bytes: perhaps a rogue's reply, so tried again later.
            last = trainer.events[-1]
            assert last.kind == "fetch_failed" and reason in last.reason
        trainer.announce(1, good.sha256)
        assert wait_until(lambda: versions_seen(trainer, 1) >= 3, 20)

    kinds = ["started", "fetch_failed", "fetch_failed", "activated"]
    assert [e.kind for e in trainer.events] == kinds
    [entry] = ModelCache(config.cache_dir).versions()  # tampered bundles never stored
    assert (entry.version, entry.sha256) == (1, good.sha256)
    # The file that ran is the one that travelled, beside the weights with its onnx.json.
    assert read_onnx(entry.directory, read_manifest(entry.directory)) == good.onnx


def test_an_int8_edge_quantises_a_channel_version_on_its_own_scans_once(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    robots_lidar = ScanGeometry.of_lidar(budget_robot().rig.lidar)
    v1 = tiny_model(1, signing_keys.trainer, geometry=robots_lidar, onnx=True)  # no int8 file
    trainer.serve(1, v1)
    config = edge_config(
        tmp_path, zenoh_link, signing_keys, precision="onnx-int8", int8_calibration_scans=4
    )
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        # Announced before the scans came in, it waits for them (the trainer's heartbeats
        # bring the next try), then runs quantised.
        trainer.announce(1, v1.sha256)

        def quantised_and_running() -> bool:
            trainer.heartbeat()
            return versions_seen(trainer, 1) >= 3

        assert wait_until(quantised_and_running, 60)
        assert agent.stats().model_version == 1
    [entry] = ModelCache(config.cache_dir).versions()
    info = Int8Info.model_validate_json((entry.directory / INT8_INFO_FILE).read_bytes())
    assert info.recipe.calibration == "the latest 4 scans of r1" and info.recipe.scans == 4
    int8 = read_int8(entry.directory, read_manifest(entry.directory))
    assert quantised_ops(int8).get("QuantizeLinear", 0) > 0  # a QDQ file, not the fp32 one
    made = (entry.directory / INT8_FILE).stat().st_mtime_ns
    assert not trainer.events_of("refused")

    # A restart runs the cached version's int8 file at once, as it was made.
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as restarted,
    ):
        assert restarted.stats().model_version == 1
    assert (entry.directory / INT8_FILE).stat().st_mtime_ns == made


def test_keyframes_are_uplinked_at_the_configured_rate_and_resent_until_acked(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    source_config = SourceConfig(preset="budget-robot", seed=2, seconds=3.0, speed=3.0)
    config = edge_config(
        tmp_path,
        zenoh_link,
        signing_keys,
        source=source_config,
        ack_timeout_s=0.3,
        keyframe_history=3,
    )
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        assert agent.wait(10)
        assert wait_until(lambda: resent_all(trainer, 6), 10)
        # Acks the edge cannot attribute to a trusted trainer key lose no frame.
        forged = FrameAck(robot=ROBOT, boot=agent.boot, seqs=tuple(range(6))).encode()
        trainer.session.put(keys.robot_acks(ROBOT), sign_message(forged, signing_keys.rogue))
        trainer.session.put(keys.robot_acks(ROBOT), forged)  # a bare one
        assert wait_until(lambda: agent.stats().drops.get("untrusted_ack") == 1, 5)
        assert wait_until(lambda: agent.stats().drops.get("garbage_ack") == 1, 5)
        assert agent.stats().outbox_pending == 6
        trainer.ack("another-boot", (0, 1, 2))
        trainer.ack(agent.boot, tuple(range(6)))
        assert wait_until(lambda: agent.stats().outbox_pending == 0, 5)
        assert wait_until(lambda: "ack_of_other_boot" in agent.stats().drops, 5)
    stats = agent.stats()

    first = {k.seq: k for k in reversed(trainer.keyframes)}
    stamps = [first[seq].frame.scan.stamp_ns for seq in range(6)]
    assert [b - a for a, b in itertools.pairwise(stamps)] == [500_000_000] * 5  # 2 Hz, sensor time
    assert {(k.robot, k.boot) for k in trainer.keyframes} == {(ROBOT, agent.boot)}
    assert all(k.rig == budget_robot().rig for k in trainer.keyframes)
    assert any(k.frame.boxes for k in first.values()) and all(k.frame.truth for k in first.values())
    assert (stats.keyframes, stats.keyframes_acked) == (6, 6)
    assert stats.keyframes_resent >= 6 and stats.keyframes_evicted == 0
    # Each carries the 3 scans before it (the first scan of the run has none before it).
    assert first[0].frame.history is None
    for seq in range(1, 6):
        history = first[seq].frame.history
        assert history is not None and len(history) == 3
        spacing = np.diff([*history.stamps_ns, stamps[seq]])
        assert (spacing == spacing[0]).all() and spacing[0] == 100_000_000  # 10 Hz, no gap
    assert stats.frames_read == 30 and stats.scans_without_model == stats.scans_taken


def resent_all(trainer: StubTrainer, count: int) -> bool:
    """Keyframes 0..count-1 each arrived at least twice."""
    receipts = Counter(k.seq for k in trainer.keyframes)
    return sorted(receipts) == list(range(count)) and min(receipts.values()) >= 2


def test_keyframes_not_acked_before_a_restart_are_sent_after_it(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    # The edge listens and the trainer, when there is one, connects: the edge runs alone.
    source_config = SourceConfig(preset="budget-robot", seed=2, seconds=3.0, speed=3.0)
    config = edge_config(
        tmp_path,
        zenoh_link,
        signing_keys,
        source=source_config,
        zenoh=zenoh_link.listener,
        ack_timeout_s=0.3,
    )
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as first,
    ):
        assert first.wait(10)  # six keyframes sent to nobody
    assert first.stats().keyframes_acked == 0
    assert len(list(config.outbox_path.iterdir())) == 6  # every one, once it stopped
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as restarted,
    ):
        assert restarted.boot != first.boot and restarted.wait(10)
        with zenoh.open(bus.zenoh_config(zenoh_link.connector)) as trainer_session:
            trainer = StubTrainer(trainer_session, signing_keys.trainer)  # up after the restart
            both = {first.boot: set(range(6)), restarted.boot: set(range(6))}

            def arrived() -> dict[str, set[int]]:
                return {b: set(stamps_by_seq(trainer, b)) for b in both}

            assert wait_until(lambda: arrived() == both, 10), arrived()
            trainer.ack(first.boot, tuple(range(6)))
            assert wait_until(lambda: restarted.stats().outbox_pending == 6, 5)
            trainer.ack(restarted.boot, tuple(range(6)))
            assert wait_until(lambda: restarted.stats().outbox_pending == 0, 5)
            assert wait_until(lambda: not any(config.outbox_path.iterdir()), 5)
            trainer.close()
    assert restarted.stats().keyframes_acked == 12
    assert "ack_of_other_boot" not in restarted.stats().drops
    # The first boot's keyframes are its run's: the same simulated one as the second's.
    assert stamps_by_seq(trainer, first.boot) == stamps_by_seq(trainer, restarted.boot)


def stamps_by_seq(trainer: StubTrainer, boot: str) -> dict[int, int]:
    return {k.seq: k.frame.scan.stamp_ns for k in trainer.keyframes if k.boot == boot}


class GlitchingSource(Source):
    """The simulator, but every other scan arrives one beam short (a driver glitch)."""

    def __init__(self, inner: SimSource) -> None:
        self._inner = inner
        self._count = 0

    @property
    def rig(self) -> Rig:
        return self._inner.rig

    @property
    def exhausted(self) -> bool:
        return self._inner.exhausted

    def read(self, timeout: float | None = None) -> SourceFrame | None:
        item = self._inner.read(timeout)
        if item is None:
            return None
        self._count += 1
        if self._count % 2:
            return item
        scan = replace(item.frame.scan, ranges=item.frame.scan.ranges[:-1])
        return SourceFrame(replace(item.frame, scan=scan), item.rig)

    def close(self) -> None:
        self._inner.close()


def test_bad_scans_are_counted_and_skipped(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    initial = tiny_model(0, None).write(tmp_path / "initial")
    config = edge_config(tmp_path, zenoh_link, signing_keys, initial_model=initial)
    source = GlitchingSource(SimSource(budget_robot(), seed=3, seconds=2.0, speed=2.0))
    with (
        source as glitching,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, glitching) as agent,
    ):
        assert agent.wait(15)
    stats = agent.stats()
    assert stats.scan_errors >= 1 and stats.scans_detected >= 1
    assert stats.scans_taken == stats.scans_detected + stats.scan_errors
    assert stats.drops["bad_scan"] == stats.scan_errors


def test_config_layers_over_the_deploy_example() -> None:
    example = Path(__file__).resolve().parents[2] / "deploy" / "edge.yaml"
    environ = {"RANGETEACH_EDGE_ROBOT": "r5", "RANGETEACH_EDGE_SOURCE__SEED": "5"}
    argv = [
        "--config",
        str(example),
        "--robot",
        "r7",
        "--speed",
        "3",
        "--connect",
        "tcp/10.0.0.2:7447",
    ]
    config = resolve_config(argv, environ)
    assert config.robot == "r7"  # the command line beats the environment
    assert config.source.seed == 5  # the environment beats the file
    assert (config.source.speed, config.zenoh.connect) == (3.0, ("tcp/10.0.0.2:7447",))
    assert config.zenoh.config_file == Path("deploy/zenoh-peer-loopback.json5")  # the file
    assert config.keyframe_hz == 2.0 and config.keep_versions == 3
    assert config.tracking == TrackingConfig()  # the example spells out the defaults
    with pytest.raises(ValidationError, match="replay needs files"):
        resolve_config(["--source", "replay"], {})
    with pytest.raises(ValidationError, match="robot"):
        resolve_config(["--robot", "r1/*"], {})


def test_sigterm_stops_the_agent_and_finishes_its_log(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    config = edge_config(tmp_path, zenoh_link, signing_keys)  # no model: nothing to compute
    logs = tmp_path / "logs"

    def terminate_once_logging() -> None:
        # Handlers are installed before the agent starts, so a log file proves they are.
        if wait_until(lambda: any(logs.glob("*.mcap.part")), 20):
            os.kill(os.getpid(), signal.SIGTERM)

    killer = threading.Thread(target=terminate_once_logging)
    killer.start()
    assert run(config) == 0
    killer.join()
    files = sorted(logs.iterdir())
    assert files and all(f.suffix == ".mcap" for f in files)  # finished, no .part left
    assert sum(1 for path in files for _ in read_frames(path)) > 0
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def corrupt_middle(path: Path) -> Path:
    """Garble bytes inside ``path``'s data (its chunk), past the header and calibration the
    replay source checks when it opens: the file reads as a dataset, then fails to."""
    data = bytearray(path.read_bytes())
    middle = len(data) // 3
    data[middle : middle + 2000] = bytes(b ^ 0x5A for b in data[middle : middle + 2000])
    path.write_bytes(bytes(data))
    return path


def test_a_worker_thread_that_dies_ends_edge_agent_with_exit_3(tmp_path: Path) -> None:
    preset = budget_robot()
    recording = tmp_path / "recording.mcap"
    write_sequence(recording, preset, list(SequenceSimulator(preset, 1, 0).run(1.0)), {})
    # Where ReplaySource opens it (the rig), the file is fine; its frames do not decompress.
    config = EdgeConfig(
        robot=ROBOT,
        channel=CHANNEL,
        source=SourceConfig(kind="replay", replay=(corrupt_middle(recording),)),
        zenoh=hermetic(listen=(endpoint(0),)),
        cache_dir=tmp_path / "cache",
        log=LogConfig(directory=tmp_path / "logs"),
    )
    config_file = tmp_path / "edge.yaml"
    config_file.write_text(yaml.safe_dump(config.model_dump(mode="json", exclude_defaults=True)))
    agent = subprocess.run(
        [sys.executable, "-m", "edge.main", "--config", str(config_file)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert agent.returncode == EXIT_WORKER_DIED == 3, agent.stderr[-3000:]
    assert "thread edge-source died, so the service stops" in agent.stderr
    assert "ZstdError" in agent.stderr  # the traceback says why
    assert "worker_deaths={'edge-source': 1}" in agent.stderr  # the final stats count it


def test_keyframes_keep_their_rate_whatever_the_lidar_rate() -> None:
    decimator = KeyframeDecimator(2.0)
    stamps = [round(i * 1e9 / 15) for i in range(15 * 30)]  # 30 s of a 15 Hz LiDAR
    picked = [s for s in stamps if decimator.due(s)]
    assert len(picked) == 60  # not 30 s / (8 / 15 s) = 56
    gaps = [b - a for a, b in itertools.pairwise(picked)]
    assert all(7e9 / 15 - 1 <= gap <= 8e9 / 15 + 1 for gap in gaps)  # 7 or 8 scans apart


def test_the_outbox_on_disk_holds_at_most_its_capacity_and_only_this_robots_keyframes(
    tmp_path: Path,
) -> None:
    rig = budget_robot().rig
    frames = simulate_frames(budget_robot(), seed=1, seconds=1.0)[:5]
    payloads = [Keyframe(ROBOT, "b1", seq, rig, f).encode() for seq, f in enumerate(frames)]
    store = OutboxStore(tmp_path / "outbox")
    outbox = Outbox(3, ack_timeout_s=1.0, store=store, stored=store.load(ROBOT)[0])
    for seq, payload in enumerate(payloads[:4]):
        outbox.add("b1", seq, payload)  # the fourth pushes the first out before it is stored
    assert outbox.persist() == []
    assert len(list(store.directory.iterdir())) == 3
    outbox.ack("b1", [2])
    assert outbox.persist() == [] and len(list(store.directory.iterdir())) == 2
    # What a restart finds: the two left, a temporary file a crash left, junk, another
    # robot's keyframe.
    (store.directory / ".000000000009.rtkf.x1y2.tmp").write_bytes(payloads[4][:10])
    (store.directory / "000000000010.rtkf").write_bytes(b"RTKF garbage")
    other = Keyframe("r2", "b9", 0, rig, frames[4]).encode()
    (store.directory / "000000000011.rtkf").write_bytes(other)
    stored, problems = store.load(ROBOT)
    assert [(k.boot, k.seq, k.payload) for k in stored] == [
        ("b1", 1, payloads[1]),
        ("b1", 3, payloads[3]),
    ]
    assert len(problems) == 2 and "not of r1" in problems[1]
    assert len(list(store.directory.iterdir())) == 2  # what can never be acked is gone
    smaller = Outbox(1, ack_timeout_s=1.0, store=store, stored=stored)  # outbox_size lowered
    assert [(o.boot, o.seq, o.resend) for o in smaller.take_due()] == [("b1", 3, False)]
    assert smaller.dropped == 1 and smaller.persist() == []
    assert [k.seq for k in store.load(ROBOT)[0]] == [3]
    assert smaller.add("b2", 0, Keyframe(ROBOT, "b2", 0, rig, frames[0]).encode()) == ("b1", 3)
    assert smaller.persist() == []
    assert [(k.order, k.boot, k.seq) for k in store.load(ROBOT)[0]] == [(4, "b2", 0)]


def test_a_full_outbox_makes_room_by_dropping_the_oldest() -> None:
    now = [0.0]
    outbox = Outbox(2, ack_timeout_s=1.0, clock=lambda: now[0])
    assert outbox.add("b", 0, b"a") is None and outbox.add("b", 1, b"b") is None
    assert outbox.add("b", 2, b"c") == ("b", 0) and outbox.dropped == 1
    assert [(o.seq, o.resend) for o in outbox.take_due()] == [(1, False), (2, False)]
    assert outbox.take_due() == []
    now[0] = 1.0
    assert [(o.seq, o.resend) for o in outbox.take_due()] == [(1, True), (2, True)]
    assert outbox.ack("b", [2, 2, 7]) == 1 and len(outbox) == 1


def test_resends_back_off_while_nobody_acks_and_start_over_when_a_trainer_appears() -> None:
    clock = ManualClock(0.0)
    outbox = Outbox(4, ack_timeout_s=1.0, resend_max_s=4.0, clock=clock)
    outbox.add("b", 0, b"a")
    sent_at = []
    for _ in range(61):  # 15 s, looking every 0.25 s
        if outbox.take_due():
            sent_at.append(clock())
        clock.advance(0.25)
    assert sent_at == [0.0, 1.0, 3.0, 7.0, 11.0, 15.0]  # 1, 2, 4, then the 4 s limit
    outbox.resend_now()  # a trainer appeared
    assert [o.resend for o in outbox.take_due()] == [True]
    clock.advance(1.0)
    assert len(outbox.take_due()) == 1  # the timeout again, not the limit
