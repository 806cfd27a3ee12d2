"""Tracking metrics: cases worked by hand, and TrackEval's figures on a random case."""

from __future__ import annotations

import numpy as np
import pytest

from common.perception.tracking.evaluation import (
    FrameTracks,
    clear_mot,
    hota,
    scored_frame,
    track_metrics,
)


def frame(
    truth: dict[int, tuple[float, float]], tracks: dict[int, tuple[float, float]]
) -> FrameTracks:
    return FrameTracks(
        truth_ids=np.array(list(truth), dtype=np.int64),
        truth_xy=np.array(list(truth.values()), dtype=float).reshape(-1, 2),
        truth_visible=np.ones(len(truth), dtype=bool),
        track_ids=np.array(list(tracks), dtype=np.int64),
        track_xy=np.array(list(tracks.values()), dtype=float).reshape(-1, 2),
    )


def test_perfect_tracks_score_one() -> None:
    frames = [frame({1: (k, 0.0), 2: (0.0, k)}, {7: (k, 0.0), 9: (0.0, k)}) for k in range(1, 20)]
    metrics = track_metrics(frames)
    assert metrics["mota"] == 1.0 and metrics["idf1"] == 1.0 and metrics["num_switches"] == 0
    assert metrics["motp"] == 0.0  # metres
    assert metrics["HOTA"] == pytest.approx(1.0)


def test_an_identity_swap_is_one_switch_and_costs_association_not_detection() -> None:
    swapped = [
        frame(
            {1: (k, 0.0), 2: (k, 5.0)},
            {7: (k, 0.0), 9: (k, 5.0)} if k < 10 else {9: (k, 0.0), 7: (k, 5.0)},
        )
        for k in range(20)
    ]
    clear = clear_mot(swapped)
    assert clear["num_switches"] == 2  # both people change track
    assert clear["mota"] == pytest.approx(1.0 - 2 / 40)
    assert clear["idf1"] == pytest.approx(0.5)
    scores = hota(swapped)
    assert scores["DetA"] == pytest.approx(1.0) and scores["AssA"] < 0.6


def test_far_tracks_are_false_positives_and_misses() -> None:
    frames = [frame({1: (0.0, 0.0)}, {7: (0.6, 0.0)}) for _ in range(5)]  # 0.6 m > 0.5 m
    clear = clear_mot(frames)
    assert (clear["num_false_positives"], clear["num_misses"]) == (5, 5)


def test_a_track_on_a_person_the_lidar_does_not_see_is_left_out() -> None:
    raw = FrameTracks(
        truth_ids=np.array([1, 2]),
        truth_xy=np.array([[0.0, 0.0], [3.0, 0.0]]),
        truth_visible=np.array([True, False]),
        track_ids=np.array([7, 8, 9]),
        track_xy=np.array([[0.1, 0.0], [3.1, 0.0], [8.0, 0.0]]),
    )
    scored = scored_frame(raw)
    assert scored.truth_ids.tolist() == [1]
    assert scored.track_ids.tolist() == [7, 9]  # 8 coasts on hidden person 2; 9 is false


def random_case(seed: int) -> list[FrameTracks]:
    """60 frames of up to 5 of 8 people and up to 6 of 12 tracks, some near the people."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(60):
        g = np.sort(rng.choice(8, rng.integers(0, 6), replace=False))
        gxy = rng.uniform(0, 6, (len(g), 2))
        h = np.sort(rng.choice(12, rng.integers(0, 7), replace=False)) + 100
        hxy = rng.uniform(0, 6, (len(h), 2))
        k = min(len(g), len(h))
        hxy[:k] = gxy[:k] + rng.normal(0, 0.3, (k, 2))
        frames.append(FrameTracks(g, gxy, np.ones(len(g), bool), h, hxy))
    return frames


def test_hota_and_clear_mot_agree_with_trackeval_on_a_random_case() -> None:
    # Figures of TrackEval 1.3.0's HOTA, CLEAR and Identity metrics on the same case, with the
    # same similarity (max(0, 1 - d / 1 m)), computed once beside this project (its PyPI
    # release needs opencv-python, so it is not a dependency).
    frames = random_case(1)
    scores = hota(frames)
    assert scores["HOTA"] == pytest.approx(0.123655, abs=1e-6)
    assert scores["DetA"] == pytest.approx(0.296967, abs=1e-6)
    assert scores["AssA"] == pytest.approx(0.054449, abs=1e-6)
    assert scores["LocA"] == pytest.approx(0.754793, abs=1e-6)
    clear = clear_mot(frames)
    assert clear["mota"] == pytest.approx(-0.581081081081081)
    assert clear["num_switches"] == 70
    assert clear["idf1"] == pytest.approx(0.12048192771084337)


def test_no_tracks_at_all_score_zero() -> None:
    frames = [frame({1: (0.0, 0.0)}, {}) for _ in range(3)]
    assert hota(frames)["HOTA"] == 0.0 and clear_mot(frames)["mota"] == 0.0
