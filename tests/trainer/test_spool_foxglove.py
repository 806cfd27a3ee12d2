"""A trainer spool segment opens in Foxglove: every /scan validates against its LaserScan."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.sim.scenarios import budget_robot, drow_like
from common.sim.simulation import simulate_frames
from common.wire.messages import Keyframe
from tests.foxglove_scan import check_scan_channel
from trainer.spool import Spool


def test_every_scan_of_a_spool_segment_is_a_valid_foxglove_laser_scan(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    sent = 0
    # drow-like reports no-return as inf, the budget robot as 0: both must become NaN views.
    for robot, preset in (("r1", drow_like()), ("r2", budget_robot())):
        frames = simulate_frames(preset, seed=5, seconds=1.0)[::2]
        assert any((~f.scan.valid()).any() for f in frames)
        for seq, frame in enumerate(frames):
            assert spool.add(Keyframe(robot, "boot-a", seq, preset.rig, frame))
            sent += 1
    spool.close()
    files = spool.files()
    assert len(files) == 2
    assert sum(check_scan_channel(path) for path in files) == sent
    assert all(np.isfinite(f.frame.scan.ranges).any() for f in spool.frames())
