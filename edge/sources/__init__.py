"""Sensor sources of the edge agent: the simulator as a live robot and MCAP replay."""

from edge.sources.base import Source, SourceFrame
from edge.sources.replay import ReplaySource
from edge.sources.sim import SimSource

__all__ = ["ReplaySource", "SimSource", "Source", "SourceFrame"]
