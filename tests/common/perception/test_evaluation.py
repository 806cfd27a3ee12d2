"""Detection evaluation (SPEC 7): hand-made curves, the release's conventions, speed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from common.data.frame import Frame, GroundTruth
from common.perception.evaluation import (
    EvalResult,
    ap_of_gains,
    ap_report,
    count_scan_points,
    evaluate,
    evaluate_by_distance,
    filter_visible,
    format_report,
    matching_gains,
    stack_truth,
)
from common.perception.evaluation_plot import plot_pr
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames


def run(
    dets: list[tuple[float, float, float, int]],
    gts: list[tuple[float, float, int]],
    radius: float = 0.5,
) -> EvalResult:
    """Evaluate detections (x, y, score, frame) against truth (x, y, frame)."""
    d = np.array(dets, dtype=float).reshape(-1, 4)
    g = np.array(gts, dtype=float).reshape(-1, 3)
    return evaluate(d[:, :2], d[:, 2], d[:, 3].astype(int), g[:, :2], g[:, 2].astype(int), radius)


def naive_curve(
    dets_xy: np.ndarray,
    dets_cls: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """SPEC 7 word for word: re-solve the frame's 0/1 assignment after every acceptance."""
    tps: dict[int, int] = {}
    accepted: dict[int, list[int]] = {}
    precisions, recalls = [], []
    for n, i in enumerate(np.argsort(dets_cls, kind="stable")[::-1], start=1):
        frame = int(dets_frame[i])
        accepted.setdefault(frame, []).append(int(i))
        gts = gts_xy[gts_frame == frame]
        dets = dets_xy[accepted[frame]]
        dist = np.sqrt(((gts[:, None, :] - dets[None, :, :]) ** 2).sum(-1))  # (G_f, D_f)
        cost = (dist > np.float32(radius)).astype(float)
        rows, cols = linear_sum_assignment(cost)
        tps[frame] = int((cost[rows, cols] == 0).sum())
        tp = sum(tps.values())
        precisions.append(tp / n)
        recalls.append(tp / len(gts_xy))
    return np.array(precisions), np.array(recalls)


def test_perfect_detections_miss_only_the_first_trapezoid() -> None:
    gts = [(1.0, 0.0, 0), (0.0, 2.0, 0), (3.0, 3.0, 1), (-1.0, -1.0, 2)]
    dets = [(x + 0.05, y, 0.9 - 0.1 * k, f) for k, (x, y, f) in enumerate(gts)]
    result = run(dets, gts)
    np.testing.assert_array_equal(result.precisions, 1.0)
    np.testing.assert_array_equal(result.recalls, [0.25, 0.5, 0.75, 1.0])
    # The release integrates from the first point, not from recall 0: AP = 1 - 1/G.
    assert result.ap == pytest.approx(0.75)
    assert result.peak_f1 == pytest.approx(1.0)
    assert result.eer == pytest.approx(1.0)


def test_all_false_positives_score_zero() -> None:
    result = run([(5.0, 5.0, 0.9, 0), (6.0, 5.0, 0.8, 0)], [(0.0, 0.0, 0)])
    np.testing.assert_array_equal(result.precisions, 0.0)
    np.testing.assert_array_equal(result.recalls, 0.0)
    assert (result.ap, result.peak_f1, result.eer) == (0.0, 0.0, 0.0)


def test_second_detection_of_one_person_is_a_false_positive() -> None:
    result = run([(0.1, 0.0, 0.9, 0), (-0.1, 0.0, 0.8, 0)], [(0.0, 0.0, 0)])
    np.testing.assert_array_equal(result.precisions, [1.0, 0.5])
    np.testing.assert_array_equal(result.recalls, [1.0, 1.0])
    np.testing.assert_array_equal(result.thresholds, [0.9, 0.8])


