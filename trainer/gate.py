"""Whether a round's candidate may replace the active version: on data from places it never
trained on, with enough evidence, and an interval rather than one number.

Evidence comes in sets, each scored and judged on its own:
- ``newest``: the newest ``holdout_fraction`` of each robot's frames in the window (the place
  it is going), with ``guard_s`` of sensor time before it trained on by no one (still the
  same place). The next round trains on these frames: by then newer ones validate.
- ``robots``: every frame of the ``holdout_robots`` (another robot, another site); they
  never train the channel.
- ``canary``: recordings an operator registered for the channel (``rangeteach trainer
  canary add``), with truth or curated boxes; they never train anything.

A set is scored on ground truth when every frame has it (the simulator, a canary with
truth). Otherwise (every real robot) it is scored against the pseudo-labels of its frames,
which the candidate never trained on, and only inside the views of the cameras whose boxes
came with the frame, where those labels say anything: a proxy, named ``pseudo_`` wherever
it is reported. Each set needs ``min_frames`` frames and ``min_people`` people; a set with
fewer, or frames from fewer than ``min_blocks`` stretches of ``block_s`` seconds, is left
out and says so, and with no set left there is no round.

A set passes when the candidate's AP0.5 is at least the active version's minus
``tolerance`` and the low end of the paired bootstrap interval of the difference is at
least ``-margin`` (the candidate is not credibly worse by more than that). The bootstrap
resamples blocks of ``block_s`` seconds, not frames: the frames of one place are alike, and
counting them one by one would claim as much from one corridor as from twenty. The candidate
is published only when every set passes, and the reason names each set's figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import VISIBLE_MIN_POINTS, Frame, GroundTruth
from common.data.sensors import Rig
from common.perception.comparison import FrameDetections, PairedComparison, compare_paired
from common.perception.detector import Detector, Precision, load_model
from common.perception.evaluation import ap_report
from common.perception.pseudo_labels import in_frame_views, pseudo_truth
from common.perception.weights import ScanGeometry
from trainer.dataset import Recording
from trainer.spool import SpooledFrame

ValSource = Literal["ground_truth", "pseudo_labels"]
GATE_RADIUS = 0.5
GATE_METRIC = "AP0.5"
PSEUDO_PREFIX = "pseudo_"


class GateConfig(BaseModel):
    """What a candidate is validated on, and what it must show to be published."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    holdout_fraction: float = Field(
        0.25, gt=0.0, lt=1.0, description="newest share of each robot's window: validates"
    )
    guard_s: float = Field(
        30.0, ge=0.0, description="sensor seconds before it that train nothing (same place)"
    )
    holdout_robots: tuple[str, ...] = Field((), description="robots that only validate")
    min_frames: int = Field(20, ge=1, description="a set with fewer frames...")
    min_people: int = Field(100, ge=1, description="...or fewer people...")
    min_blocks: int = Field(5, ge=2, description="...or fewer blocks of block_s is left out")
    max_frames: int | None = Field(
        400, ge=1, description="frames per set, thinned evenly over it; None: all"
    )
    tolerance: float = Field(
        0.0, ge=-1.0, le=1.0, description="publish if the AP difference >= -this (< 0: gain)"
    )
    margin: float = Field(
        0.02, ge=0.0, le=1.0, description="...and its interval's low end >= -margin"
    )
    block_s: float = Field(
        10.0, gt=0.0, description="sensor seconds of a stream resampled as one (one place)"
    )
    confidence: float = Field(0.9, gt=0.0, lt=1.0, description="of the bootstrap interval")
    resamples: int = Field(200, ge=10, description="bootstrap resamples of the frames")
    seed: int = Field(0, ge=0, description="of the bootstrap: the same data, the same verdict")


@dataclass(frozen=True)
class ValFrame:
    """A frame to validate on, with the stream (robot and boot, or canary recording) whose
    order a multi-scan detector follows where a frame carries no history."""

    stream: tuple[str, str]
    frame: Frame
    rig: Rig

    @classmethod
    def spooled(cls, f: SpooledFrame) -> ValFrame:
        return cls((f.robot, f.boot), f.frame, f.rig)


@dataclass(frozen=True)
class EvidenceSet:
    """Frames of one kind of evidence and what they are scored against."""

    name: str
    frames: list[ValFrame]
    source: ValSource
    truths: list[GroundTruth]

    @property
    def people(self) -> int:
        return sum(int((t.num_points >= VISIBLE_MIN_POINTS).sum()) for t in self.truths)

    def metric(self) -> str:
        return f"{PSEUDO_PREFIX if self.source == 'pseudo_labels' else ''}{GATE_METRIC}"


