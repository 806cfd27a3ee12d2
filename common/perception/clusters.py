"""Person-sized clusters of a scan: where the LiDAR alone says someone may stand.

No camera looks behind a robot with one forward camera, so out of its view the only
evidence of a person is the scan's own shape: legs are short runs of points standing out
from what is around them. A scan is cut into segments wherever consecutive usable points
lie more than ``jump_m`` apart; segments no wider than ``max_width_m`` (a leg, two legs
together, a bin or a chair leg; not a wall or a counter) are kept, and their points are
mean-shifted with the pseudo-labels' kernel (``common.perception.pseudo_labels``), so
that the two legs of a person merge into one location, found as a camera's pseudo-label
would find it. Clutter passes too, and so does a piece of wall seen through the gap between
two legs: the clusters are candidates for a tracker to follow people through
(``trainer.propagation``), never labels on their own. (Dropping the segments that lie
behind both their neighbours cut a fifth of the clusters but made the labels the tracks
carried on budget-robot worse, 92 % to 80 % within 0.5 m of a person, so they stay.)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from common.data.geometry import polar_to_xy
from common.perception.pseudo_labels import DEFAULT_PARAMS as DEFAULT_LABEL_PARAMS
from common.perception.pseudo_labels import PseudoLabelParams, label_candidates, mean_shift


class ClusterParams(BaseModel):
    """How a scan is cut into person-sized clusters."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    jump_m: float = Field(0.15, gt=0.0, description="a gap this wide between points cuts")
    max_width_m: float = Field(0.4, gt=0.0, description="wider segments are not legs")
    min_points: int = Field(2, ge=1, description="segments with fewer points are noise")
    merge_m: float = Field(0.3, gt=0.0, description="modes closer than this are one person")


DEFAULT_PARAMS = ClusterParams()
_SHIFT_TOLERANCE_M = 0.01
_SHIFT_ITERATIONS = 100


def segment_bounds(points_xy: np.ndarray, beams: np.ndarray, jump: float) -> np.ndarray:
    """(S, 2) start and end (exclusive) of each run of usable points (K, 2), beams (K,):
    a run is cut where two neighbours lie farther apart than ``jump`` or a beam between
    them is missing (one missing beam is a dropout and does not cut)."""
    if not len(points_xy):
        return np.zeros((0, 2), dtype=np.int64)
    gap = np.linalg.norm(np.diff(points_xy, axis=0), axis=1)  # (K - 1,)
    cut = np.flatnonzero((gap > jump) | (np.diff(beams) > 2)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(points_xy)]])
    return np.stack([starts, ends], axis=1).astype(np.int64)


def person_clusters(
    ranges: npt.ArrayLike,
    angles: npt.ArrayLike,
    labels: PseudoLabelParams = DEFAULT_LABEL_PARAMS,
    params: ClusterParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """Locations (C, 2) in the scan frame of the person-sized clusters of a scan (N,): the
    points the pseudo-labels may use (``labels.max_range``) mean-shifted as they are
    (``labels.mean_shift_radius``)."""
    r = np.asarray(ranges, dtype=np.float64)
    beams = np.flatnonzero(label_candidates(r, labels.max_range))  # (K,)
    points = polar_to_xy(r[beams], np.asarray(angles, dtype=np.float64)[beams])  # (K, 2)
    bounds = segment_bounds(points, beams, params.jump_m)  # (S, 2)
    width = np.linalg.norm(points[bounds[:, 1] - 1] - points[bounds[:, 0]], axis=1)  # (S,)
    narrow = (bounds[:, 1] - bounds[:, 0] >= params.min_points) & (width <= params.max_width_m)
    kept = bounds[narrow]  # (S', 2)
    if not len(kept):
        return np.zeros((0, 2))
    member = np.concatenate([np.arange(s, e) for s, e in kept])
    legs = points[member]  # (M, 2) the points of every kept segment
    modes: list[np.ndarray] = []
    for s, e in kept:
        centre = points[s:e].mean(axis=0)
        start = legs[np.argmin(np.linalg.norm(legs - centre, axis=1))]
        radius = labels.mean_shift_radius
        mode = mean_shift(legs, start, radius, _SHIFT_TOLERANCE_M, _SHIFT_ITERATIONS)
        if not modes or np.min(np.linalg.norm(np.stack(modes) - mode, axis=1)) > params.merge_m:
            modes.append(mode)
    return np.stack(modes)
