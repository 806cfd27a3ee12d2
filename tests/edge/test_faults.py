"""Faults with real processes (``make faults``; CI runs them too): an edge-agent killed with
SIGKILL while it swaps to a new version starts again, with the trainer gone, on the version
it last committed, and its cache holds only whole versions and a whole ``committed.json``.

Two windows, each held open by the config so that the kill lands inside it every time: v2
in shadow on a probation that never decides, and v2 running (activated) in its watch, which
commits it only after ``WATCH_SCANS`` scans. A kill inside ``ModelCache.store`` is too short
to hit from outside: what it leaves (an ``.incoming-`` directory) is planted before the
restart."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
import zenoh

from common.perception.weights import WEIGHTS_FILE, ScanGeometry, read_manifest
from common.sim.scenarios import drow_like
from common.wire import bus, keys
from common.wire.control import unsigned_body
from common.wire.messages import DetectionsMsg, ModelEvent
from edge.cache import COMMITTED_FILE, VERSIONS_DIR
from edge.config import EdgeConfig, ProbationConfig, SourceConfig
from tests.edge.stub_trainer import ROBOT, Keys, StubTrainer, edge_config
from tests.edge.tiny_models import student
from tests.hermetic import ZenohLink, wait_until
from tests.services import service_process

WATCH_SCANS = 100  # v2 is committed after this many scans (compared with v1's as many)
# Probation that never decides: v2 stays in shadow beside v1 until the kill.
UNDECIDED = ProbationConfig(min_scans=10**6, max_scans=10**6, watch_scans=WATCH_SCANS)
WATCHED = ProbationConfig(enabled=False, watch_scans=WATCH_SCANS)  # v2 runs at once, watched


@dataclass
class Heard:
    """What the test's session hears of the robot: its model events and detections."""

    events: list[ModelEvent] = field(default_factory=list)
    detections: list[DetectionsMsg] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def listen(self, session: zenoh.Session) -> None:
        session.declare_subscriber(keys.robot_events(ROBOT), self._on_event)
        session.declare_subscriber(keys.robot_detections(ROBOT), self._on_detections)

    def kinds(self) -> list[tuple[str, int | None]]:
        with self.lock:
            return [(e.kind, e.version) for e in self.events]

    def outcomes(self) -> list[tuple[str, int | None]]:
        """The events but ``running`` (sent whenever a trainer's token appears)."""
        return [k for k in self.kinds() if k[0] != "running"]

    def detected_by(self, version: int) -> int:
        with self.lock:
            return sum(d.model_version == version for d in self.detections)

    def versions_detecting(self) -> set[int | None]:
        with self.lock:
            return {d.model_version for d in self.detections}

    def clear(self) -> None:
        with self.lock:
            self.events.clear()
            self.detections.clear()

    def _on_event(self, sample: zenoh.Sample) -> None:
        event = ModelEvent.decode(unsigned_body(sample.payload.to_bytes()))
        with self.lock:
            self.events.append(event)

    def _on_detections(self, sample: zenoh.Sample) -> None:
        detections = DetectionsMsg.decode(sample.payload.to_bytes())
        with self.lock:
            self.detections.append(detections)


def edge_yaml(config: EdgeConfig, path: Path) -> Path:
    path.write_text(yaml.safe_dump(config.model_dump(mode="json", exclude_defaults=True)))
    return path


def whole_versions(versions: Path) -> list[int]:
    """The versions of the directories under ``versions/``, each of which must be whole: a
    manifest that reads and the weights it names (AssertionError, or the reader's error)."""
    found = []
    for directory in versions.iterdir():
        manifest = read_manifest(directory)
        weights = (directory / WEIGHTS_FILE).read_bytes()
        assert hashlib.sha256(weights).hexdigest() == manifest.sha256, directory
        found.append(int(directory.name[1:].split("-", 1)[0]))
    return sorted(found)


