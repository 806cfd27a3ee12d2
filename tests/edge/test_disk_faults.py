"""The edge's disk faults. On a cache disk that refuses writes (full: ENOSPC) it keeps
detecting with what runs, neither stores nor commits half a version, fetches again with
backoff instead of on every heartbeat, and catches up once the disk has room again; its
outbox stays in memory and tries the disk again with backoff. Damaged cached weights never
run and are fetched again; the version is not refused for them."""

from __future__ import annotations

import errno
import json
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from common.perception.weights import WEIGHTS_FILE, ScanGeometry
from common.sim.scenarios import budget_robot
from common.wire import bus
from edge.agent import EdgeAgent
from edge.cache import COMMITTED_FILE
from edge.config import EdgeConfig
from edge.follower import FETCH_RETRY_BASE_S
from edge.main import open_source
from edge.uplink import STORE_RETRY_BASE_S, Outbox, OutboxStore
from tests.clock import ManualClock
from tests.disk_faults import FailingFsync
from tests.edge.stub_trainer import Keys, StubTrainer, edge_config
from tests.edge.tiny_models import TinyModel, tiny_model
from tests.hermetic import ZenohLink, wait_until


def two_versions(signing_keys: Keys) -> tuple[TinyModel, TinyModel]:
    geometry = ScanGeometry.of_lidar(budget_robot().rig.lidar)  # edge_config's robot
    return (
        tiny_model(1, signing_keys.trainer, geometry=geometry),
        tiny_model(2, signing_keys.trainer, geometry=geometry),
    )


def running_version(agent: EdgeAgent) -> int | None:
    return agent.stats().model_version


def committed_version(cache_dir: Path) -> int | None:
    """The committed version as a restart reads it (the file itself: a second ModelCache
    would clear the running edge's stores in progress)."""
    try:
        pointer = json.loads((cache_dir / COMMITTED_FILE).read_bytes())
    except FileNotFoundError:
        return None
    return int(pointer["version"])


def heartbeat_until(trainer: StubTrainer, done: Callable[[], bool], timeout_s: float) -> bool:
    """Announce the trainer's state every 0.1 s until ``done`` holds (True) or the timeout."""

    def beat_then_check() -> bool:
        trainer.heartbeat()
        time.sleep(0.1)
        return done()

    return wait_until(beat_then_check, timeout_s)


@contextmanager
def edge_on_v1(
    config: EdgeConfig, trainer: StubTrainer, versions: tuple[TinyModel, TinyModel]
) -> Iterator[EdgeAgent]:
    """An edge that runs, and has committed, the first of ``versions``; both are served."""
    for number, model in enumerate(versions, start=1):
        trainer.serve(number, model)
    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as agent,
    ):
        trainer.announce(1, versions[0].sha256)
        assert wait_until(lambda: committed_version(config.cache_dir) == 1, 20)
        yield agent


def tries_allowed(elapsed_s: float) -> int:
    """How many fetches the follower's backoff lets heartbeats start in ``elapsed_s`` after
    the first failed one: retries at 2, 2 + 4, 2 + 4 + 8, ... seconds."""
    return 1 + math.floor(math.log2(elapsed_s / FETCH_RETRY_BASE_S + 1))


def test_a_version_that_cannot_be_stored_never_runs_and_is_fetched_again_once_there_is_room(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    signing_keys: Keys,
    trainer: StubTrainer,
    failing_fsync: Callable[[Path, int], FailingFsync],
) -> None:
    v1, v2 = two_versions(signing_keys)
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    disk = failing_fsync(config.cache_dir, errno.ENOSPC)
    with edge_on_v1(config, trainer, (v1, v2)) as agent:
        disk.on = True
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: bool(trainer.events_of("fetch_failed")), 20)
        first_failure = time.monotonic()
        detected = agent.stats().scans_detected
        for _ in range(30):  # the trainer's heartbeats go on meanwhile
            trainer.heartbeat()
            time.sleep(0.05)
        assert wait_until(lambda: agent.stats().scans_detected >= detected + 5, 20)
        failed_tries = trainer.weights_queries.count(2)
        elapsed = time.monotonic() - first_failure
        assert 1 <= failed_tries <= tries_allowed(elapsed), (failed_tries, elapsed)
        assert running_version(agent) == 1  # detecting all along, with what runs
        assert committed_version(config.cache_dir) == 1
        stored = config.cache_dir / "versions"
        assert [p.name.split("-")[0] for p in stored.iterdir()] == ["v1"]  # no half v2
        assert "No space left on device" in trainer.events_of("fetch_failed")[0].reason
        assert agent.stats().drops["cache_store_failed"] == failed_tries
        assert disk.failures >= failed_tries

        disk.on = False
        assert heartbeat_until(trainer, lambda: running_version(agent) == 2, 60)
        assert wait_until(lambda: committed_version(config.cache_dir) == 2, 10)
    assert not trainer.events_of("refused")  # the disk's fault, never the version's