def test_detections_in_frames_without_truth_are_false_positives() -> None:
    # The detection at the person's position, but in another frame, must not match.
    result = run([(0.0, 0.0, 0.9, 7), (0.0, 0.1, 0.5, 3)], [(0.0, 0.0, 3)])
    np.testing.assert_array_equal(result.precisions, [0.0, 0.5])
    np.testing.assert_array_equal(result.recalls, [0.0, 1.0])
    assert result.ap == pytest.approx(0.25)  # trapezoid from (0, 0) to (1, 0.5)


def test_truth_without_detections_caps_recall() -> None:
    gts = [(0.0, 0.0, 0), (1.0, 1.0, 1), (2.0, 2.0, 2), (3.0, 3.0, 2)]
    result = run([(0.0, 0.0, 0.9, 0), (2.0, 2.0, 0.7, 2)], gts)
    np.testing.assert_array_equal(result.recalls, [0.25, 0.5])
    assert result.ap == pytest.approx(0.25)
    assert result.peak_f1 == pytest.approx(2 * 0.5 / 1.5)


def test_empty_inputs() -> None:
    nothing = run([], [(0.0, 0.0, 0)])
    assert len(nothing.precisions) == len(nothing.recalls) == len(nothing.thresholds) == 0
    assert (nothing.ap, nothing.peak_f1, nothing.eer) == (0.0, 0.0, 0.0)
    no_truth = run([(0.0, 0.0, 0.9, 0)], [])
    np.testing.assert_array_equal(no_truth.precisions, [0.0])
    assert np.isnan(no_truth.recalls).all() and np.isnan(no_truth.ap)


def test_radius_is_inclusive_and_float32() -> None:
    on_edge = run([(0.5, 0.0, 0.9, 0)], [(0.0, 0.0, 0)], radius=0.5)
    beyond = run([(0.5 + 1e-9, 0.0, 0.9, 0)], [(0.0, 0.0, 0)], radius=0.5)
    assert on_edge.recalls[0] == 1.0 and beyond.recalls[0] == 0.0
    # float32(0.3) is 0.30000001192...: the release's radius array rounds it up.
    inside_float32 = run([(0.300000005, 0.0, 0.9, 0)], [(0.0, 0.0, 0)], radius=0.3)
    assert inside_float32.recalls[0] == 1.0


def test_ties_accept_the_later_detection_first_as_the_release() -> None:
    hit, miss = (0.0, 0.0, 0.8, 0), (4.0, 0.0, 0.8, 0)
    gts = [(0.0, 0.0, 0)]
    np.testing.assert_array_equal(run([hit, miss], gts).precisions, [0.0, 0.5])
    np.testing.assert_array_equal(run([miss, hit], gts).precisions, [1.0, 0.5])


def test_later_detection_can_take_over_a_person_through_an_augmenting_path() -> None:
    # The first detection reaches both people; the second only the first person.
    gts = [(0.0, 0.0, 0), (0.6, 0.0, 0)]
    result = run([(0.3, 0.0, 0.9, 0), (-0.2, 0.0, 0.8, 0)], gts)
    np.testing.assert_array_equal(result.recalls, [0.5, 1.0])


