"""The edge agent's /metrics, /healthz and status over real HTTP and real Zenoh on 127.0.0.1,
against the stub trainer: the figures are what the agent did, a refusal is counted, and a
dead worker thread turns the health check to 503."""

from __future__ import annotations

import threading
from functools import partial
from pathlib import Path

import pytest

from common.data.sensors import Rig
from common.metrics_server import MetricsConfig
from common.perception.weights import ScanGeometry
from common.sim.scenarios import drow_like
from common.wire import bus, keys
from common.wire.messages import ServiceStatus
from edge.agent import EdgeAgent
from edge.config import SourceConfig
from edge.main import open_source
from edge.metrics import edge_problems
from edge.sources import Source, SourceFrame
from tests.edge.stub_trainer import Keys, StubTrainer, edge_config
from tests.edge.tiny_models import tiny_model
from tests.hermetic import ZenohLink, wait_until
from tests.scrape import health, sample, scrape

EPHEMERAL = MetricsConfig(listen="127.0.0.1:0")


def test_the_metrics_are_what_the_agent_did_and_count_a_refused_version(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    other_lidar = ScanGeometry.of_lidar(drow_like().rig.lidar)  # not the robot's LiDAR
    refused = tiny_model(5, signing_keys.trainer, geometry=other_lidar)
    trainer.serve(5, refused)
    initial = tiny_model(0, None).write(tmp_path / "initial")
    source = SourceConfig(preset="budget-robot", seed=2, seconds=3.0, speed=3.0)
    config = edge_config(
        tmp_path, zenoh_link, signing_keys, source=source, initial_model=initial, metrics=EPHEMERAL
    )
    with (
        open_source(config.source) as opened,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, opened) as agent,
    ):
        trainer.announce(5, refused.sha256)
        assert wait_until(lambda: bool(trainer.events_of("refused")), 20)
        assert agent.wait(30)
        assert wait_until(lambda: len({k.seq for k in trainer.keyframes}) == 6, 10)
        trainer.ack(agent.boot, (0, 1, 2, 3))  # two keyframes stay unacknowledged
        assert wait_until(lambda: agent.stats().keyframes_acked == 4, 10)
        samples, stats = scrape(agent.metrics_address), agent.stats()
        status, reasons = health(agent.metrics_address)
        # The same figures over Zenoh, for `rangeteach status`.
        [reply] = list(session.get(keys.status_robot("r1"), timeout=10))
        assert reply.ok is not None
        told = ServiceStatus.decode(reply.ok.payload.to_bytes())

    prefix = "rangeteach_edge"
    assert sample(samples, f"{prefix}_keyframes_total") == 6 == stats.keyframes
    assert sample(samples, f"{prefix}_keyframes_acked_total") == 4
    assert sample(samples, f"{prefix}_outbox_depth") == 2
    assert sample(samples, f"{prefix}_frames_read_total") == 30 == stats.frames_read
    assert sample(samples, f"{prefix}_scans_detected_total") == stats.scans_detected > 0
    assert sample(samples, f"{prefix}_scans_dropped_total") == stats.scans_dropped
    # One observation per detected scan, each a detector call.
    assert sample(samples, f"{prefix}_detector_seconds_count") == stats.scans_detected
    assert sample(samples, f"{prefix}_detection_latency_seconds_count") == stats.scans_detected
    assert sample(samples, f"{prefix}_model_refusals_total", kind="refused") == 1
    assert sample(samples, f"{prefix}_model_refusals_total", kind="fallback") == 0
    assert sample(samples, f"{prefix}_model_events_total", kind="started") == 1
    # The initial model (unsigned, of no version) still runs: the gauge has no sample.
    assert (f"{prefix}_model_version", frozenset()) not in samples and stats.model_version is None
    assert sample(samples, f"{prefix}_model_swaps_total") == 0
    assert sample(samples, f"{prefix}_info", robot="r1", channel="test", boot=agent.boot) == 1
    assert status == 503 and "the source is exhausted" in reasons
    assert (told.role, told.name, told.versions) == ("edge", "r1", {"test": None})
    assert told.counters["keyframes_acked"] == 4 and told.counters["refusals"] == 1
    assert not told.healthy and "the source is exhausted" in told.problems[0]


@pytest.mark.parametrize(
    ("stopping", "problems"),
    [(True, ["stopping"]), (False, ["the source is exhausted: nothing more to detect"])],
)
def test_a_stopping_agent_is_unhealthy_for_its_stop_alone(
    stopping: bool, problems: list[str]
) -> None:
    # A stop ends the detector loop and the source: neither is a problem of its own then.
    found = edge_problems(
        deaths={}, stopping=stopping, source_done=True, detect_idle_s=60.0, stuck_after_s=10.0
    )
    assert found == problems


class BreakableSource(Source):
    """A source that raises from ``read`` once ``broken`` is set: a driver gone wrong."""

    def __init__(self, inner: Source) -> None:
        self.inner = inner
        self.broken = threading.Event()

    @property
    def rig(self) -> Rig:
        return self.inner.rig

    @property
    def exhausted(self) -> bool:
        return self.inner.exhausted

    def read(self, timeout: float | None = None) -> SourceFrame | None:
        if self.broken.is_set():
            raise OSError("the LiDAR's USB link is gone")
        return self.inner.read(timeout)

    def close(self) -> None:
        self.inner.close()


def test_health_turns_503_with_the_reason_when_a_worker_thread_dies(
    tmp_path: Path, zenoh_link: ZenohLink, trainer: StubTrainer, signing_keys: Keys
) -> None:
    config = edge_config(tmp_path, zenoh_link, signing_keys, metrics=EPHEMERAL)
    assert config.source.seconds is None  # runs until broken
    with (
        open_source(config.source) as opened,
        BreakableSource(opened) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        address = agent.metrics_address
        assert wait_until(lambda: agent.stats().frames_read >= 3, 20)
        assert health(address) == (200, "ok\n")
        source.broken.set()
        assert wait_until(lambda: health(address)[0] == 503, 20)
        reasons = health(address)[1]
        deaths = sample(
            scrape(address), "rangeteach_edge_worker_deaths_total", thread="edge-source"
        )
    assert "thread edge-source died: OSError" in reasons and "USB link" in reasons
    assert deaths == 1


def test_no_endpoint_unless_configured(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys
) -> None:
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    assert config.metrics.listen is None
    with (
        open_source(config.source) as opened,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, opened) as agent,
    ):
        assert agent.metrics_address is None
        ask = partial(session.get, keys.status_robot("r1"), timeout=10)
        # Status over Zenoh needs no endpoint: it is the bus's.
        assert wait_until(lambda: any(r.ok is not None for r in ask()), 20)
