import numpy as np
import pytest

from common.data.frame import Frame
from common.data.sensors import project_scan
from common.perception.cutout import PADDING, sanitize_ranges
from common.perception.pseudo_labels import (
    CameraView,
    ConvergenceError,
    PseudoLabelParams,
    deduplicate,
    generate_pseudo_labels,
    generate_pseudo_labels_multi,
    in_frame_views,
    in_widened_boxes,
    mean_shift,
    overlap_ratios,
    points_in_boxes,
    pseudo_labels_for_frame,
    pseudo_truth,
    seed_point,
    select_boxes,
    split_close_far,
)
from common.sim.scenarios import budget_robot, jrdb_like
from common.sim.simulation import simulate_frames

# A toy camera for hand-made scenes: u falls with the bearing, every scan point lands on
# row SCAN_V, inside the bottom half of boxes spanning rows BOX_TOP..BOX_BOTTOM.
U_CENTRE, PX_PER_RAD = 1000.0, 300.0
SCAN_V, BOX_TOP, BOX_BOTTOM = 300.0, 100.0, 400.0


def polar(points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.hypot(*points_xy.T), np.arctan2(points_xy[:, 1], points_xy[:, 0])


def pixels(phi: np.ndarray, u_centre: float = U_CENTRE) -> np.ndarray:
    return np.stack([u_centre - PX_PER_RAD * phi, np.full_like(phi, SCAN_V)], axis=1)


def box_over(phi_low: float, phi_high: float, u_centre: float = U_CENTRE) -> list[float]:
    """A box spanning the bearings [phi_low, phi_high] (upright enough to be selected)."""
    return [u_centre - PX_PER_RAD * phi_high, BOX_TOP, u_centre - PX_PER_RAD * phi_low, BOX_BOTTOM]


def person(centre: tuple[float, float], per_leg: int = 6) -> np.ndarray:
    """Points (2 per_leg, 2) on the sensor-facing side of two legs 0.2 m apart."""
    c = np.array(centre)
    towards_sensor = -c / np.linalg.norm(c)
    across = np.array([-towards_sensor[1], towards_sensor[0]])
    facing = np.arctan2(towards_sensor[1], towards_sensor[0])
    arc = facing + np.linspace(-1.0, 1.0, per_leg)
    rim = 0.06 * np.stack([np.cos(arc), np.sin(arc)], axis=1)
    return np.concatenate([c + 0.1 * across + rim, c - 0.1 * across + rim])


def wall(x: float, y_low: float, y_high: float, step: float = 0.03) -> np.ndarray:
    y = np.arange(y_low, y_high, step)
    return np.stack([np.full_like(y, x), y], axis=1)


def label_scene(
    points_xy: np.ndarray, boxes: list[list[float]], scores: list[float] | None = None
) -> np.ndarray:
    r, phi = polar(points_xy)
    labels = generate_pseudo_labels(
        r, phi, pixels(phi), np.array(boxes), np.array(scores or [0.9] * len(boxes))
    )
    return labels.locations


def test_selection_follows_each_threshold_with_inclusive_pixels() -> None:
    boxes = np.array(
        [
            [0, 0, 39, 99],  # selected
            [100, 0, 139, 99],  # score exactly T_c: rejected (strictly above)
            [200, 0, 244, 99],  # w/h = 45/100 = T_AR with the +1 convention: rejected
            [300, 0, 343, 99],  # w/h = 44/100: selected
            [400, 0, 439, 99],  # overlaps the next by 20 of its 40 columns: rejected
            [420, 0, 459, 99],
        ],
        dtype=float,
    )
    scores = np.array([0.9, 0.75, 0.9, 0.9, 0.9, 0.9])
    assert select_boxes(boxes, scores).tolist() == [True, False, False, True, False, False]
    assert select_boxes(boxes, scores, PseudoLabelParams(max_overlap=0.6))[4:].all()


def test_overlap_ratio_is_max_over_other_boxes_of_own_share() -> None:
    boxes = np.array([[0, 0, 99, 99], [90, 0, 189, 99], [10, 10, 29, 29], [500, 0, 509, 9]])
    # Box 0 meets box 1 in 10 x 100 and holds box 2 (20 x 20): its worst is 1000 / 10000.
    np.testing.assert_allclose(overlap_ratios(boxes.astype(float)), [0.1, 0.1, 1.0, 0.0])
    assert overlap_ratios(np.zeros((0, 4))).shape == (0,)
    assert overlap_ratios(np.array([[0.0, 0.0, 9.0, 9.0]])).tolist() == [0.0]


def test_points_in_box_take_the_strict_bottom_half() -> None:
    uv = np.array([[5, 8], [0, 8], [10, 8], [5, 5], [5, 10], [5, 6], [5, 8]], dtype=float)
    usable = np.array([True] * 6 + [False])
    inside = points_in_boxes(uv, np.array([[0.0, 0.0, 10.0, 10.0]]), usable)
    assert inside.tolist() == [[True, False, False, False, False, True, False]]


def test_two_means_ties_go_far_and_iterations_are_bounded() -> None:
    # 2 is as near to 1 as to 3: far. Joining the close cluster instead would keep it there.
    assert split_close_far(np.array([1.0, 2.0, 3.0])).tolist() == [True, False, False]
    assert split_close_far(np.array([4.0, 1.1, 5.2, 1.0])).tolist() == [False, True, False, True]
    # [1, 2, 5] settles in two updates (the close centre moves 0.5 in the first).
    assert split_close_far(np.array([1.0, 2.0, 5.0]), max_iterations=2).tolist() == [
        True,
        True,
        False,
    ]
    with pytest.raises(ConvergenceError):
        split_close_far(np.array([1.0, 2.0, 5.0]), max_iterations=1)


def test_equal_ranges_have_no_close_cluster_and_seed_at_the_middle() -> None:
    ranges = np.full(3, 4.0)
    close = split_close_far(ranges)
    assert not close.any()
    points = np.array([[4.0, -0.3], [4.0, 0.05], [4.0, 0.3]])
    np.testing.assert_array_equal(seed_point(points, close), points[1])


def test_mean_shift_converges_and_its_iterations_are_bounded() -> None:
    line = np.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.0], [3.0, 0.0]])
    # From 0: 0.15, then 0.3 (moves of 0.15 > 0.1), then 0.3 again.
    np.testing.assert_allclose(mean_shift(line, line[0], max_iterations=3), [0.3, 0.0])
    with pytest.raises(ConvergenceError):
        mean_shift(line, line[0], max_iterations=2)


