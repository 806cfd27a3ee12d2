"""Faults with real processes (``make faults``; CI runs them too): a trainer-service killed
with SIGKILL while keyframes stream in, or while a round trains, loses no frame it
acknowledged, starts again on its registry as it was, and reruns the round it lost."""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import orjson
import pytest
import zenoh

from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.control import unsigned_body
from common.wire.messages import FrameAck, Keyframe, RoundProgress
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from tests.services import REPO, announced, service_process, trainer_yaml
from trainer.spool import read_spool_file

ROBOT = "r1"
CHANNEL = "ward"
STUDENT = REPO / "models" / "student-drow-like" / "model"


@dataclass
class Heard:
    """What the test's session heard from a trainer: acked seqs, round progress."""

    acked: set[int] = field(default_factory=set)
    progress: list[RoundProgress] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def listen(self, session: zenoh.Session) -> None:
        session.declare_subscriber(keys.robot_acks(ROBOT), self._on_ack)
        session.declare_subscriber(keys.model_progress(CHANNEL), self._on_progress)

    def acks(self) -> set[int]:
        with self.lock:
            return set(self.acked)

    def phases(self) -> list[RoundProgress]:
        with self.lock:
            return list(self.progress)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = FrameAck.decode(unsigned_body(sample.payload.to_bytes()))
        with self.lock:
            self.acked.update(ack.seqs)

    def _on_progress(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.progress.append(RoundProgress.decode(sample.payload.to_bytes()))


def spooled_seqs(data_dir: Path) -> list[int]:
    """The seqs of every keyframe in the spool on disk, as an independent reader finds them."""
    spool = data_dir / "spool"
    return [read.seq for path in spool.glob("*/*.mcap*") for read in read_spool_file(path)]


@pytest.mark.faults
def test_a_trainer_killed_mid_ingest_loses_no_acknowledged_frame_and_starts_again(
    tmp_path: Path,
) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=5, seconds=12.0)
    port = free_port()
    config = trainer_yaml(tmp_path / "trainer", port, channel=CHANNEL, robots=(ROBOT,))
    heard = Heard()
    with (
        service_process("trainer.service_main", config) as trainer,
        bus.open_session(hermetic(connect=(endpoint(port),))) as session,
    ):
        heard.listen(session)
        up = wait_until(lambda: announced(session, CHANNEL) is not None, 60.0)
        assert up, "trainer never came up"
        sent = 0
        for seq, frame in enumerate(frames):  # a robot's 15 Hz, a little faster
            keyframe = Keyframe(ROBOT, "boot1", seq, preset.rig, frame).encode()
            bus.put(session, keys.robot_frames(ROBOT), keyframe, Keyframe.ENCODING, bulk=True)
            sent += 1
            time.sleep(0.03)
            enough = len(heard.acks()) >= 20
            if enough:
                break
        assert enough, f"{sent} keyframes sent, {len(heard.acks())} acked"
        os.kill(trainer.pid, signal.SIGKILL)  # mid-stream: the last frames are in flight
        assert trainer.wait(timeout=30) == -signal.SIGKILL
    acked_before_kill = heard.acks()
    assert len(acked_before_kill) >= 20
    on_disk = set(spooled_seqs(tmp_path / "trainer"))
    assert acked_before_kill <= on_disk  # an ack always meant: on disk

    with (
        service_process("trainer.service_main", config),
        bus.open_session(hermetic(connect=(endpoint(port),))) as session,
    ):
        assert wait_until(lambda: announced(session, CHANNEL) is not None, 60.0)
        state = announced(session, CHANNEL)
        assert state is not None and (state.active, state.activation) == (1, 1)


ROUND_FRAMES = 24  # a round is due after this many new keyframes
KILLED_PASSES = 100_000  # the killed round's updates: it cannot end before the kill
# Publish whatever the round learnt: this tests the kill, not the gate (test_gate.py does).
LENIENT_GATE = {
    "guard_s": 0.0,
    "min_frames": 4,
    "min_people": 1,
    "block_s": 0.2,
    "tolerance": 1.0,
    "margin": 1.0,
}


