"""The edge's people tracks: the tracker and the static flag on the detect thread.

``EdgeTracks.step`` runs after a scan's detections are out and gives the scan's
``TracksMsg`` (every track, in the scan's frame and stamp). A stream whose time goes
backwards (a replay that loops, a restarted source) starts the tracks afresh; a scan the
tracker refuses (NaN, a repeated stamp) raises ``TrackingError`` for the agent to count.
"""

from __future__ import annotations

import numpy as np

from common.data.frame import Frame
from common.data.sensors import Rig
from common.perception.tracking.motion import pose_of
from common.perception.tracking.static import StaticFlagger
from common.perception.tracking.tracker import Tracker
from common.wire.messages import TracksMsg
from edge.config import TrackingConfig


class EdgeTracks:
    """One robot's tracker and static flag."""

    def __init__(self, robot: str, config: TrackingConfig) -> None:
        self._robot = robot
        self._tracker = Tracker(config.tracker)
        self._flagger = StaticFlagger(config.static)
        self.resets = 0  # streams restarted: time went backwards

    def step(
        self,
        frame: Frame,
        rig: Rig,
        xy: np.ndarray,
        scores: np.ndarray,
        model_version: int | None,
    ) -> TracksMsg:
        """The tracks after this scan's detections (D, 2), (D,) in its scan frame;
        TrackingError or MessageError when the scan cannot be tracked."""
        scan = frame.scan
        last = self._tracker.last_stamp_ns
        if last is not None and scan.stamp_ns < last:
            self._tracker.reset()
            self._flagger.reset()
            self.resets += 1
        pose = pose_of(frame.odometry)
        tracks = self._tracker.step(scan.stamp_ns, xy, scores, pose)
        static = self._flagger.step(tracks, frame, rig)
        xy_scan, velocity, covariance = tracks.in_scan_frame()
        return TracksMsg(
            robot=self._robot,
            stamp_ns=scan.stamp_ns,
            frame_id=scan.frame_id,
            model_version=model_version,
            odom_pose=None if frame.odometry is None else (pose.x, pose.y, pose.yaw),
            ids=tracks.ids,
            states=tuple(tracks.state_names()),
            scores=tracks.scores,
            static=static,
            xy=xy_scan,
            velocity=velocity,
            covariance=covariance,
        )


def reported(message: TracksMsg, *, suppress_static: bool) -> np.ndarray:
    """(T,) the tracks outputs show: confirmed or lost, and not static when suppressed."""
    shown = np.array([state != "tentative" for state in message.states], dtype=bool)
    if suppress_static:
        shown &= ~message.static
    return shown
