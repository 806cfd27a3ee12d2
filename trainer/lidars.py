"""A channel trains on one LiDAR: which of its robots' frames are of it.

A model learns the beams it is fed (their number, bearings and spacing), so a version is
tied to the LiDAR of its training frames (its manifest's ``scan_geometry``) and the edge
refuses it on another. A channel's LiDAR is its active version's ``scan_geometry``; a
channel whose active version has none (a generic seed model) takes the LiDAR with the most
frames when it first selects (ties: fewer beams, then the smaller angles, so the choice
never depends on the order frames came in). Frames of any other LiDAR are left out of the
channel's rounds, counted per robot: they belong on a channel of their own
(``channel_robots``).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from common.data.sensors import LidarSpec
from common.perception.weights import ScanGeometry
from trainer.rounds import EventSink
from trainer.spool import SpooledFrame

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarSelection:
    """The frames of one channel's LiDAR."""

    lidar: ScanGeometry | None  # the channel's; None: no frame of a usable LiDAR yet
    frames: list[SpooledFrame]  # of that LiDAR, in the order given
    skipped: Counter[str]  # robot -> frames of another LiDAR
    chosen: str = ""  # how a channel without a LiDAR chose this one, for the log

    def skipped_reason(self) -> str:
        robots = ", ".join(f"{robot}: {n}" for robot, n in sorted(self.skipped.items()))
        mine = "none yet" if self.lidar is None else self.lidar.describe()
        return f"frames of another LiDAR than the channel's ({mine}) left out ({robots})"


def geometry_of(lidar: LidarSpec) -> ScanGeometry | None:
    """The geometry of a rig's LiDAR; None for one no model can be tied to (its
    ``angle_min`` beyond a full turn: ScanGeometry refuses it)."""
    try:
        return ScanGeometry.of_lidar(lidar)
    except ValueError:
        return None


def lidar_groups(frames: Sequence[SpooledFrame]) -> dict[ScanGeometry, list[SpooledFrame]]:
    """Frames by the geometry of their LiDAR (frames of an unusable LiDAR are left out)."""
    geometries: dict[LidarSpec, ScanGeometry | None] = {}  # a fleet has few LiDARs
    groups: dict[ScanGeometry, list[SpooledFrame]] = {}
    for f in frames:
        lidar = f.rig.lidar
        if lidar not in geometries:
            geometries[lidar] = geometry_of(lidar)
        geometry = geometries[lidar]
        if geometry is None:
            continue
        # Geometries within ANGLE_TOLERANCE of each other are one LiDAR to the edge.
        same = next((g for g in groups if g.fits(geometry)), geometry)
        groups.setdefault(same, []).append(f)
    return groups


def most_frames(groups: dict[ScanGeometry, list[SpooledFrame]]) -> ScanGeometry:
    """The LiDAR with the most frames; ties by fewer beams, then the smaller angles."""
    return min(
        groups,
        key=lambda g: (-len(groups[g]), g.beams, g.angle_min, g.angle_increment),
    )


def select_lidar(frames: Sequence[SpooledFrame], lidar: ScanGeometry | None) -> LidarSelection:
    """The frames of ``lidar`` (None: choose the LiDAR with the most frames) and, per
    robot, how many were of another."""
    chosen = ""
    if lidar is None:
        groups = lidar_groups(frames)
        if not groups:
            return LidarSelection(None, [], Counter(f.robot for f in frames))
        lidar = most_frames(groups)
        if len(groups) > 1:
            counts = ", ".join(f"{g.describe()}: {len(groups[g])}" for g in groups)
            chosen = f"the LiDAR with the most frames of {len(groups)} ({counts})"
        else:
            chosen = "the only LiDAR of the frames"
    matching: list[SpooledFrame] = []
    skipped: Counter[str] = Counter()
    for f in frames:
        if lidar.fits(f.rig.lidar):
            matching.append(f)
        else:
            skipped[f.robot] += 1
    return LidarSelection(lidar, matching, skipped, chosen)


def report_selection(channel: str, selection: LidarSelection, events: EventSink) -> None:
    """Log and record a channel's choice of LiDAR and the frames it left out."""
    lidar = selection.lidar
    if lidar is not None and selection.chosen:
        _log.info("%s trains on %s: %s", channel, lidar.describe(), selection.chosen)
        events(
            "channel_lidar",
            {
                "channel": channel,
                "lidar": lidar.model_dump(mode="json"),
                "chosen": selection.chosen,
            },
        )
    if selection.skipped:
        _log.warning(
            "%s: %s; give those robots a channel of their own (channel_robots)",
            channel,
            selection.skipped_reason(),
        )
        events(
            "frames_skipped",
            {
                "channel": channel,
                "lidar": None if lidar is None else lidar.model_dump(mode="json"),
                "skipped": dict(sorted(selection.skipped.items())),
                "reason": "another LiDAR",
            },
        )
