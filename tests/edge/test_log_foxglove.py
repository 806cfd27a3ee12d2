"""The edge's run log opens in Foxglove: every /scan validates against its LaserScan."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from common.data.runlog import RunLog
from common.shutdown import Workers
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from common.wire.inbox import DropCounter
from edge.recorder import Recorder
from edge.sources import SourceFrame
from tests.foxglove_scan import check_scan_channel


def test_every_scan_of_an_edge_log_is_a_valid_foxglove_laser_scan(tmp_path: Path) -> None:
    preset = jrdb_like()  # no-return = NaN, and beyond range_max
    frames = simulate_frames(preset, seed=3, seconds=1.0)
    assert any(np.isnan(f.scan.ranges).any() for f in frames)
    log = RunLog(tmp_path, "robot0-boot", preset.rig)
    recorder = Recorder(log, DropCounter("test"), Workers(logging.getLogger("test")))
    for frame in frames:
        recorder.frame(SourceFrame(frame, preset.rig))
        recorder.detections(frame.scan.stamp_ns, np.zeros((1, 2)), np.ones(1), None)
    recorder.close()
    (segment,) = recorder.segments
    assert check_scan_channel(segment) == len(frames)