def test_person_in_front_of_a_wall_gets_the_label_not_the_wall() -> None:
    body = person((2.0, 0.0))
    points = np.concatenate([body, wall(5.0, -0.6, 0.6)])
    # Most points of the box are wall: only the close cluster finds the person.
    (location,) = label_scene(points, [box_over(-0.12, 0.12)])
    assert np.linalg.norm(location - body.mean(axis=0)) < 0.05


def test_two_people_in_one_box_label_the_nearer() -> None:
    near, far = person((2.0, 0.1)), person((3.5, -0.1), per_leg=10)
    (location,) = label_scene(np.concatenate([far, near]), [box_over(-0.12, 0.12)])
    assert np.linalg.norm(location - near.mean(axis=0)) < 0.05


def test_boxes_with_fewer_than_two_points_give_no_label() -> None:
    points = np.array([[3.0, 0.0], [3.0, 1.5]])
    r, phi = polar(points)
    boxes = np.array([box_over(-0.05, 0.05), box_over(0.9, 1.0)])  # one point, none
    labels = generate_pseudo_labels(r, phi, pixels(phi), boxes, np.array([0.9, 0.9]))
    assert labels.locations.shape == (0, 2)
    assert labels.boxes.shape == (0, 4)
    assert labels.scores.shape == labels.camera.shape == (0,)


def test_a_false_positive_box_on_a_wall_labels_the_wall() -> None:
    (location,) = label_scene(wall(5.0, -1.0, 1.0), [box_over(-0.08, 0.08)])
    assert abs(location[0] - 5.0) < 0.05
    assert abs(location[1]) < 0.2


def test_a_far_person_with_two_points_is_their_mean() -> None:
    points = np.array([[15.0, 0.0], [15.1, 0.05]])
    (location,) = label_scene(points, [box_over(-0.02, 0.02)])
    np.testing.assert_allclose(location, points.mean(axis=0), atol=1e-6)


