"""The keyframe spool: on disk before the ack, exact after a restart, deduplicated."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from common.data.dataset import DatasetError, DatasetWriter, open_dataset
from common.data.frame import Frame, history_before
from common.data.mcaplog import MAGIC, iter_messages
from common.data.retention import RetentionConfig
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from common.wire.messages import Keyframe
from tests.disk_faults import FailingFsync, file_size_limit
from trainer.spool import (
    Spool,
    SpoolConfig,
    SpooledFrame,
    load_frames,
    read_spool_file,
    spool_files,
)

ROBOT = "r1"
DAY = 86400.0


@pytest.fixture(scope="module")
def keyframes() -> list[Keyframe]:
    preset = drow_like()
    frames = simulate_frames(preset, seed=4, seconds=2.0)[::3]
    return [Keyframe(ROBOT, "boot-a", seq, preset.rig, f) for seq, f in enumerate(frames)]


def assert_same_frame(got: Frame, want: Frame) -> None:
    np.testing.assert_array_equal(got.scan.ranges, want.scan.ranges)  # NaN/inf included
    assert got.scan.stamp_ns == want.scan.stamp_ns
    assert [(b.camera, b.stamp_ns) for b in got.boxes] == [
        (b.camera, b.stamp_ns) for b in want.boxes
    ]
    for g, w in zip(got.boxes, want.boxes, strict=True):
        np.testing.assert_array_equal(g.boxes, w.boxes)
        np.testing.assert_array_equal(g.scores, w.scores)
        assert (g.truth is None) == (w.truth is None)
    assert got.odometry == want.odometry
    assert want.truth is not None and got.truth is not None
    np.testing.assert_array_equal(got.truth.xy, want.truth.xy)


def keys_of(frames: list[SpooledFrame]) -> list[tuple[str, str, int]]:
    return sorted(f.key for f in frames)


def test_a_synced_frame_reads_back_from_disk_while_the_file_is_open(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path)
    for keyframe in keyframes[:5]:
        assert spool.add(keyframe)
    spool.sync()  # what the service does before it acknowledges
    [part] = spool.files()
    assert part.name.endswith(".mcap.part")
    back = read_spool_file(part)  # an independent reader, as after a crash
    assert [f.seq for f in back] == [0, 1, 2, 3, 4]
    for got, want in zip(back, keyframes, strict=False):
        assert got.rig == want.rig
        assert_same_frame(got.frame, want.frame)
    spool.close()


def test_a_keyframes_history_is_spooled_and_reloaded_with_it(tmp_path: Path) -> None:
    preset = drow_like()
    frames = simulate_frames(preset, seed=4, seconds=1.0)
    scans = [f.scan for f in frames]
    sent = []
    for seq, i in enumerate((6, 9, 12)):
        history = None if seq == 1 else history_before(scans[i], scans[:i], 4)
        frame = dataclasses.replace(frames[i], history=history)
        sent.append(Keyframe(ROBOT, "boot-h", seq, preset.rig, frame))
    spool = Spool(tmp_path)
    for keyframe in sent:
        spool.add(keyframe)
    spool.close()
    restarted = Spool(tmp_path)
    back = sorted(restarted.frames(), key=lambda f: f.seq)
    restarted.close()
    assert [f.seq for f in back] == [0, 1, 2]
    assert back[1].frame.history is None
    for got, want in ((back[0], sent[0]), (back[2], sent[2])):
        assert_same_frame(got.frame, want.frame)
        g, w = got.frame.history, want.frame.history
        assert g is not None and w is not None and len(g) == 4
        np.testing.assert_array_equal(g.stamps_ns, w.stamps_ns)
        np.testing.assert_array_equal(g.codes, w.codes)


CRASHING_WRITER = """
import os, sys
from pathlib import Path
from common.wire.messages import Keyframe
from common.sim.scenarios import drow_like
from common.sim.simulation import simulate_frames
from trainer.spool import Spool

preset = drow_like()
frames = simulate_frames(preset, seed=4, seconds=2.0)[::3]
spool = Spool(Path(sys.argv[1]))
for seq, frame in enumerate(frames[:6]):
    spool.add(Keyframe("r1", "boot-a", seq, preset.rig, frame))
