"""Is one detector better than another on the same frames, and how sure is that?

A paired bootstrap: each resample draws blocks of frames with replacement and scores both
detectors on the same draw, so what the two share (the same hard frames, the same crowds)
cancels out of their difference. The interval is the percentile interval of the AP
difference over the resamples. A block is the unit of independence: the frames of one
stretch of time (one place, one crowd) are alike, and resampling them one by one would
claim as much certainty from twenty frames of one corridor as from twenty corridors. Without
blocks every frame is its own.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from common.data.frame import GroundTruth
from common.perception.evaluation import (
    ap_of_gains,
    filter_visible,
    matching_gains,
    stack_detections,
    stack_truth,
)

FrameDetections = tuple[np.ndarray, np.ndarray]  # xy (D, 2), scores (D,)


@dataclass(frozen=True)
class PairedComparison:
    """AP of a candidate and a reference on the same frames, and the interval of the
    difference. ``candidate``, ``reference`` and the bounds are NaN without any person."""

    radius: float
    candidate: float
    reference: float
    low: float  # the difference's interval at ``confidence``
    high: float
    confidence: float
    frames: int
    people: int  # visible ones, the AP's denominator
    resamples: int
    blocks: int  # the units resampled

    @property
    def difference(self) -> float:
        return self.candidate - self.reference

    def loss(self, tolerance: float, margin: float) -> str | None:
        """Why the candidate may be worse than the reference, or None: it is worse when the
        difference is below ``-tolerance``, possibly worse when the interval's low end is
        below ``-margin``, and no figure judges nothing (the trainer's gate, the edge's
        probation)."""
        if not all(math.isfinite(v) for v in (self.candidate, self.reference, self.low, self.high)):
            return "no figure to judge by"
        if self.difference < -tolerance:
            return f"worse by more than {tolerance:g}"
        if self.low < -margin:
            return f"could be worse by more than {margin:g}"
        return None

    def unsure(self, tolerance: float, margin: float) -> bool:
        """A loss (``loss``) that is not credible: the figures are there and the interval
        still reaches up to ``-tolerance``. Too little evidence to tell either way, where a
        whole interval below it would be evidence of a loss."""
        return self.loss(tolerance, margin) is not None and self.high >= -tolerance

    def describe(self) -> str:
        """``AP0.5 0.412 vs 0.388: +0.024 [90% -0.006, +0.051], ...``."""
        return (  # e.g. "..., 60 frames in 12 blocks, 412 people"
            f"AP{self.radius:g} {self.candidate:.3f} vs {self.reference:.3f}: "
            f"{self.difference:+.3f} [{100 * self.confidence:.0f}% {self.low:+.3f}, "
            f"{self.high:+.3f}], {self.frames} frames in {self.blocks} blocks, "
            f"{self.people} people"
        )


@dataclass(frozen=True)
class _Scored:
    """One detector's detections on the frames, flat, each with its matching gain (which a
    resample keeps: ``common.perception.evaluation.matching_gains``)."""

    scores: np.ndarray  # (D,)
    gains: np.ndarray  # (D,) 0 or 1
    start: np.ndarray  # (F + 1,) frame f's detections are [start[f], start[f + 1])
    people: np.ndarray  # (F,) visible people per frame

    def ap(self, frames: np.ndarray) -> float:
        """AP over the frames drawn (K,), a repeated frame counting as another frame."""
        rows = _rows(self.start, frames)
        return ap_of_gains(self.scores[rows], self.gains[rows], int(self.people[frames].sum()))


def _rows(start: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Indices (R,) of the drawn frames' (K,) rows in a flat array sliced by ``start``."""
    lengths = start[frames + 1] - start[frames]  # (K,)
    first = np.repeat(start[frames], lengths)  # (R,)
    offset = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return first + offset


def _score(
    detections: Sequence[FrameDetections], truths: Sequence[GroundTruth], radius: float
) -> _Scored:
    xy, scores, frame = stack_detections(detections)  # (D, 2), (D,), (D,)
    gts_xy, gts_frame = filter_visible(*stack_truth(truths))  # (G, 2), (G,)
    counts = np.bincount(frame, minlength=len(detections))  # (F,)
    return _Scored(
        scores=scores,
        gains=matching_gains(xy, scores, frame, gts_xy, gts_frame, radius),
        start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        people=np.bincount(gts_frame, minlength=len(truths)).astype(np.int64),
    )


def compare_paired(
    candidate: Sequence[FrameDetections],
    reference: Sequence[FrameDetections],
    truths: Sequence[GroundTruth],
    *,
    radius: float = 0.5,
    resamples: int = 300,
    confidence: float = 0.9,
    seed: int = 0,
    blocks: Sequence[Hashable] | None = None,
) -> PairedComparison:
    """Both detectors' AP at ``radius`` on the aligned frames, and a paired bootstrap
    interval of the difference over ``blocks`` (a label per frame; None: each frame its
    own). Seeded: the same inputs give the same interval."""
    if not len(candidate) == len(reference) == len(truths):
        raise ValueError(
            f"frames: {len(candidate)} of candidate, {len(reference)} of reference, "
            f"{len(truths)} of truth"
        )
    if blocks is not None and len(blocks) != len(truths):
        raise ValueError(f"{len(blocks)} block labels for {len(truths)} frames")
    if not 0.0 < confidence < 1.0 or resamples < 1:
        raise ValueError(
            f"need 0 < confidence < 1 and resamples >= 1, got {confidence}, {resamples}"
        )
    ours, theirs = _score(candidate, truths, radius), _score(reference, truths, radius)
    n = len(truths)
    people = int(ours.people.sum())
    everything = np.arange(n)
    cand_ap = ours.ap(everything) if n else math.nan
    ref_ap = theirs.ap(everything) if n else math.nan
    members = _members(n if blocks is None else blocks)
    low = high = math.nan
    if people:
        rng = np.random.default_rng(seed)
        draws = rng.integers(0, len(members), size=(resamples, len(members)))  # (B, K)
        frames = [np.concatenate([members[k] for k in draw]) for draw in draws]
        diffs = np.array([ours.ap(f) - theirs.ap(f) for f in frames])
        # A draw without a visible person has no AP: it says nothing either way.
        diffs = diffs[np.isfinite(diffs)]
        tail = 100.0 * (1.0 - confidence) / 2.0
        low, high = (float(v) for v in np.percentile(diffs, [tail, 100.0 - tail]))
    return PairedComparison(
        radius=radius,
        candidate=float(cand_ap),
        reference=float(ref_ap),
        low=low,
        high=high,
        confidence=confidence,
        frames=n,
        people=people,
        resamples=resamples,
        blocks=len(members),
    )


def _members(blocks: int | Sequence[Hashable]) -> list[np.ndarray]:
    """The frames (indices) of each block, blocks in order of first appearance; an int
    ``n``: n blocks of one frame each."""
    if isinstance(blocks, int):
        return [np.array([i]) for i in range(blocks)]
    found: dict[Hashable, list[int]] = {}
    for i, label in enumerate(blocks):
        found.setdefault(label, []).append(i)
    return [np.array(members) for members in found.values()]
