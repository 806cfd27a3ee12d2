"""The tracker on simulated crowds with known ids, robot motion, dropped scans, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from common.perception.tracking.evaluation import FrameTracks, distances, track_metrics
from common.perception.tracking.motion import IDENTITY, Pose2D, to_scan
from common.perception.tracking.tracker import (
    CONFIRMED,
    LOST,
    TENTATIVE,
    Tracker,
    TrackerParams,
    TrackingError,
)
from tests.common.perception.tracking.crowds import NS, crowd_scans

PERIOD_NS = NS // 15


def close_passes(scans_xy: list[tuple[np.ndarray, np.ndarray]], within: float) -> int:
    """Pairs of people (by id) who came within ``within`` m of each other at some scan."""
    pairs: set[tuple[int, int]] = set()
    for ids, xy in scans_xy:
        near = np.argwhere(np.triu(distances(xy, xy) < within, k=1))  # (K, 2)
        pairs.update((int(ids[i]), int(ids[j])) for i, j in near)
    return len(pairs)


def test_a_crowd_keeps_its_ids_through_close_passes_misses_and_clutter() -> None:
    scans = list(crowd_scans(seed=3, seconds=12.0, people=25))
    tracker = Tracker()
    frames = []
    for scan in scans:
        tracks = tracker.step(scan.stamp_ns, scan.detections, scan.scores, IDENTITY)
        shown = tracks.reported
        frames.append(
            FrameTracks(
                scan.ids,
                scan.xy,
                np.ones(len(scan.ids), bool),
                tracks.ids[shown],
                tracks.x[shown, :2],
            )
        )
    metrics = track_metrics(frames)
    passes = close_passes([(s.ids, s.xy) for s in scans], within=0.7)
    assert passes >= 10  # the crowd does cross paths: the test exercises association
    assert metrics["num_switches"] <= 0.1 * passes
    assert metrics["idf1"] > 0.9 and metrics["mota"] > 0.9 and metrics["HOTA"] > 0.85
    # Clutter (2 random points a scan) rarely lives through M of N: few false tracks.
    assert metrics["num_false_positives"] < 0.02 * metrics["num_objects"]


def test_a_track_is_born_after_m_of_n_hits_and_dies_after_the_miss_time() -> None:
    params = TrackerParams(confirm_hits=3, confirm_window=5, max_miss_s=0.5)
    tracker = Tracker(params)
    person = np.array([[2.0, 1.0]])
    states = []
    for k in range(4):
        tracks = tracker.step(k * PERIOD_NS, person, np.array([0.9]), IDENTITY)
        states.append(int(tracks.states[0]))
    assert states == [TENTATIVE, TENTATIVE, CONFIRMED, CONFIRMED]
    (track_id,) = tracks.ids
    k = 4
    while (k - 3) * PERIOD_NS <= 0.5 * NS:  # missed, but within the miss time: lost
        tracks = tracker.step(k * PERIOD_NS, np.zeros((0, 2)), np.zeros(0), IDENTITY)
        assert tracks.ids.tolist() == [track_id] and tracks.states.tolist() == [LOST]
        k += 1
    assert len(tracker.step(k * PERIOD_NS, np.zeros((0, 2)), np.zeros(0), IDENTITY)) == 0
    # One detection in five scans never makes a track: a blip is deleted while tentative.
    blips = Tracker(params)
    for k in range(10):
        xy = person if k % 5 == 0 else np.zeros((0, 2))
        tracks = blips.step(k * PERIOD_NS, xy, np.ones(len(xy)), IDENTITY)
        assert not tracks.reported.any()


def test_low_scores_are_not_tracked() -> None:
    tracker = Tracker(TrackerParams(min_score=0.5))
    for k in range(5):
        tracks = tracker.step(k * PERIOD_NS, np.array([[1.0, 0.0]]), np.array([0.3]), IDENTITY)
    assert len(tracks) == 0 and tracks.detection_track.tolist() == [-1]


def test_a_still_person_stays_still_in_the_odometry_frame_while_the_robot_turns() -> None:
    person_odom = np.array([[3.0, 1.0]])
    compensated, uncompensated = Tracker(), Tracker()
    for k in range(45):  # 3 s, a quarter turn while driving forward
        pose = Pose2D(0.3 * k / 15, 0.0, (np.pi / 2) * k / 45)
        seen = to_scan(person_odom, pose)  # what the LiDAR reports
        a = compensated.step(k * PERIOD_NS, seen, np.array([0.9]), pose)
        b = uncompensated.step(k * PERIOD_NS, seen, np.array([0.9]), IDENTITY)
    assert len(a) == 1 and a.states[0] == CONFIRMED
    np.testing.assert_allclose(a.x[0, :2], person_odom[0], atol=0.05)
    assert np.hypot(*a.x[0, 2:]) < 0.05  # m/s: standing
    # Without the odometry the person seems to sweep around the robot.
    assert np.hypot(*b.x[0, 2:]) > 0.5
    # In the scan frame the track is where the LiDAR sees the person, velocity still ~0.
    xy_scan, velocity_scan, _ = a.in_scan_frame()
    np.testing.assert_allclose(xy_scan[0], to_scan(person_odom, a.pose)[0], atol=0.05)
    assert np.hypot(*velocity_scan[0]) < 0.05


def test_dropped_scans_only_lengthen_the_prediction() -> None:
    tracker = Tracker()
    velocity = np.array([1.2, -0.4])
    for k in range(0, 90):
        if k % 3:  # two scans in three never reach the tracker
            continue
        xy = np.array([[1.0, 2.0]]) + velocity * k / 15
        tracks = tracker.step(k * PERIOD_NS, xy, np.array([0.9]), IDENTITY)
    assert len(tracks) == 1 and tracks.ids[0] == 1 and tracks.states[0] == CONFIRMED
    np.testing.assert_allclose(tracks.x[0, 2:], velocity, atol=0.05)


def test_nan_input_and_time_going_backwards_are_refused_and_change_nothing() -> None:
    tracker = Tracker()
    for k in range(3):
        before = tracker.step(k * PERIOD_NS, np.array([[1.0, 1.0]]), np.array([0.9]), IDENTITY)
    bad_inputs = [
        (3 * PERIOD_NS, np.array([[np.nan, 1.0]]), np.array([0.9]), IDENTITY),
        (3 * PERIOD_NS, np.array([[1.0, 1.0]]), np.array([np.inf]), IDENTITY),
        (3 * PERIOD_NS, np.array([[1.0, 1.0]]), np.array([0.9]), Pose2D(0.0, np.nan, 0.0)),
        (3 * PERIOD_NS, np.array([[1.0, 1.0, 1.0]]), np.array([0.9]), IDENTITY),
        (2 * PERIOD_NS, np.array([[1.0, 1.0]]), np.array([0.9]), IDENTITY),
    ]
    for stamp, xy, scores, pose in bad_inputs:
        with pytest.raises(TrackingError):
            tracker.step(stamp, xy, scores, pose)
    after = tracker.step(3 * PERIOD_NS, np.array([[1.0, 1.0]]), np.array([0.9]), IDENTITY)
    assert after.ids.tolist() == before.ids.tolist() and after.states[0] == CONFIRMED
    assert tracker.last_stamp_ns == 3 * PERIOD_NS
    tracker.reset()
    assert len(tracker) == 0 and tracker.last_stamp_ns is None
    reborn = tracker.step(0, np.array([[1.0, 1.0]]), np.array([0.9]), IDENTITY)
    assert reborn.ids[0] > after.ids[0]  # ids are never reused


def test_births_beyond_the_track_limit_are_not_made_best_scored_first() -> None:
    tracker = Tracker(TrackerParams(max_tracks=3))
    xy = np.stack([np.arange(6.0), np.zeros(6)], axis=1)  # (6, 2), 1 m apart
    tracks = tracker.step(0, xy, np.linspace(0.9, 0.6, 6), IDENTITY)
    assert len(tracks) == 3
    assert (tracks.detection_track >= 0).tolist() == [True, True, True, False, False, False]
