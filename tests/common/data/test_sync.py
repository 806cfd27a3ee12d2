"""Pairing by time: causal pairing never looks ahead, tolerance is a hard limit."""

from __future__ import annotations

import numpy as np
import pytest

from common.data.frame import BoxTruth, CameraBoxes, GroundTruth, Odometry, Scan
from common.data.sync import FrameAssembler, pair_by_time

MS = 1_000_000


def brute_force(scans: np.ndarray, boxes: np.ndarray, tol: int, causal: bool) -> np.ndarray:
    out = np.full(len(scans), -1, dtype=np.int64)
    for i, t in enumerate(scans):
        best, best_gap = -1, None
        for j, b in enumerate(boxes):
            gap = t - b if causal else abs(t - b)
            if gap < 0 or gap > tol:
                continue
            # nearest wins; equal gaps: the earlier stamp, and among equal stamps the last
            if best_gap is None or gap < best_gap or (gap == best_gap and b <= boxes[best]):
                best, best_gap = j, gap
        out[i] = best
    return out


def test_causal_never_takes_a_future_box() -> None:
    boxes = np.array([100, 200, 300], dtype=np.int64) * MS
    scans = np.array([199, 200, 201, 299], dtype=np.int64) * MS
    idx = pair_by_time(scans, boxes, 100 * MS, causal=True)
    np.testing.assert_array_equal(idx, [0, 1, 1, 1])  # 201 and 299 stay with 200, not 300
    assert np.all(boxes[idx] <= scans)


def test_non_causal_takes_the_nearest_either_side() -> None:
    boxes = np.array([100, 200, 300], dtype=np.int64) * MS
    scans = np.array([199, 151, 150, 260], dtype=np.int64) * MS
    # 150 is equidistant from 100 and 200: the earlier box wins
    np.testing.assert_array_equal(pair_by_time(scans, boxes, 60 * MS, causal=False), [1, 1, 0, 2])


def test_tolerance_is_inclusive_and_hard() -> None:
    boxes = np.array([100 * MS], dtype=np.int64)
    scans = np.array(
        [100 * MS + 20 * MS, 100 * MS + 20 * MS + 1, 100 * MS - 20 * MS], dtype=np.int64
    )
    np.testing.assert_array_equal(pair_by_time(scans, boxes, 20 * MS, causal=True), [0, -1, -1])
    np.testing.assert_array_equal(pair_by_time(scans, boxes, 20 * MS, causal=False), [0, -1, 0])


def test_no_boxes_gives_minus_one() -> None:
    scans = np.array([1, 2, 3], dtype=np.int64)
    empty = np.zeros(0, dtype=np.int64)
    np.testing.assert_array_equal(pair_by_time(scans, empty, 10), [-1, -1, -1])
    assert pair_by_time(np.zeros(0, dtype=np.int64), np.array([1]), 10).shape == (0,)


def test_equal_box_stamps_take_the_last() -> None:
    boxes = np.array([10, 20, 20, 30], dtype=np.int64)
    np.testing.assert_array_equal(pair_by_time(np.array([25]), boxes, 10), [2])


def test_rejects_unsorted_boxes_and_negative_tolerance() -> None:
    with pytest.raises(ValueError, match="sorted"):
        pair_by_time(np.array([5]), np.array([3, 1]), 10)
    with pytest.raises(ValueError, match="tolerance"):
        pair_by_time(np.array([5]), np.array([1, 3]), -1)


@pytest.mark.parametrize("causal", [True, False])
def test_matches_brute_force(causal: bool) -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        boxes = np.sort(rng.integers(0, 1000, rng.integers(0, 12)))
        scans = rng.integers(-50, 1050, 20)
        tol = int(rng.integers(0, 80))
        np.testing.assert_array_equal(
            pair_by_time(scans, boxes, tol, causal), brute_force(scans, boxes, tol, causal)
        )


def make_scan(stamp_ns: int) -> Scan:
    return Scan(stamp_ns, "laser", 0.0, 0.1, 0.05, 30.0, np.ones(4, dtype=np.float32))


def make_boxes(stamp_ns: int, camera: str = "cam") -> CameraBoxes:
    return CameraBoxes(
        stamp_ns, camera, np.array([[1, 2, 3, 4]], dtype=np.float32), np.ones(1, np.float32)
    )


def test_assembler_pairs_causally_and_attaches_odometry_truth_and_box_truth() -> None:
    asm = FrameAssembler(["cam"], tolerance_ns=30 * MS, causal=True)
    box_truth = BoxTruth(
        np.array([7]), np.array([7]), np.zeros((1, 4), np.float32), np.ones(1, np.float32)
    )
    truth = GroundTruth(100 * MS, np.array([7]), np.zeros((1, 2), np.float32), np.array([9]))
    frames = list(asm.advance(80 * MS))
    asm.add_boxes(make_boxes(80 * MS))
    asm.add_box_truth("cam", 80 * MS, box_truth)
    frames += asm.advance(90 * MS)
    asm.add_odometry(Odometry(90 * MS, 1.0, 0.0, 0.0, 0.0, 0.0))
    frames += asm.advance(100 * MS)
    asm.add_scan(make_scan(100 * MS))
    asm.add_truth(truth)
    asm.add_odometry(Odometry(100 * MS, 2.0, 0.0, 0.0, 0.0, 0.0))
    assert frames == []
    frames += asm.advance(100 * MS)
    assert frames == [], "a message at the scan's stamp may still pair with it"
    (frame,) = asm.advance(105 * MS)
    asm.add_boxes(make_boxes(105 * MS))
    asm.add_odometry(Odometry(105 * MS, 3.0, 0.0, 0.0, 0.0, 0.0))
    assert [b.stamp_ns for b in frame.boxes] == [80 * MS]
    assert frame.boxes[0].truth is box_truth
    assert frame.odometry is not None and frame.odometry.x == 2.0
    assert frame.truth is truth
    assert list(asm.drain()) == []


def test_assembler_non_causal_waits_for_the_tolerance_and_drains() -> None:
    asm = FrameAssembler(["cam"], tolerance_ns=30 * MS, causal=False)
    asm.add_scan(make_scan(100 * MS))
    assert list(asm.advance(110 * MS)) == []
    asm.add_boxes(make_boxes(110 * MS))
    assert list(asm.advance(130 * MS)) == []  # 130 = stamp + tolerance: a box could still come
    asm.add_scan(make_scan(131 * MS))
    (first,) = asm.advance(131 * MS)
    assert [b.stamp_ns for b in first.boxes] == [110 * MS]
    (last,) = asm.drain()
    assert last.scan.stamp_ns == 131 * MS and [b.stamp_ns for b in last.boxes] == [110 * MS]


def test_assembler_keeps_the_latest_old_odometry_and_forgets_old_boxes() -> None:
    asm = FrameAssembler(["cam"], tolerance_ns=10 * MS, causal=True)
    asm.add_odometry(Odometry(0, 1.0, 0.0, 0.0, 0.0, 0.0))
    asm.add_boxes(make_boxes(0))
    for stamp in range(100 * MS, 10_000 * MS, 100 * MS):
        list(asm.advance(stamp))
        asm.add_scan(make_scan(stamp))
    frames = list(asm.drain())
    assert frames[-1].odometry is not None and frames[-1].odometry.stamp_ns == 0
    assert frames[-1].boxes == ()