def small_rounds(port: int, test_port: int, **training: int) -> dict[str, object]:
    """A trainer's overrides for small rounds (``training``: their length), validated on the
    simulator's truth, connecting to the test's session on ``test_port``: it hears a
    restarted trainer from its first message."""
    return {
        "init_model": str(STUDENT),  # rounds and validation of a student are quick on a CPU
        "truth_robots": [ROBOT],
        "rounds": {
            "min_new_frames": ROUND_FRAMES,
            "min_frames": ROUND_FRAMES,
            "batch_size": 4,
            "mixup": False,
            "gate": LENIENT_GATE,
            **training,
        },
        "zenoh": {
            "mode": "peer",
            "listen": [endpoint(port)],
            "connect": [endpoint(test_port)],
            "multicast_scouting": False,
            "gossip_scouting": False,
        },
    }


@pytest.mark.faults
def test_a_trainer_killed_mid_round_keeps_its_frames_and_versions_and_reruns_the_round(
    tmp_path: Path,
) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=5, seconds=6.0)[::3]
    port, test_port = free_port(), free_port()
    data_dir = tmp_path / "trainer"
    config = trainer_yaml(
        data_dir,
        port,
        channel=CHANNEL,
        robots=(ROBOT,),
        overrides=small_rounds(port, test_port, passes=KILLED_PASSES),
    )
    registry = data_dir / "registry" / CHANNEL
    log = tmp_path / "trainer.log"
    heard = Heard()

    def training() -> bool:
        return any(p.phase == "training" for p in heard.phases())

    with bus.open_session(hermetic(listen=(endpoint(test_port),))) as session:
        heard.listen(session)
        with service_process("trainer.service_main", config, log=log) as trainer:
            up = wait_until(lambda: announced(session, CHANNEL) is not None, 60.0)
            assert up, log.read_text()
            state_before = (registry / "state.json").read_bytes()
            for seq, frame in enumerate(frames):  # until the round trains on what came
                keyframe = Keyframe(ROBOT, "boot1", seq, preset.rig, frame).encode()
                bus.put(session, keys.robot_frames(ROBOT), keyframe, Keyframe.ENCODING, bulk=True)
                if wait_until(training, 0.03):
                    break
            assert wait_until(training, 60.0), log.read_text()
            os.kill(trainer.pid, signal.SIGKILL)
            assert trainer.wait(timeout=30) == -signal.SIGKILL
        killed = heard.phases()  # the round's first reports
        assert {(p.round, p.parent, p.phase) for p in killed} == {(1, 1, "training")}
        assert max(p.step for p in killed) < min(p.steps for p in killed)
        acked_before_kill = heard.acks()
        assert len(acked_before_kill) >= ROUND_FRAMES  # the round was due on acked frames
        on_disk = spooled_seqs(data_dir)
        assert acked_before_kill <= set(on_disk)  # an ack always meant: on disk
        # The killed round left no trace in the registry: the same state, no version made.
        assert (registry / "state.json").read_bytes() == state_before
        assert sorted(p.name for p in (registry / "versions").iterdir()) == ["000001"]
        numbered = orjson.loads(state_before)["next_version"]

        # Restarted with rounds short enough to end here; no new keyframe: the spool alone
        # makes the round due.
        settings = orjson.loads(config.read_bytes())
        config.write_bytes(orjson.dumps(settings | small_rounds(port, test_port, max_steps=2)))
        with service_process("trainer.service_main", config, log=log):
            ended = wait_until(lambda: any(p.finished for p in heard.phases()), 120.0)
            assert ended, log.read_text()
            state = announced(session, CHANNEL)
    rerun = heard.phases()[len(killed) :]
    *_, outcome = rerun
    assert {(p.round, p.parent) for p in rerun} == {(1, 1)}  # from the active version as it was
    assert any(p.phase == "training" for p in rerun)
    assert (outcome.phase, outcome.version) == ("published", numbered)
    assert outcome.version is not None and outcome.version > 1  # never a number reused
    assert sorted(p.name for p in (registry / "versions").iterdir()) == ["000001", "000002"]
    assert state is not None and (state.active, state.activation) == (outcome.version, 2)
    manifest = orjson.loads(
        (registry / "versions" / f"{outcome.version:06d}" / "manifest.json").read_bytes()
    )
    window = manifest["training"]["data_window"]
    assert window["frames"] + window["val_frames"] == len(on_disk)  # every spooled frame
