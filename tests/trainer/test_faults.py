"""Faults with real processes (``make faults``; CI runs them too): a trainer-service killed
with SIGKILL while keyframes stream in loses no frame it acknowledged, and starts again on
its registry as it was."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.control import unsigned_body
from common.wire.messages import FrameAck, Keyframe
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from tests.services import announced, service_process, trainer_yaml
from trainer.spool import read_spool_file

ROBOT = "r1"
CHANNEL = "ward"


@pytest.mark.faults
def test_a_trainer_killed_mid_ingest_loses_no_acknowledged_frame_and_starts_again(
    tmp_path: Path,
) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=5, seconds=12.0)
    port = free_port()
    config = trainer_yaml(tmp_path / "trainer", port, channel=CHANNEL, robots=(ROBOT,))
    acked: set[int] = set()
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        ack = FrameAck.decode(unsigned_body(sample.payload.to_bytes()))
        with lock:
            acked.update(ack.seqs)

    with (
        service_process("trainer.service_main", config) as trainer,
        bus.open_session(hermetic(connect=(endpoint(port),))) as session,
    ):
        session.declare_subscriber(keys.robot_acks(ROBOT), on_ack)
        up = wait_until(lambda: announced(session, CHANNEL) is not None, 60.0)
        assert up, "trainer never came up"
        sent = 0
        for seq, frame in enumerate(frames):  # a robot's 15 Hz, a little faster
            keyframe = Keyframe(ROBOT, "boot1", seq, preset.rig, frame).encode()
            bus.put(session, keys.robot_frames(ROBOT), keyframe, Keyframe.ENCODING, bulk=True)
            sent += 1
            time.sleep(0.03)
            with lock:
                enough = len(acked) >= 20
            if enough:
                break
        assert enough, f"{sent} keyframes sent, {len(acked)} acked"
        os.kill(trainer.pid, signal.SIGKILL)  # mid-stream: the last frames are in flight
        assert trainer.wait(timeout=30) == -signal.SIGKILL
    with lock:
        acked_before_kill = set(acked)
    assert len(acked_before_kill) >= 20
    spool = tmp_path / "trainer" / "spool"
    on_disk = {read.seq for path in spool.glob("*/*.mcap*") for read in read_spool_file(path)}
    assert acked_before_kill <= on_disk  # an ack always meant: on disk

    with (
        service_process("trainer.service_main", config),
        bus.open_session(hermetic(connect=(endpoint(port),))) as session,
    ):
        assert wait_until(lambda: announced(session, CHANNEL) is not None, 60.0)
        state = announced(session, CHANNEL)
        assert state is not None and (state.active, state.activation) == (1, 1)
