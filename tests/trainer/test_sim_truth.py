"""The simulator's ground truth joins the keyframe of its robot and stamp, and only that."""

from __future__ import annotations

import dataclasses

import numpy as np

from common.sim.scenarios import budget_robot
from common.sim.simulation import simulate_frames
from common.wire.messages import Keyframe, SimTruthMsg
from trainer.sim_truth import SimTruthJoin


def test_truth_joins_its_robots_keyframe_of_the_same_stamp_and_old_truth_is_forgotten() -> None:
    preset = budget_robot()
    frames = simulate_frames(preset, 1, 1.0)
    join = SimTruthJoin(per_robot=3)
    for frame in frames[:5]:
        assert frame.truth is not None
        join.add(SimTruthMsg("r1", frame.truth))

    def keyframe(robot: str, index: int) -> Keyframe:
        bare = dataclasses.replace(frames[index], truth=None)
        return Keyframe(robot, "boot", index, preset.rig, bare)

    joined = join.attach(keyframe("r1", 4))
    assert joined.frame.truth is not None
    np.testing.assert_array_equal(joined.frame.truth.ids, frames[4].truth.ids)  # type: ignore[union-attr]
    assert join.attach(keyframe("r2", 4)).frame.truth is None  # another robot's stamp
    assert join.attach(keyframe("r1", 0)).frame.truth is None  # beyond the 3 kept
    assert join.attach(keyframe("r1", 7)).frame.truth is None  # no truth of that scan
    with_truth = Keyframe("r1", "boot", 9, preset.rig, frames[1])
    assert join.attach(with_truth) is with_truth  # a frame's own truth stays
    assert (join.attached, join.missing) == (1, 3)
