"""The static false-positive flag: still, in a camera's view, never boxed."""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from common.data.frame import CameraBoxes, Frame, Scan
from common.perception.tracking.motion import IDENTITY
from common.perception.tracking.static import StaticFlagger, StaticParams, camera_evidence
from common.perception.tracking.tracker import Tracker
from common.sim.scenarios import budget_robot

RIG = budget_robot().rig  # one front camera
CAMERA = RIG.cameras[0]
NS = 1_000_000_000
PERIOD_NS = NS // 10
PARAMS = StaticParams(min_still_s=2.0, min_views=10)


def scan(stamp_ns: int) -> Scan:
    return Scan(stamp_ns, "laser", -1.0, 0.01, 0.1, 20.0, np.full(200, 5.0, dtype=np.float32))


def box_around(xy: np.ndarray) -> np.ndarray:
    """(1, 4) the box of a person standing at scan-plane point (2,), feet to head."""
    floor = -RIG.lidar.mounting_height
    corners = np.array([[xy[0], xy[1], floor], [xy[0], xy[1], floor + 1.7]])
    (u, v_feet), (_, v_head) = CAMERA.project(corners)[0]
    return np.array([[u - 30, v_head, u + 30, v_feet]], dtype=np.float32)


def frame(stamp_ns: int, boxes: np.ndarray | None) -> Frame:
    if boxes is None:
        return Frame(scan(stamp_ns))  # no camera frame paired with this scan
    camera_boxes = CameraBoxes(stamp_ns, CAMERA.name, boxes, np.full(len(boxes), 0.9, np.float32))
    return Frame(scan(stamp_ns), boxes=(camera_boxes,))


def run(
    points: list[np.ndarray], boxed: Collection[int], seconds: float, moving: Collection[int] = ()
) -> np.ndarray:
    """Flags after ``seconds`` of tracking ``points`` (each (2,)); those in ``boxed`` get a
    camera box every scan; those in ``moving`` walk sideways at 1 m/s."""
    tracker, flagger = Tracker(), StaticFlagger(PARAMS)
    flags = np.zeros(0, dtype=bool)
    for k in range(round(seconds * NS / PERIOD_NS)):
        xy = np.stack(points) + np.array(
            [[0.0, 0.1 * k if i in moving else 0.0] for i in range(len(points))]
        )
        boxes = [box_around(xy[i]) for i in sorted(boxed)]
        stacked = np.concatenate(boxes) if boxes else np.zeros((0, 4), np.float32)
        tracks = tracker.step(k * PERIOD_NS, xy, np.full(len(xy), 0.9), IDENTITY)
        flags = flagger.step(tracks, frame(k * PERIOD_NS, stacked), RIG)
        assert tracks.ids.tolist() == list(range(1, len(points) + 1))
    return flags


def test_only_a_still_never_boxed_track_in_view_is_flagged_and_only_once_still_long() -> None:
    in_view, boxed_person, behind = (
        np.array([4.0, 0.5]),
        np.array([4.0, -1.0]),
        np.array([-3.0, 0.0]),
    )
    walker = np.array([6.0, -2.0])
    assert camera_evidence(
        np.stack([in_view, behind]), frame(0, np.zeros((0, 4))).boxes, RIG, PARAMS
    )[0].tolist() == [True, False]
    points = [in_view, boxed_person, behind, walker]
    early = run(points, boxed={1}, seconds=1.0, moving={3})
    assert not early.any()  # not still for long enough yet
    late = run(points, boxed={1}, seconds=4.0, moving={3})
    assert late.tolist() == [True, False, False, False]


def test_a_track_boxed_once_is_a_person_for_good() -> None:
    tracker, flagger = Tracker(), StaticFlagger(PARAMS)
    xy = np.array([[4.0, 0.5]])
    for k in range(50):
        boxes = box_around(xy[0]) if k == 3 else np.zeros((0, 4), np.float32)
        tracks = tracker.step(k * PERIOD_NS, xy, np.array([0.9]), IDENTITY)
        flags = flagger.step(tracks, frame(k * PERIOD_NS, boxes), RIG)
    assert not flags.any()


def test_a_box_of_a_person_in_front_does_not_confirm_a_leg_behind_them() -> None:
    person, leg = np.array([2.0, 0.0]), np.array([8.0, 0.0])  # same bearing, 6 m apart
    box = box_around(person)  # person-sized at 2 m: far too tall for someone at 8 m
    in_view, boxed = camera_evidence(np.stack([person, leg]), frame(0, box).boxes, RIG, PARAMS)
    assert in_view.tolist() == [True, True] and boxed.tolist() == [True, False]


def test_scans_without_camera_boxes_are_no_evidence() -> None:
    tracker, flagger = Tracker(), StaticFlagger(PARAMS)
    xy = np.array([[4.0, 0.5]])
    for k in range(50):
        tracks = tracker.step(k * PERIOD_NS, xy, np.array([0.9]), IDENTITY)
        flags = flagger.step(tracks, frame(k * PERIOD_NS, None), RIG)
    assert not flags.any()  # in view geometrically, but no camera frame came with the scans