spool.sync()
os._exit(0)  # killed right after what an ack waits for: nothing closed, nothing finished
"""


def test_a_crash_after_sync_loses_no_frame_and_dedup_survives(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    subprocess.run([sys.executable, "-c", CRASHING_WRITER, str(tmp_path)], check=True)
    [part] = spool_files(tmp_path)
    assert part.name.endswith(".mcap.part")
    restarted = Spool(tmp_path)
    assert len(restarted) == 6
    assert keys_of(restarted.frames()) == [(ROBOT, "boot-a", s) for s in range(6)]
    for got in restarted.frames():
        assert_same_frame(got.frame, keyframes[got.seq].frame)
    assert not restarted.add(keyframes[3])  # a resend of a frame held before the crash
    assert restarted.add(keyframes[6])
    restarted.close()
    again = Spool(tmp_path)
    assert len(again) == 7
    again.close()


@pytest.mark.parametrize("fault", ["fsync_eio", "write_efbig"])
def test_a_frame_whose_write_or_fsync_failed_is_not_durable_until_written_again(
    tmp_path: Path,
    keyframes: list[Keyframe],
    failing_fsync: Callable[[Path], FailingFsync],
    fault: str,
) -> None:
    spool = Spool(tmp_path)
    assert spool.add(keyframes[0])
    assert spool.sync() == {}
    assert spool.durable((ROBOT, "boot-a", 0))
    assert spool.add(keyframes[1])
    assert spool.holds((ROBOT, "boot-a", 1)) and not spool.durable((ROBOT, "boot-a", 1))
    [first] = spool.files()
    if fault == "fsync_eio":
        fsync = failing_fsync(tmp_path)
        fsync.on = True
        failed = spool.sync()
        fsync.on = False
    else:
        with file_size_limit(first.stat().st_size):  # the disk is full for this file
            failed = spool.sync()
    [(stream, err)] = failed.items()
    assert stream == (ROBOT, "boot-a") and isinstance(err, OSError)
    # Forgotten, so that nothing acks it and its resend is written again, to a new file.
    assert not spool.holds((ROBOT, "boot-a", 1)) and not spool.durable((ROBOT, "boot-a", 1))
    assert spool.durable((ROBOT, "boot-a", 0)) and len(spool) == 1
    assert [f.seq for f in spool.frames()] == [0]
    assert spool.add(keyframes[1]) and spool.duplicates == 0
    assert spool.sync() == {} and spool.durable((ROBOT, "boot-a", 1))
    [second] = [p for p in spool.files() if p != first]
    assert [f.seq for f in read_spool_file(second)] == [1]  # not in the failed file's trust
    assert first.name.endswith(".mcap.part")  # left as a crash would, nothing more in it
    spool.close()
    restarted = Spool(tmp_path)
    assert len(restarted) == 2 and restarted.durable((ROBOT, "boot-a", 1))
    restarted.close()


def test_a_failed_write_forgets_the_streams_unsynced_frames(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path, SpoolConfig(max_bytes=1 << 20))
    spool.add(keyframes[0])
    spool.sync()
    spool.add(keyframes[1])  # buffered, not synced
    [first] = spool.files()
    frames = [k.frame for k in keyframes]
    with file_size_limit(first.stat().st_size), pytest.raises(OSError):
        # Past a chunk's size (an eighth of max_bytes) the write itself reaches the disk.
        for seq in range(2, 1000):
            frame = frames[seq % len(frames)]
            spool.add(Keyframe(ROBOT, "boot-a", seq, keyframes[0].rig, frame))
    assert [f.seq for f in spool.frames()] == [0] and len(spool) == 1
    assert not spool.holds((ROBOT, "boot-a", 1))
    assert spool.add(keyframes[1]) and spool.sync() == {}
    assert spool.durable((ROBOT, "boot-a", 1))
    spool.close()


def test_a_new_rig_whose_segment_cannot_be_finished_is_a_failed_write(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path)
    spool.add(keyframes[0])
    spool.sync()
    spool.add(keyframes[1])  # buffered, not synced
    lidar = keyframes[2].rig.lidar.model_copy(update={"mounting_height": 0.5})
    moved = keyframes[2].rig.model_copy(update={"lidar": lidar})  # recalibrated
    [first] = spool.files()
    with file_size_limit(first.stat().st_size), pytest.raises(OSError):
        spool.add(Keyframe(ROBOT, "boot-a", 2, moved, keyframes[2].frame))
    assert not spool.holds((ROBOT, "boot-a", 1)) and len(spool) == 1
    assert spool.add(keyframes[1]) and spool.sync() == {}
    assert spool.durable((ROBOT, "boot-a", 1))
    spool.close()


def test_duplicates_are_dropped_and_counted(tmp_path: Path, keyframes: list[Keyframe]) -> None:
    spool = Spool(tmp_path)
    assert spool.add(keyframes[0])
    assert not spool.add(keyframes[0])
    other_boot = Keyframe(ROBOT, "boot-b", 0, keyframes[0].rig, keyframes[0].frame)
    assert spool.add(other_boot)  # same seq, another boot: another frame
    assert (len(spool), spool.duplicates) == (2, 1)
    assert spool.holds((ROBOT, "boot-b", 0)) and not spool.holds((ROBOT, "boot-b", 1))
    spool.close()
    # A new boot of a robot finished the file of its previous boot.
    assert sorted(p.suffix for p in spool.files()) == [".mcap", ".mcap"]


def test_memory_keeps_the_newest_frames_and_disk_keeps_all(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path, SpoolConfig(memory_frames=3))
    for keyframe in keyframes[:8]:
        spool.add(keyframe)
    assert [f.seq for f in spool.frames()] == [5, 6, 7]
    spool.close()
    assert sorted(f.seq for p in spool.files() for f in read_spool_file(p)) == list(range(8))


def indexed_read_fails(path: Path) -> bool:
    try:
        list(iter_messages(path))
    except DatasetError:
        return True
    return False


def test_a_damaged_chunk_loses_only_its_own_frames(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path / "spool")
    for keyframe in keyframes:
        spool.add(keyframe)
        spool.sync()  # a chunk each, as the acks of a slow robot make them
    spool.close()
    [path] = spool_files(tmp_path / "spool")
    whole = path.read_bytes()
    read_back, fatal_before, calibration_lost = [], [], 0
    for at in range(len(MAGIC), len(whole) - len(MAGIC), 499):  # a bad byte here or there
        damaged = bytearray(whole)
        damaged[at] ^= 0xFF
        path.write_bytes(bytes(damaged))
        try:
            read_back.append(len(read_spool_file(path)))
        except DatasetError:
            # The one record no frame decodes without: the file's rig.
            with pytest.raises(DatasetError):
                open_dataset(path)
            calibration_lost += 1
            continue
        if indexed_read_fails(path):  # the whole file, before: every frame lost
            fatal_before.append(bytes(damaged))
    assert fatal_before  # the damage this test is about
    assert min(read_back) >= len(keyframes) - 1 and max(read_back) == len(keyframes)
    assert calibration_lost <= 3  # a few hundred bytes of the file's tens of kB
    path.write_bytes(fatal_before[0])
    restarted = Spool(tmp_path / "spool")  # as a restart finds the damaged file
    assert len(restarted) >= len(keyframes) - 1
    restarted.close()


def test_replay_reads_spool_files_and_plain_datasets(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path / "spool")
    for keyframe in keyframes[:4]:
        spool.add(keyframe)
    spool.close()
    [spooled] = spool.files()
    assert keys_of(load_frames(spooled)) == [(ROBOT, "boot-a", s) for s in range(4)]

    with DatasetWriter(tmp_path / "rec", keyframes[0].rig) as writer:
        for keyframe in keyframes[:4]:
            writer.write_scan(keyframe.frame.scan)
            if keyframe.frame.truth is not None:
                writer.write_truth(keyframe.frame.truth)
    replayed = load_frames(tmp_path / "rec.mcap")
    assert [(f.robot, f.boot, f.seq) for f in replayed] == [("replay", "rec", s) for s in range(4)]


def test_retention_removes_the_oldest_finished_files_never_the_one_being_written(
    tmp_path: Path, keyframes: list[Keyframe]
) -> None:
    spool = Spool(tmp_path)
    for boot, seqs in (("boot-a", (0, 1)), ("boot-b", (2, 3, 4)), ("boot-c", (5,))):
        for seq in seqs:  # a new boot finishes the file of the boot before
            spool.add(Keyframe(ROBOT, boot, seq, keyframes[seq].rig, keyframes[seq].frame))
    spool.sync()
    finished = sorted(p for p in spool.files() if p.suffix == ".mcap")
    assert len(finished) == 2 and len(spool) == 6
    now = time.time()
    for age, path in zip((3 * DAY, 2 * DAY), finished, strict=True):
        os.utime(path, (now - age, now - age))
    writing = next(p for p in spool.files() if p.suffix == ".part")
    os.utime(writing, (now - 9 * DAY, now - 9 * DAY))  # old, but still being written
    assert spool.prune(RetentionConfig(max_bytes=None, max_age_s=2.5 * DAY), now) == [finished[0]]
    assert len(spool) == 4 and writing.exists()
    assert spool.prune(RetentionConfig(max_bytes=1, max_age_s=None), now) == [finished[1]]
    assert spool.files() == [writing] and len(spool) == 1
    assert [f.seq for f in spool.frames()] == [0, 1, 2, 3, 4, 5]  # rounds keep what they had
    spool.close()
