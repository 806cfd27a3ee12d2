"""The trainer service's /metrics and /healthz over real HTTP, fed over real Zenoh on
127.0.0.1: frames received, spooled, acked and dropped, a round's outcome, duration and
version, a robot's refusal; a dead worker thread and a stuck ingest turn health to 503."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from common.metrics_server import MetricsConfig
from common.wire import bus, keys
from common.wire.messages import Keyframe, ModelEvent
from tests.disk_faults import FailingFsync
from tests.hermetic import free_port, wait_until
from tests.scrape import health, sample, scrape
from tests.trainer.test_service import (
    CHANNEL,
    FRAMES,
    ROBOT,
    client_session,
    connect,
    keyframes,
    make_config,
)
from trainer.rounds import RoundConfig
from trainer.service import TrainerService

__all__ = ["keyframes"]  # the fixture, shared with test_service.py
EPHEMERAL = MetricsConfig(listen="127.0.0.1:0")
NEVER = RoundConfig(min_new_frames=10**6, min_frames=10**6)
P = "rangeteach_trainer"


def test_the_metrics_are_what_the_service_received_spooled_acked_trained_and_marked(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    port = free_port()
    config = make_config(tmp_path, port).model_copy(update={"metrics": EPHEMERAL})
    with TrainerService(config) as service, client_session(port) as session:
        client = connect(session)
        address = service.metrics_address
        assert health(address) == (200, "ok\n")
        before = scrape(address)
        bus.put(session, keys.robot_frames(ROBOT), b"\x00garbage", Keyframe.ENCODING)
        for keyframe in keyframes:
            client.send(keyframe)
        client.send(keyframes[0])  # a resend: not spooled again, but acked again
        assert wait_until(lambda: len(service.results) == 1, 120.0), service.stats()
        assert wait_until(lambda: client.acked == set(range(FRAMES)), 10.0)
        v1 = service.registry.channel(CHANNEL).manifest(1).sha256
        event = ModelEvent("r9", 1, "probation_refused", 1, v1, "AP0.5 -0.2", channel=CHANNEL)
        bus.put(session, keys.robot_events("r9"), event.encode(), ModelEvent.ENCODING)
        assert wait_until(
            lambda: sample(scrape(address), f"{P}_refusals_total", channel=CHANNEL) == 1
        )
        after = scrape(address)
        [result] = service.results

    assert sample(before, f"{P}_frames_received_total") == 0
    assert sample(before, f"{P}_active_version", channel=CHANNEL) == 1
    assert sample(before, f"{P}_rounds_total", channel=CHANNEL, outcome="published") == 0
    assert sample(after, f"{P}_frames_received_total") == FRAMES + 2  # the garbage and resend
    assert sample(after, f"{P}_frames_spooled_total", robot=ROBOT) == FRAMES
    assert sample(after, f"{P}_frames_acked_total", robot=ROBOT) == FRAMES + 1
    assert sample(after, f"{P}_frames_duplicate_total") == 1
    assert sample(after, f"{P}_drops_total", reason="garbage") == 1
    assert sample(after, f"{P}_spool_frames") == FRAMES
    assert sample(after, f"{P}_rounds_total", channel=CHANNEL, outcome="published") == 1
    assert sample(after, f"{P}_rounds_total", channel=CHANNEL, outcome="rejected") == 0
    assert sample(after, f"{P}_round_duration_seconds_count", channel=CHANNEL) == 1
    assert sample(after, f"{P}_round_duration_seconds_sum", channel=CHANNEL) == result.seconds
    assert sample(after, f"{P}_active_version", channel=CHANNEL) == 2 == result.version
    assert sample(after, f"{P}_round_running", channel=CHANNEL) == 0
    assert sample(after, f"{P}_inbox_depth", inbox="frames") == 0


def test_health_turns_503_with_the_reason_when_a_worker_thread_dies(
    tmp_path: Path, failing_fsync: Callable[[Path], FailingFsync]
) -> None:
    port = free_port()
    config = make_config(tmp_path, port, NEVER).model_copy(update={"metrics": EPHEMERAL})
    with TrainerService(config) as service, client_session(port) as session:
        connect(session)
        address = service.metrics_address
        assert health(address) == (200, "ok\n")
        # The registry's disk fails under a refusal mark: the events thread dies.
        failing_fsync(config.registry_dir).on = True
        v1 = service.registry.channel(CHANNEL).manifest(1).sha256
        event = ModelEvent("r9", 1, "refused", 1, v1, "bad weights", channel=CHANNEL)
        bus.put(session, keys.robot_events("r9"), event.encode(), ModelEvent.ENCODING)
        assert wait_until(lambda: health(address)[0] == 503, 30.0)
        reasons = health(address)[1]
        deaths = sample(scrape(address), f"{P}_worker_deaths_total", thread="trainer-events")
    assert "thread trainer-events died: OSError" in reasons and "Input/output error" in reasons
    assert deaths == 1


def test_health_turns_503_while_the_ingest_is_stuck_and_back_once_it_turns(
    tmp_path: Path, keyframes: list[Keyframe], monkeypatch: pytest.MonkeyPatch
) -> None:
    port = free_port()
    metrics = MetricsConfig(listen="127.0.0.1:0", stuck_after_s=0.5)
    config = make_config(tmp_path, port, NEVER).model_copy(update={"metrics": metrics})
    released = threading.Event()
    with TrainerService(config) as service, client_session(port) as session:
        client = connect(session)
        address = service.metrics_address
        assert wait_until(lambda: health(address)[0] == 200, 10.0)
        add = service.spool.add

        def hung_disk(keyframe: Keyframe) -> bool:
            released.wait()  # a write that never returns, until the test lets it
            return add(keyframe)

        monkeypatch.setattr(service.spool, "add", hung_disk)
        client.send(keyframes[0])
        client.send(keyframes[1])
        try:
            # One keyframe in the hung write, the other waiting behind it.
            assert wait_until(lambda: "(1 keyframes waiting)" in health(address)[1], 30.0)
            stuck = health(address)[1]
            waiting = sample(scrape(address), f"{P}_inbox_depth", inbox="frames")
        finally:
            released.set()
        assert wait_until(lambda: health(address) == (200, "ok\n"), 30.0)
        assert wait_until(lambda: client.acked == {0, 1}, 10.0)
    assert stuck.startswith("the ingest has not turned for")
    assert waiting == 1