def committed(cache: Path) -> object:
    """``committed.json`` as JSON (a cut or torn file raises)."""
    return json.loads((cache / COMMITTED_FILE).read_bytes())


def plant_cut_store(versions: Path, sha256: str) -> Path:
    """What a SIGKILL inside ``ModelCache.store`` leaves: a temporary sibling holding part
    of the weights and no manifest (named as ``store`` names it)."""
    leftover = versions / f".incoming-v3-{sha256[:16]}-k1ll3d"
    leftover.mkdir()
    (leftover / WEIGHTS_FILE).write_bytes(b"\x00" * 4096)
    return leftover


@pytest.mark.faults
@pytest.mark.parametrize("window", ["probation", "watch"])
def test_an_edge_killed_mid_swap_restarts_on_its_committed_version_without_the_trainer(
    tmp_path: Path,
    zenoh_link: ZenohLink,
    signing_keys: Keys,
    window: str,
) -> None:
    lidar = ScanGeometry.of_lidar(drow_like().rig.lidar)
    v1 = student(signing_keys.trainer, lidar)
    v2 = student(signing_keys.trainer, lidar, nudge=1e-6)
    config = edge_config(
        tmp_path,
        zenoh_link,
        signing_keys,
        source=SourceConfig(preset="drow-like", seed=1, speed=3.0),
        probation=UNDECIDED if window == "probation" else WATCHED,
    )
    config_file = edge_yaml(config, tmp_path / "edge.yaml")
    cache = config.cache_dir
    log = tmp_path / "edge.log"
    heard = Heard()
    with zenoh.open(bus.zenoh_config(zenoh_link.listener)) as session:
        heard.listen(session)
        trainer = StubTrainer(session, signing_keys.trainer)
        trainer.serve(1, v1)
        trainer.serve(2, v2)
        trainer.announce(1, v1.sha256)  # answered to the edge's query at start
        with service_process("edge.main", config_file, log=log) as edge:
            # v1 ran its first scan (so it is committed); to watch v2 against v1, a watch's
            # worth of scans.
            ran = WATCH_SCANS + 1 if window == "watch" else 1
            assert wait_until(lambda: heard.detected_by(1) >= ran, 60.0), log.read_text()[-3000:]
            trainer.announce(2, v2.sha256)  # a round's version: on probation, or watched
            swapping = ("probation_started" if window == "probation" else "activated", 2)
            assert wait_until(lambda: swapping in heard.kinds(), 30.0), log.read_text()[-3000:]
            os.kill(edge.pid, signal.SIGKILL)
            assert edge.wait(timeout=30) == -signal.SIGKILL
        trainer.close()  # the trainer is gone: nothing answers, announces or serves
        time.sleep(0.5)  # for what the edge had put before it died to arrive
        assert heard.outcomes() == [("started", None), ("activated", 1), swapping]
        # Inside the window: v2 never ran the watch's worth of scans that commits it.
        assert heard.detected_by(2) < WATCH_SCANS
        versions = cache / VERSIONS_DIR
        assert whole_versions(versions) == [1, 2]  # v2 fetched and stored, not committed
        assert committed(cache) == {"v": 1, "version": 1, "sha256": v1.sha256}
        leftover = plant_cut_store(versions, v2.sha256)

        heard.clear()
        with service_process("edge.main", config_file, log=log):
            assert wait_until(lambda: bool(heard.kinds()), 60.0), log.read_text()[-3000:]
            assert heard.kinds()[0] == ("started", 1)  # from its cache, with no trainer
            assert wait_until(lambda: heard.detected_by(1) >= 5, 30.0), log.read_text()[-3000:]
        assert heard.versions_detecting() == {1}
    assert not leftover.exists()  # the cut store is gone; every version left is whole
    assert whole_versions(versions) == [1, 2]
    assert committed(cache) == {"v": 1, "version": 1, "sha256": v1.sha256}