@dataclass(frozen=True)
class Split:
    """A round's window: what trains, and the sets that validate."""

    train: list[SpooledFrame]
    evidence: list[EvidenceSet]
    left_out: list[str]  # why a set was not used


def split_window(
    window: Sequence[SpooledFrame], config: GateConfig, canary: Sequence[Recording] = ()
) -> Split:
    """Training frames, and the evidence sets with enough evidence (pure)."""
    held_robots = set(config.holdout_robots)
    train: list[SpooledFrame] = []
    newest: list[SpooledFrame] = []
    robots: list[SpooledFrame] = []
    for robot, frames in _by_robot(window).items():
        if robot in held_robots:
            robots.extend(frames)
            continue
        older, segment = _newest_segment(frames, config)
        train.extend(older)
        newest.extend(segment)
    usable, left_out = _of_the_window_lidar(canary, window)
    candidates = [
        evidence_set("newest", [ValFrame.spooled(f) for f in newest], config),
        evidence_set("robots", [ValFrame.spooled(f) for f in robots], config),
        evidence_set(
            "canary",
            [ValFrame(("canary", r.name), f, r.rig) for r in usable for f in r.frames],
            config,
        ),
    ]
    evidence = []
    for s in candidates:
        problem = too_little(s, config)
        if problem is None:
            evidence.append(s)
        elif s.frames or s.name == "newest":
            left_out.append(f"{s.name}: {problem}")
    return Split(train, evidence, left_out)


def _of_the_window_lidar(
    canary: Sequence[Recording], window: Sequence[SpooledFrame]
) -> tuple[list[Recording], list[str]]:
    """The canary recordings of the LiDAR the window's frames come from (a channel trains
    one LiDAR: ``trainer.lidars``), and why any other was left out."""
    if not window:
        return [], []
    lidar = ScanGeometry.of_lidar(window[0].rig.lidar)
    usable, others = [], []
    for r in canary:
        if lidar.fits(r.rig.lidar):
            usable.append(r)
        else:
            others.append(f"canary {Path(r.name).name}: another LiDAR")
    return usable, others


def _by_robot(window: Sequence[SpooledFrame]) -> dict[str, list[SpooledFrame]]:
    """Each robot's frames in arrival order (a boot's are in time order; boots follow)."""
    robots: dict[str, list[SpooledFrame]] = {}
    for f in window:
        robots.setdefault(f.robot, []).append(f)
    return robots


def _newest_segment(
    frames: Sequence[SpooledFrame], config: GateConfig
) -> tuple[list[SpooledFrame], list[SpooledFrame]]:
    """One robot's frames -> (those that may train, its newest segment)."""
    count = math.ceil(config.holdout_fraction * len(frames))
    segment = list(frames[len(frames) - count :])
    first = segment[0]
    guard_from = first.frame.scan.stamp_ns - int(config.guard_s * 1e9)
    older = [
        f
        for f in frames[: len(frames) - count]
        if f.boot != first.boot or f.frame.scan.stamp_ns < guard_from
    ]
    return older, segment


def evidence_set(name: str, frames: Sequence[ValFrame], config: GateConfig) -> EvidenceSet:
    """A set's frames (thinned to ``max_frames``) and what they are scored against."""
    source: ValSource = (
        "ground_truth"
        if frames and all(f.frame.truth is not None for f in frames)
        else "pseudo_labels"
    )
    if source == "pseudo_labels":
        # Without paired boxes nothing is known about who was there.
        frames = [f for f in frames if f.frame.boxes]
    kept = list(_thinned(frames, config.max_frames))
    truths = [truth_of(f, source) for f in kept]
    return EvidenceSet(name, kept, source, truths)


def _thinned(frames: Sequence[ValFrame], limit: int | None) -> Sequence[ValFrame]:
    """At most ``limit`` frames spread evenly over the sequence (every place keeps some)."""
    if limit is None or len(frames) <= limit:
        return frames
    picks = np.unique(np.linspace(0, len(frames) - 1, limit).round().astype(int))
    return [frames[i] for i in picks]


def truth_of(f: ValFrame, source: ValSource) -> GroundTruth:
    """The truth, or the frame's pseudo-labels inside its cameras' views as visible people."""
    if source == "ground_truth":
        assert f.frame.truth is not None
        return f.frame.truth
    return pseudo_truth(f.frame, f.rig)