@pytest.mark.parametrize("seed", range(6))
def test_incremental_matching_equals_resolving_the_assignment(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_frames, n_gts, n_dets = 12, 40, 150
    gts_frame = rng.integers(0, n_frames, n_gts)
    gts_xy = rng.uniform(0, 2.0, (n_gts, 2))  # crowded: many detections reach several people
    dets_frame = rng.integers(0, n_frames + 3, n_dets)  # some frames have no truth
    dets_xy = rng.uniform(0, 2.0, (n_dets, 2))
    dets_cls = np.round(rng.uniform(0, 1, n_dets), 1)  # many ties
    for radius in (0.3, 0.5):
        result = evaluate(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius)
        precisions, recalls = naive_curve(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius)
        np.testing.assert_array_equal(result.precisions, precisions)
        np.testing.assert_array_equal(result.recalls, recalls)
        assert result.ap == pytest.approx(np.trapezoid(precisions, recalls))


def test_eer_is_the_mean_where_precision_and_recall_are_closest() -> None:
    gts = [(float(k), 0.0, 0) for k in range(4)]
    dets = [(0.0, 0.0, 0.9, 0), (9.0, 9.0, 0.8, 0), (1.0, 0.0, 0.7, 0), (2.0, 0.0, 0.6, 0)]
    result = run(dets, gts)
    # Points: (P, R) = (1, .25), (.5, .25), (.667, .5), (.75, .75): the last has P = R.
    assert result.eer == pytest.approx(0.75)


def test_bands_take_detections_and_truth_by_their_own_range() -> None:
    gts = [(3.0, 0.0, 0), (12.0, 0.0, 0), (4.9, 0.0, 1)]
    dets = [(3.1, 0.0, 0.9, 0), (12.0, 0.2, 0.8, 0), (5.1, 0.0, 0.7, 1)]
    d = np.array(dets)
    g = np.array(gts)
    bands = evaluate_by_distance(
        d[:, :2], d[:, 2], d[:, 3].astype(int), g[:, :2], g[:, 2].astype(int), 0.5
    )
    assert list(bands) == ["0-5 m", "5-10 m", "10-15 m", "15-inf m"]
    # The person at 4.9 m and its detection at 5.1 m fall into different bands.
    np.testing.assert_array_equal(bands["0-5 m"].recalls, [0.5])
    np.testing.assert_array_equal(bands["5-10 m"].precisions, [0.0])
    assert np.isnan(bands["5-10 m"].ap)  # no truth in that band
    np.testing.assert_array_equal(bands["10-15 m"].precisions, [1.0])
    assert len(bands["15-inf m"].precisions) == 0


def test_filter_visible_drops_people_with_few_points() -> None:
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    frame = np.array([0, 0, 1])
    kept_xy, kept_frame = filter_visible(xy, frame, np.array([5, 4, 9]))
    np.testing.assert_array_equal(kept_xy, xy[[0, 2]])
    np.testing.assert_array_equal(kept_frame, [0, 1])


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return simulate_frames(jrdb_like(), seed=3, seconds=1.0)


def truths(frames: list[Frame]) -> list[GroundTruth]:
    return [f.truth for f in frames if f.truth is not None]


def test_count_scan_points_agrees_with_the_simulator(frames: list[Frame]) -> None:
    xy, frame, num_points = stack_truth(truths(frames))
    counted = count_scan_points(xy, frame, [f.scan for f in frames])
    assert len(xy) > 50 and 0 < (num_points >= 5).sum() < len(xy)
    # The simulator counts from float64 centres, the truth stores float32: allow rare edges.
    assert (counted != num_points).mean() < 0.01
    assert np.abs(counted.astype(int) - num_points).max() <= 1


def test_ap_report_on_simulated_truth(frames: list[Frame]) -> None:
    rng = np.random.default_rng(0)
    detections = []
    for truth in truths(frames):
        found = truth.xy + rng.normal(0, 0.15, truth.xy.shape)  # every person, seen or not
        clutter = rng.uniform(-10, 10, (3, 2))
        scores = np.concatenate([rng.uniform(0.5, 1.0, len(found)), rng.uniform(0, 0.7, 3)])
        detections.append((np.concatenate([found, clutter]), scores))
    report = ap_report(detections, truths(frames))
    assert list(report) == ["AP0.3", "peak_F1_0.3", "EER_0.3", "AP0.5", "peak_F1_0.5", "EER_0.5"]
    assert 0.0 < report["AP0.3"] < report["AP0.5"] < 1.0
    # Detections of people the scan does not show count as false positives: precision suffers.
    assert report["peak_F1_0.5"] < 0.5
    assert format_report(report).startswith("AP0.3 ")
    with pytest.raises(ValueError, match="frames"):
        ap_report(detections[:-1], truths(frames))


def test_rejects_misshapen_inputs() -> None:
    with pytest.raises(ValueError, match="detections"):
        evaluate(
            np.zeros((3, 2)), np.zeros(2), np.zeros(2, int), np.zeros((0, 2)), np.zeros(0), 0.5
        )
    with pytest.raises(ValueError, match="NaN"):
        evaluate(
            np.zeros((1, 2)),
            np.array([np.nan]),
            np.zeros(1, int),
            np.zeros((0, 2)),
            np.zeros(0, int),
            0.5,
        )


def test_plot_pr_writes_a_png(tmp_path: Path) -> None:
    result = run([(0.0, 0.0, 0.9, 0), (5.0, 0.0, 0.8, 0)], [(0.0, 0.0, 0)])
    path = tmp_path / "plots" / "pr.png"
    plot_pr({"drow3 0.5 m": result, "no truth": run([(0.0, 0.0, 0.9, 0)], [])}, path, title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ten_thousand_frames_evaluate_in_seconds() -> None:
    rng = np.random.default_rng(1)
    n_frames, per_frame_gts, per_frame_dets = 10_000, 5, 20
    gts_xy = rng.uniform(-10, 10, (n_frames * per_frame_gts, 2))
    gts_frame = np.repeat(np.arange(n_frames), per_frame_gts)
    near = np.repeat(gts_xy, 2, axis=0) + rng.normal(0, 0.25, (2 * len(gts_xy), 2))
    clutter = rng.uniform(-10, 10, (n_frames * (per_frame_dets - 10), 2))
    dets_xy = np.concatenate([near, clutter])
    dets_frame = np.concatenate(
        [np.repeat(gts_frame, 2), np.repeat(np.arange(n_frames), per_frame_dets - 10)]
    )
    dets_cls = rng.uniform(0, 1, len(dets_xy)).astype(np.float32)
    start = time.perf_counter()
    result = evaluate(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, 0.5)
    elapsed = time.perf_counter() - start
    print(f"{len(dets_xy)} detections, {n_frames} frames: {elapsed:.2f} s")
    assert len(result.precisions) == 200_000
    assert elapsed < 30.0


def test_known_gains_give_what_matching_again_gives_on_any_draw_of_frames() -> None:
    # A bootstrap draws frames with repeats; gains computed once must score the draw exactly
    # as evaluate() does, ties (the scores are rounded) included.
    rng = np.random.default_rng(4)
    frames, radius = 12, 0.5
    gts_frame = rng.integers(0, frames, 40)
    gts_xy = rng.uniform(-5.0, 5.0, (40, 2))
    near = gts_xy[rng.integers(0, 40, 90)] + rng.normal(0.0, 0.3, (90, 2))
    dets_xy = np.concatenate([near, rng.uniform(-5.0, 5.0, (60, 2))])
    dets_frame = np.concatenate([gts_frame[rng.integers(0, 40, 90)], rng.integers(0, frames, 60)])
    dets_cls = np.round(rng.uniform(0.0, 1.0, 150), 1)
    gains = matching_gains(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius)
    assert (
        ap_of_gains(dets_cls, gains, 40)
        == evaluate(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius).ap
    )
    draw = rng.integers(0, frames, frames)  # (K,) with repeats
    rows = [np.flatnonzero(dets_frame == f) for f in draw]
    truth_rows = [np.flatnonzero(gts_frame == f) for f in draw]
    d = np.concatenate(rows)
    t = np.concatenate(truth_rows)
    redrawn = evaluate(
        dets_xy[d],
        dets_cls[d],
        np.repeat(np.arange(len(draw)), [len(r) for r in rows]),
        gts_xy[t],
        np.repeat(np.arange(len(draw)), [len(r) for r in truth_rows]),
        radius,
    )
    assert ap_of_gains(dets_cls[d], gains[d], len(t)) == redrawn.ap
    assert 0.0 < redrawn.ap < 1.0
