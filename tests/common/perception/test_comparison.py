"""The paired bootstrap comparison of two detectors on the same frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.data.frame import VISIBLE_MIN_POINTS, GroundTruth
from common.perception.comparison import FrameDetections, compare_paired


def people(frames: int, per_frame: int, seed: int = 0) -> list[GroundTruth]:
    rng = np.random.default_rng(seed)
    return [
        GroundTruth(
            stamp_ns=i,
            ids=np.arange(per_frame, dtype=np.int64),
            xy=rng.uniform(-8.0, 8.0, size=(per_frame, 2)).astype(np.float32),
            num_points=np.full(per_frame, VISIBLE_MIN_POINTS, dtype=np.int32),
        )
        for i in range(frames)
    ]


def finding(truths: list[GroundTruth], share: float, seed: int = 1) -> list[FrameDetections]:
    """Each frame's first ``share`` of its people, found where they are, and as many false
    alarms far away scored below them."""
    rng = np.random.default_rng(seed)
    out = []
    for t in truths:
        found = t.xy[: round(share * len(t.xy))].astype(np.float64)
        alarms = rng.uniform(20.0, 30.0, size=(len(t.xy) - len(found), 2))
        xy = np.concatenate([found, alarms])
        scores = np.concatenate([np.full(len(found), 0.9), np.full(len(alarms), 0.5)])
        out.append((xy, scores))
    return out


def test_the_same_detections_differ_by_exactly_nothing() -> None:
    truths = people(30, 4)
    dets = finding(truths, 0.5)
    c = compare_paired(dets, dets, truths, resamples=50)
    assert (c.difference, c.low, c.high) == (0.0, 0.0, 0.0)
    assert (c.frames, c.people) == (30, 120)


def test_a_clearly_better_candidate_has_an_interval_above_zero_and_the_reverse_below() -> None:
    truths = people(40, 5)
    good, poor = finding(truths, 1.0), finding(truths, 0.4)
    better = compare_paired(good, poor, truths, resamples=100)
    assert better.difference > 0.3 and better.low > 0.0
    worse = compare_paired(poor, good, truths, resamples=100)
    assert worse.difference < -0.3 and worse.high < 0.0
    assert worse.low <= worse.difference <= worse.high


def test_the_interval_narrows_with_more_frames() -> None:
    def width(frames: int) -> float:
        truths = people(frames, 3, seed=frames)
        # Frames differ in how well each detector does: the noise the interval measures.
        rng = np.random.default_rng(frames)
        a = [finding([t], float(rng.choice([0.34, 1.0])))[0] for t in truths]
        b = [finding([t], float(rng.choice([0.34, 1.0])))[0] for t in truths]
        c = compare_paired(a, b, truths, resamples=200)
        return c.high - c.low

    assert width(160) < 0.7 * width(20)


def test_the_bootstrap_is_seeded() -> None:
    truths = people(20, 3)
    a, b = finding(truths, 1.0), finding(truths, 0.67)
    first = compare_paired(a, b, truths, resamples=50, seed=3)
    assert compare_paired(a, b, truths, resamples=50, seed=3) == first


def test_no_people_give_no_figures_not_zeros() -> None:
    empty = [
        GroundTruth(0, np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, np.int32))
    ] * 5
    dets = [(np.ones((2, 2)), np.array([0.9, 0.1]))] * 5
    c = compare_paired(dets, dets, empty, resamples=20)
    assert c.people == 0
    assert all(math.isnan(v) for v in (c.candidate, c.reference, c.low, c.high))


def test_misaligned_inputs_are_refused() -> None:
    truths = people(3, 2)
    with pytest.raises(ValueError, match="frames"):
        compare_paired(finding(truths, 1.0), finding(truths[:2], 1.0), truths)
    with pytest.raises(ValueError, match="confidence"):
        compare_paired(finding(truths, 1.0), finding(truths, 1.0), truths, confidence=1.0)


def test_blocks_of_alike_frames_are_one_unit_of_evidence() -> None:
    # Four places of ten alike frames each; the candidate wins two and loses two. Frame by
    # frame, forty frames look like much evidence; place by place they are four.
    truths = [t for place in range(4) for t in people(1, 4, seed=place) * 10]
    shares = [(1.0, 0.5), (0.5, 1.0), (1.0, 0.25), (0.25, 1.0)]
    cand = [finding([t], shares[i // 10][0])[0] for i, t in enumerate(truths)]
    ref = [finding([t], shares[i // 10][1])[0] for i, t in enumerate(truths)]
    frames = compare_paired(cand, ref, truths, resamples=300)
    places = compare_paired(cand, ref, truths, resamples=300, blocks=[i // 10 for i in range(40)])
    assert (frames.blocks, places.blocks) == (40, 4)
    assert places.difference == frames.difference
    assert places.high - places.low > 1.5 * (frames.high - frames.low)
    with pytest.raises(ValueError, match="block labels"):
        compare_paired(cand, ref, truths, blocks=[0, 1])
