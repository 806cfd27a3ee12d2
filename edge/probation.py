"""Probation of a new version on the robot, and the watch after it takes over (pure parts).

A version a round published first runs in shadow beside the running one; the agent's scan
loop feeds both versions' detections of a shadow scan here, with the scan's pseudo-labels
inside the cameras' views (``common.perception.pseudo_labels``: the trainer's rule). Only
what lies inside those views is scored: outside them the labels know nothing, and a
detection there would count as a false alarm against no label. ``decide`` judges the
evidence once there is enough of it, with the paired bootstrap interval of the AP
difference the trainer's gate uses (``common.perception.comparison``).

Once a version runs, ``DetectionStats`` over its first scans are compared with those of the
version it replaced (``collapse_problem``): a version whose detections collapse (almost no
confident detections, scores fallen to nothing) goes back to the last known good one.

The parameters are ``edge.config.ProbationConfig``; nothing here keeps time or threads.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from common.data.frame import Frame, GroundTruth
from common.data.sensors import Rig
from common.perception.comparison import FrameDetections, PairedComparison, compare_paired
from common.perception.pseudo_labels import in_frame_views
from edge.config import ProbationConfig

Admission = Literal["direct", "probation", "watched"]


def admission(
    config: ProbationConfig,
    *,
    at_once: bool,
    same_weights: bool,
    known_good: bool,
    has_running: bool,
) -> Admission:
    """How a version handed to the agent starts running.

    ``direct``: at once and trusted (what the channel says to run at once: an operator's pin
    or rollback, or the active version a halted rollout recalls a canary to; the running
    weights again, a version this robot already found good, or nothing running to compare
    with); ``probation``: in shadow first, then watched; ``watched``: at once, then watched
    (probation disabled). A round's version, staged on canaries or active, is neither.
    """
    if at_once or same_weights or known_good or not has_running:
        return "direct"
    return "probation" if config.enabled else "watched"


# ---------------------------------------------------------------- the shadow


def in_views(frame: Frame, rig: Rig, xy: np.ndarray, scores: np.ndarray) -> FrameDetections:
    """The detections (D, 2), (D,) inside the views of the cameras whose boxes came with
    the frame: what is scored against its pseudo-labels."""
    keep = in_frame_views(frame, rig, xy)
    return np.asarray(xy)[keep], np.asarray(scores)[keep]


def shadow_due(scans_with_boxes: int, every_k: int) -> bool:
    """Whether the ``scans_with_boxes``-th scan with camera boxes (from 1) gets a shadow run."""
    return (scans_with_boxes - 1) % every_k == 0


def within_budget(shadow_s: float, busy_s: float, cpu_share: float) -> bool:
    """Whether the shadow may run again: it took at most ``cpu_share`` of the detector
    thread's busy time so far (``busy_s`` includes the shadow's ``shadow_s``)."""
    return shadow_s <= cpu_share * busy_s


@dataclass
class ShadowEvidence:
    """Both versions' scored detections and the pseudo-labels of each shadow scan."""

    candidate: list[FrameDetections] = field(default_factory=list)
    reference: list[FrameDetections] = field(default_factory=list)
    truths: list[GroundTruth] = field(default_factory=list)
    people: int = 0

    def add(
        self, candidate: FrameDetections, reference: FrameDetections, truth: GroundTruth
    ) -> None:
        self.candidate.append(candidate)
        self.reference.append(reference)
        self.truths.append(truth)
        self.people += int(truth.visible.sum())

    @property
    def scans(self) -> int:
        return len(self.truths)

    def blocks(self, block_s: float) -> list[int]:
        """A label per scan: which ``block_s`` of sensor time since the first it falls in
        (scans of one stretch are of one place, and resampled together)."""
        if not self.truths:
            return []
        first = self.truths[0].stamp_ns
        return [(t.stamp_ns - first) // int(block_s * 1e9) for t in self.truths]


@dataclass(frozen=True)
class Decision:
    passed: bool
    reason: str
    figures: Mapping[str, float]


def decide(evidence: ShadowEvidence, config: ProbationConfig) -> Decision | None:
    """The verdict once there is evidence enough, None while there is not (pure).

    One decision, at the first moment there is enough: looking again and again until the
    candidate happens to pass would make a loss pass by chance.
    """
    blocks = evidence.blocks(config.block_s)
    enough = (
        evidence.scans >= config.min_scans
        and evidence.people >= config.min_people
        and len(set(blocks)) >= config.min_blocks
    )
    if not enough:
        if evidence.scans < config.max_scans:
            return None
        return Decision(
            False,
            f"too little evidence: {evidence.people} labelled people in {evidence.scans} "
            f"shadow scans over {len(set(blocks))} blocks of {config.block_s:g} s, need "
            f"{config.min_people} people in {config.min_blocks} blocks",
            {
                "scans": float(evidence.scans),
                "people": float(evidence.people),
                "blocks": float(len(set(blocks))),
            },
        )
    comparison = compare_paired(
        evidence.candidate,
        evidence.reference,
        evidence.truths,
        radius=config.radius,
        resamples=config.resamples,
        confidence=config.confidence,
        seed=config.seed,
        blocks=blocks,
    )
    loss = comparison.loss(config.tolerance, config.margin)
    return Decision(
        loss is None,
        f"{comparison.describe()} against pseudo-labels in the cameras' views: "
        f"{loss or 'no significant loss'}",
        comparison_figures(comparison),
    )


def comparison_figures(c: PairedComparison) -> dict[str, float]:
    """The comparison's numbers for an event (finite ones only: events carry no NaN)."""
    values = {
        "candidate_ap": c.candidate,
        "reference_ap": c.reference,
        "difference": c.difference,
        "low": c.low,
        "high": c.high,
        "confidence": c.confidence,
        "scans": float(c.frames),
        "blocks": float(c.blocks),
        "people": float(c.people),
    }
    return {k: float(v) for k, v in values.items() if math.isfinite(v)}


# ---------------------------------------------------------------- the watch


@dataclass(frozen=True)
class DetectionStats:
    """What a version's detections looked like over some scans."""

    scans: int
    rate: float  # detections scoring at least collapse_score, per scan
    mean_top_score: float  # of each scan's best detection (0 without any)

    def describe(self) -> str:
        return (
            f"{self.rate:.2f} confident detections per scan, mean top score "
            f"{self.mean_top_score:.3f} over {self.scans} scans"
        )


class StatsWindow:
    """Per-scan statistics of the running version's newest ``size`` scans."""

    def __init__(self, size: int, score: float) -> None:
        self._score = score
        self._scans: deque[tuple[int, float]] = deque(maxlen=max(size, 1))

    def add(self, scores: np.ndarray) -> None:
        scores = np.asarray(scores)
        top = float(scores.max()) if len(scores) else 0.0
        self._scans.append((int((scores >= self._score).sum()), top))

    def __len__(self) -> int:
        return len(self._scans)

    def stats(self) -> DetectionStats:
        if not self._scans:
            return DetectionStats(0, math.nan, math.nan)
        confident, tops = zip(*self._scans, strict=True)
        n = len(self._scans)
        return DetectionStats(n, sum(confident) / n, sum(tops) / n)


def collapse_problem(
    baseline: DetectionStats, current: DetectionStats, config: ProbationConfig
) -> str | None:
    """Why ``current`` (the new version) looks collapsed next to ``baseline`` (the version
    it replaced), or None. A baseline without confident detections (an empty place) says
    nothing about the rate."""
    problems = []
    if baseline.rate > 0 and current.rate < config.collapse_rate_ratio * baseline.rate:
        problems.append(
            f"rate {current.rate:.2f} < {config.collapse_rate_ratio:g} x {baseline.rate:.2f}"
        )
    if (
        baseline.mean_top_score > 0
        and current.mean_top_score < config.collapse_top_score_ratio * baseline.mean_top_score
    ):
        problems.append(
            f"mean top score {current.mean_top_score:.3f} < "
            f"{config.collapse_top_score_ratio:g} x {baseline.mean_top_score:.3f}"
        )
    return "; ".join(problems) or None


def stats_figures(baseline: DetectionStats, current: DetectionStats) -> dict[str, float]:
    values = {
        "rate": current.rate,
        "mean_top_score": current.mean_top_score,
        "scans": float(current.scans),
        "baseline_rate": baseline.rate,
        "baseline_mean_top_score": baseline.mean_top_score,
        "baseline_scans": float(baseline.scans),
    }
    return {k: float(v) for k, v in values.items() if math.isfinite(v)}
