"""The simulated robot's ground truth, joined to its keyframes by robot and scan stamp.

With ``sim_truth`` the trainer hears ``rt/sim/{robot}/truth`` (``SimTruthMsg``, published by
``rangeteach sim serve`` for every scan) and gives a keyframe of that robot whose frame has
no truth the truth of the same stamp, before it is spooled: the gate then validates against
ground truth, as with the in-process simulated robot, while the truth never travels the
edge's data path. Never enable it on a real fleet: anyone on the bus could steer the gate.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict

from common.data.frame import GroundTruth
from common.wire.messages import Keyframe, SimTruthMsg

TRUTHS_PER_ROBOT = 4096  # about 4.5 minutes of a 15 Hz LiDAR: a keyframe comes long before


class SimTruthJoin:
    """Recent truths per robot by stamp; ``attach`` puts one into its keyframe."""

    def __init__(self, per_robot: int = TRUTHS_PER_ROBOT) -> None:
        self._per_robot = per_robot
        self._truths: dict[str, OrderedDict[int, GroundTruth]] = {}
        self.attached = 0
        self.missing = 0

    def add(self, message: SimTruthMsg) -> None:
        truths = self._truths.setdefault(message.robot, OrderedDict())
        truths[message.truth.stamp_ns] = message.truth
        while len(truths) > self._per_robot:
            truths.popitem(last=False)

    def attach(self, keyframe: Keyframe) -> Keyframe:
        """``keyframe`` with the truth of its robot and stamp, if its frame has none."""
        if keyframe.frame.truth is not None:
            return keyframe
        truths = self._truths.get(keyframe.robot)
        truth = None if truths is None else truths.get(keyframe.frame.scan.stamp_ns)
        if truth is None:
            self.missing += 1
            return keyframe
        self.attached += 1
        frame = dataclasses.replace(keyframe.frame, truth=truth)
        return dataclasses.replace(keyframe, frame=frame)