def test_far_padded_and_missing_ranges_never_join_labels() -> None:
    beyond = person((21.0, 0.0), per_leg=10)
    assert label_scene(beyond, [box_over(-0.02, 0.02)]).shape == (0, 2)
    body = person((3.0, 0.0))
    r, phi = polar(body)
    # Behind the person: no-returns (padded and raw) the box also covers.
    extra_phi = np.linspace(-0.05, 0.05, 9)
    extra_r = np.where(np.arange(9) % 2 == 0, PADDING, np.nan)
    r, phi = np.concatenate([r, extra_r]), np.concatenate([phi, extra_phi])
    box = np.array([box_over(-0.08, 0.08)])
    (location,) = generate_pseudo_labels(r, phi, pixels(phi), box, np.array([0.9])).locations
    assert np.linalg.norm(location - body.mean(axis=0)) < 0.05
    lone = np.array([3.0, PADDING, PADDING, np.nan])
    lone_phi = np.array([0.0, 0.01, -0.01, 0.02])
    lone_labels = generate_pseudo_labels(lone, lone_phi, pixels(lone_phi), box, np.array([0.9]))
    assert len(lone_labels.locations) == 0


def test_negatives_lie_outside_every_widened_box_and_in_view() -> None:
    u = np.array([50.0, 100.5, 97.0, 95.5, 150.0, 300.0, 300.0, 300.0, np.nan])
    uv = np.stack([u, np.full_like(u, SCAN_V)], axis=1)
    r = np.array([3.0, 3.0, 3.0, 3.0, 3.0, 3.0, PADDING, 3.0, 3.0])
    phi = np.linspace(-0.1, 0.1, len(u))
    boxes = np.array([[100.0, 0.0, 139.0, 400.0], [140.0, 0.0, 179.0, 400.0]])  # w = 40
    scores = np.array([0.9, 0.1])  # the unselected box claims its points too
    visible = np.array([True] * 7 + [False, True])
    labels = generate_pseudo_labels(r, phi, uv, boxes, scores, visible)
    # Widened by 4 px on each side: (96, 143) and (136, 183).
    assert labels.negative.tolist() == [True, False, False, True, False, True, True, False, False]
    # The release's panorama case: all points visible.
    everyone = generate_pseudo_labels(r, phi, uv, boxes, scores)
    assert everyone.negative[7]
    assert not everyone.negative[8]  # a point with no pixel is still seen by nobody


def test_widened_boxes_use_u_only() -> None:
    boxes = np.array([[10.0, 100.0, 19.0, 200.0]])  # w = 10, widened to (9, 20)
    assert in_widened_boxes(np.array([9.0, 9.5, 19.9, 20.0]), boxes, 0.1).tolist() == [
        False,
        True,
        True,
        False,
    ]
    assert not in_widened_boxes(np.array([5.0]), np.zeros((0, 4)), 0.1).any()


def test_a_camera_without_boxes_makes_all_it_sees_negative() -> None:
    phi = np.linspace(-0.2, 0.2, 5)
    visible = np.array([True, True, False, True, True])
    labels = generate_pseudo_labels(
        np.full(5, 4.0), phi, pixels(phi), np.zeros((0, 4)), [], visible
    )
    assert labels.negative.tolist() == visible.tolist()
    assert labels.locations.shape == (0, 2)


def test_several_cameras_negatives_need_every_camera_that_sees_a_point() -> None:
    phi = np.array([-0.3, -0.1, 0.0, 0.1, 0.3])
    r = np.full(5, 4.0)
    uv_a, uv_b = pixels(phi), pixels(phi, u_centre=600.0)
    a_sees = np.array([True, True, True, False, False])
    b_sees = np.array([False, True, True, True, False])
    a = CameraView(uv_a, a_sees, np.zeros((0, 4)), np.zeros(0))
    # Camera B has a box around bearing 0 only, which A missed.
    b = CameraView(uv_b, b_sees, np.array([box_over(-0.02, 0.02, 600.0)]), np.array([0.5]))
    labels = generate_pseudo_labels_multi(r, phi, [a, b])
    # Point 2: outside A's boxes but in B's. Point 4: seen by nobody.
    assert labels.negative.tolist() == [True, True, False, True, False]


def test_several_cameras_label_a_shared_person_once() -> None:
    shared, other = person((3.0, 0.0)), person((2.0, 1.5))
    r, phi = polar(np.concatenate([shared, other]))
    everywhere = np.ones(len(r), dtype=bool)
    shared_box = box_over(-0.1, 0.1)
    other_box = box_over(0.56, 0.72)
    a = CameraView(pixels(phi), everywhere, np.array([shared_box, other_box]), np.array([0.8, 0.9]))
    b = CameraView(
        pixels(phi, 600.0), everywhere, np.array([box_over(-0.1, 0.1, 600.0)]), np.array([0.95])
    )
    labels = generate_pseudo_labels_multi(r, phi, [a, b])
    # The shared person keeps the label of B's stronger box.
    order = np.argsort(labels.camera)
    assert labels.camera[order].tolist() == [0, 1]
    np.testing.assert_allclose(labels.scores[order], [0.9, 0.95], rtol=1e-6)
    np.testing.assert_allclose(labels.boxes[labels.camera == 1], [box_over(-0.1, 0.1, 600.0)])