def test_a_commit_the_disk_refuses_keeps_the_older_one_and_is_made_once_there_is_room(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    signing_keys: Keys,
    trainer: StubTrainer,
    failing_fsync: Callable[[Path, int], FailingFsync],
) -> None:
    v1, v2 = two_versions(signing_keys)
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    disk = failing_fsync(config.cache_dir, errno.ENOSPC)
    with edge_on_v1(config, trainer, (v1, v2)) as agent:
        trainer.announce(2, v2.sha256)
        assert wait_until(lambda: committed_version(config.cache_dir) == 2, 20)

        disk.on = True  # v1 is still cached: the rollback needs no store, only a commit
        trainer.announce(1, v1.sha256, by_operator=True)
        assert wait_until(lambda: running_version(agent) == 1, 20)
        assert wait_until(lambda: agent.stats().drops.get("cache_commit_failed", 0) >= 1, 10)
        assert committed_version(config.cache_dir) == 2  # the older commitment, whole

        disk.on = False
        assert heartbeat_until(trainer, lambda: committed_version(config.cache_dir) == 1, 20)
        assert running_version(agent) == 1


def test_the_outbox_on_a_full_disk_keeps_keyframes_in_memory_and_backs_off(
    tmp_path: Path, failing_fsync: Callable[[Path, int], FailingFsync]
) -> None:
    clock = ManualClock()
    store = OutboxStore(tmp_path / "outbox")
    outbox = Outbox(8, ack_timeout_s=1.0, store=store, clock=clock)
    disk = failing_fsync(store.directory, errno.ENOSPC)
    disk.on = True
    for seq in range(5):
        outbox.add("b1", seq, f"keyframe {seq}".encode())
    problems = outbox.persist()
    assert len(problems) == 1 and "No space left on device" in problems[0]  # the first, alone
    assert outbox.persist() == [] and disk.failures == 1  # backing off: no write tried
    clock.advance(STORE_RETRY_BASE_S)
    assert len(outbox.persist()) == 1 and disk.failures == 2
    clock.advance(STORE_RETRY_BASE_S)  # the backoff doubled
    assert outbox.persist() == [] and disk.failures == 2
    assert [o.seq for o in outbox.take_due()] == [0, 1, 2, 3, 4]  # sent from memory meanwhile

    disk.on = False
    clock.advance(STORE_RETRY_BASE_S)
    assert outbox.persist() == []
    assert len(list(store.directory.iterdir())) == 5
    outbox.add("b1", 5, b"keyframe 5")
    assert outbox.persist() == [] and len(list(store.directory.iterdir())) == 6  # at once again
    assert len(outbox) == 6


def test_damaged_cached_weights_never_run_and_the_version_is_fetched_again_not_refused(
    tmp_path: Path, zenoh_link: ZenohLink, signing_keys: Keys, trainer: StubTrainer
) -> None:
    v1, v2 = two_versions(signing_keys)
    config = edge_config(tmp_path, zenoh_link, signing_keys)
    with edge_on_v1(config, trainer, (v1, v2)):
        pass
    [weights] = (config.cache_dir / "versions").glob(f"v1-*/{WEIGHTS_FILE}")
    damaged = bytearray(weights.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF  # a bad sector under the committed version
    weights.write_bytes(bytes(damaged))

    with (
        open_source(config.source) as source,
        bus.open_session(config.zenoh) as session,
        EdgeAgent(config, session, source) as restarted,
    ):
        assert restarted.stats().model_version is None  # not the damaged weights
        assert restarted.stats().drops["cache_damaged"] == 1
        assert wait_until(lambda: running_version(restarted) == 1, 20)
    assert weights.read_bytes() == v1.weights  # fetched and stored again
    assert not trainer.events_of("refused")  # the disk's fault, not the version's