def too_little(s: EvidenceSet, config: GateConfig) -> str | None:
    """Why a set is not enough evidence, or None."""
    if len(s.frames) < config.min_frames:
        return f"{len(s.frames)} frames, need {config.min_frames}"
    if s.people < config.min_people:
        return f"{s.people} people in {len(s.frames)} frames, need {config.min_people}"
    blocks = len(set(time_blocks(s.frames, config.block_s)))
    if blocks < config.min_blocks:
        return (
            f"{blocks} blocks of {config.block_s:g} s in {len(s.frames)} frames, need "
            f"{config.min_blocks}"
        )
    return None


def detect(
    model_dir: Path,
    frames: Sequence[ValFrame],
    *,
    device: str,
    precision: Precision,
    check: Callable[[], None] = lambda: None,
) -> list[FrameDetections]:
    """A version's detections on each frame, as the edge's detector sees it running on
    every scan: one detector per stream, each stream's frames in time order, a frame with a
    history seen after it (``Detector.detect_frame``; DR-SPAAM then runs T times a
    keyframe), one without after the stream's frames before it. ``check`` runs before each
    frame; what it raises ends the run (a service stopping)."""
    model = load_model(model_dir, precision=precision, device=device)
    order = sorted(
        range(len(frames)), key=lambda i: (frames[i].stream, frames[i].frame.scan.stamp_ns)
    )
    detectors: dict[tuple[str, str], Detector] = {}
    found: dict[int, FrameDetections] = {}
    for i in order:
        check()
        detector = detectors.setdefault(frames[i].stream, Detector(model, device=device))
        detections = detector.detect_frame(frames[i].frame)
        found[i] = (detections.xy, detections.scores)
    return [found[i] for i in range(len(frames))]


def scored_detections(
    s: EvidenceSet, detections: Sequence[FrameDetections]
) -> list[FrameDetections]:
    """What is scored of each frame's detections: all on ground truth, those inside the
    cameras' views on pseudo-labels (outside them the labels know nothing)."""
    if s.source == "ground_truth":
        return list(detections)
    out = []
    for f, (xy, scores) in zip(s.frames, detections, strict=True):
        keep = in_frame_views(f.frame, f.rig, xy)
        out.append((xy[keep], scores[keep]))
    return out


def metrics_of(s: EvidenceSet, detections: Sequence[FrameDetections]) -> dict[str, float]:
    """AP, peak F1 and EER of scored detections on the set, ``pseudo_`` on pseudo-labels."""
    prefix = PSEUDO_PREFIX if s.source == "pseudo_labels" else ""
    values = ap_report(list(detections), s.truths)
    return {f"{prefix}{k}": float(v) for k, v in values.items() if np.isfinite(v)}


def compare(
    s: EvidenceSet,
    candidate: Sequence[FrameDetections],
    active: Sequence[FrameDetections],
    config: GateConfig,
) -> PairedComparison:
    return compare_paired(
        candidate,
        active,
        s.truths,
        radius=GATE_RADIUS,
        resamples=config.resamples,
        confidence=config.confidence,
        seed=config.seed,
        blocks=time_blocks(s.frames, config.block_s),
    )


def time_blocks(frames: Sequence[ValFrame], block_s: float) -> list[tuple[tuple[str, str], int]]:
    """A label per frame: its stream and which ``block_s`` of the stream's sensor time it
    falls in, counted from the stream's first frame here."""
    starts: dict[tuple[str, str], int] = {}
    for f in frames:
        stamp = f.frame.scan.stamp_ns
        starts[f.stream] = min(stamp, starts.get(f.stream, stamp))
    return [
        (f.stream, int((f.frame.scan.stamp_ns - starts[f.stream]) // int(block_s * 1e9)))
        for f in frames
    ]


@dataclass(frozen=True)
class Verdict:
    passed: bool
    reason: str
    # Refused only for want of evidence: no set was credibly worse, one could not tell.
    unsure: bool = False


def judge(
    comparisons: Mapping[str, tuple[ValSource, PairedComparison]], config: GateConfig
) -> Verdict:
    """Publish only when every set passes; no set, or no figure, is no publish."""
    if not comparisons:
        return Verdict(False, "no evidence set to validate on")
    parts, passed, unsure = [], True, True
    for name, (source, c) in comparisons.items():
        loss = c.loss(config.tolerance, config.margin)
        passed &= loss is None
        unsure &= loss is None or c.unsure(config.tolerance, config.margin)
        proxy = (
            ", agreement with pseudo-labels in the cameras' views"
            if source == "pseudo_labels"
            else ""
        )
        parts.append(f"{name}{proxy}: {c.describe()}: {loss or 'pass'}")
    return Verdict(passed, "; ".join(parts), unsure=not passed and unsure)