def test_deduplicate_keeps_the_strongest_per_person_across_cameras_only() -> None:
    locations = np.array([[0.0, 0.0], [0.2, 0.0], [0.1, 0.05], [0.3, 0.0], [5.0, 0.0]])
    scores = np.array([0.8, 0.9, 0.7, 0.95, 0.6])
    camera = np.array([0, 1, 0, 1, 0])
    # 1 and 3 are near each other but of one camera: both stay; 0 and 2 lose to 1.
    assert deduplicate(locations, scores, camera, 0.5).tolist() == [False, True, False, True, True]


def test_frame_labels_project_the_sanitized_scan_into_the_panorama() -> None:
    preset = jrdb_like()
    frames = [f for f in simulate_frames(preset, 1, 0.4) if f.boxes]
    frame = frames[-1]
    labels = pseudo_labels_for_frame(frame, preset.rig)
    scan = frame.scan
    ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)
    uv, in_view = project_scan(preset.rig.cameras, ranges, scan.angles())
    boxes = frame.boxes[0]
    direct = generate_pseudo_labels(
        ranges, scan.angles(), uv[0], boxes.boxes, boxes.scores, in_view[0]
    )
    assert len(labels.locations) > 3
    np.testing.assert_array_equal(labels.locations, direct.locations)
    np.testing.assert_array_equal(labels.negative, direct.negative)
    assert (np.hypot(*labels.locations.T) < 20.0).all()
    assert labels.negative[~np.isfinite(scan.ranges) & in_view[0]].any()  # no-returns too
    assert not pseudo_labels_for_frame(Frame(scan=scan), preset.rig).negative.any()


def test_frame_labels_of_a_pinhole_camera_stay_in_its_view() -> None:
    preset = budget_robot()
    frames = [f for f in simulate_frames(preset, 4, 1.0) if f.boxes]
    camera = preset.rig.cameras[0]
    for frame in frames:
        scan = frame.scan
        ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)
        _, in_view = project_scan([camera], ranges, scan.angles())
        labels = pseudo_labels_for_frame(frame, preset.rig)
        assert not labels.negative[~in_view[0]].any()
        assert labels.negative.any()
        assert (labels.camera == 0).all()


def test_pseudo_truth_keeps_labels_and_views_of_the_cameras_whose_boxes_came() -> None:
    preset = budget_robot()  # one 90-degree camera looking forward
    frames = [f for f in simulate_frames(preset, 4, 2.0) if f.boxes]
    truths = [pseudo_truth(f, preset.rig) for f in frames]
    labelled = sum(len(t.xy) for t in truths)
    assert labelled == sum(len(pseudo_labels_for_frame(f, preset.rig).locations) for f in frames)
    assert labelled > 0 and all(t.visible.all() for t in truths)  # each one counts as a person
    ahead, behind = [[3.0, 0.0]], [[-3.0, 0.0]]
    assert in_frame_views(frames[0], preset.rig, ahead).tolist() == [True]
    assert in_frame_views(frames[0], preset.rig, behind).tolist() == [False]
    # Without the camera's boxes it says nothing about what the camera saw.
    unpaired = Frame(scan=frames[0].scan)
    assert in_frame_views(unpaired, preset.rig, ahead).tolist() == [False]
    assert len(pseudo_truth(unpaired, preset.rig).xy) == 0


def test_unseen_points_are_negatives_only_under_the_release_rule() -> None:
    phi = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    r = np.full(360, 5.0)
    uv = np.stack([1000.0 - 300.0 * phi, np.full(360, 300.0)], axis=1)
    seen = np.abs(phi) < 0.8  # a forward camera
    box = np.array([[900.0, 100.0, 1100.0, 400.0]])  # around bearing 0
    ours = generate_pseudo_labels(r, phi, uv, box, np.array([0.9]), seen)
    release = generate_pseudo_labels(
        r, phi, uv, box, np.array([0.9]), seen, params=PseudoLabelParams(unseen_negative=True)
    )
    in_box = np.abs(uv[:, 0] - 1000.0) < 120.0
    assert not ours.negative[~seen].any()
    assert release.negative[~seen].all()
    np.testing.assert_array_equal(ours.negative[seen], release.negative[seen])
    assert not release.negative[in_box].any()
