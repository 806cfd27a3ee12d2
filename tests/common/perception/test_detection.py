import numpy as np
import pytest

from common.data.geometry import canonical_to_global, global_to_canonical, wrap_angle
from common.perception.cutout import sanitize_ranges
from common.perception.detection import Detections, postprocess, vote_positions
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames


def offsets_to(scan_xy: np.ndarray, targets_xy: np.ndarray) -> np.ndarray:
    """Canonical offsets (N, 2) from each scan point to its target."""
    r, phi = np.hypot(*scan_xy.T), np.arctan2(scan_xy[:, 1], scan_xy[:, 0])
    dx, dy = global_to_canonical(
        r, phi, np.hypot(*targets_xy.T), np.arctan2(targets_xy[:, 1], targets_xy[:, 0])
    )
    return np.stack([dx, dy], axis=1)


def detect(
    scan_xy: list[list[float]], votes_xy: list[list[float]], scores: list[float]
) -> Detections:
    points = np.array(scan_xy, dtype=float)
    return postprocess(
        np.hypot(*points.T),
        np.arctan2(points[:, 1], points[:, 0]),
        np.array(scores),
        offsets_to(points, np.array(votes_xy, dtype=float)),
    )


def test_canonical_offsets_round_trip_and_broadcast() -> None:
    rng = np.random.default_rng(0)
    scan_r, scan_phi = rng.uniform(0.2, 20, 500), rng.uniform(-np.pi, np.pi, 500)
    r_a, phi_a = rng.uniform(0.2, 20, 500), rng.uniform(-np.pi, np.pi, 500)
    dx, dy = global_to_canonical(scan_r, scan_phi, r_a, phi_a)
    r, phi = canonical_to_global(scan_r, scan_phi, dx, dy)
    np.testing.assert_allclose(r, r_a, rtol=1e-9)
    np.testing.assert_allclose(wrap_angle(phi - phi_a), 0.0, atol=1e-9)
    # One target seen from many points: (N,) against scalars.
    dx, dy = global_to_canonical(scan_r, scan_phi, 3.0, 0.5)
    r, phi = canonical_to_global(scan_r, scan_phi, dx, dy)
    np.testing.assert_allclose(r, 3.0, rtol=1e-9)
    np.testing.assert_allclose(wrap_angle(phi - 0.5), 0.0, atol=1e-9)


def test_canonical_axes_y_along_the_ray_x_across_it() -> None:
    # From a point 2 m straight ahead, a target 0.3 m further out and one 0.3 m to its left.
    dx, dy = global_to_canonical(2.0, 0.0, 2.3, 0.0)
    assert dx == pytest.approx(0.0) and dy == pytest.approx(0.3)
    dx, dy = global_to_canonical(2.0, 0.0, np.hypot(2.0, 0.3), np.arctan2(0.3, 2.0))
    assert dx == pytest.approx(0.3) and dy == pytest.approx(0.0, abs=1e-12)
    # Zero offsets vote for the point itself.
    np.testing.assert_allclose(
        vote_positions([2.0], [np.pi / 2], [[0.0, 0.0]]), [[0.0, 2.0]], atol=1e-12
    )


def test_two_points_on_one_person_give_one_detection_with_the_higher_score() -> None:
    dets = detect([[2.0, 0.0], [2.0, 0.2]], [[2.2, 0.05], [2.25, 0.15]], [0.6, 0.9])
    np.testing.assert_allclose(dets.xy, [[2.25, 0.15]])
    np.testing.assert_allclose(dets.scores, [0.9])
    np.testing.assert_array_equal(dets.instance_mask, [1, 1])


def test_two_people_a_metre_apart_give_two_detections_sorted_by_score() -> None:
    dets = detect(
        [[2.0, 0.0], [2.0, 0.1], [2.0, 1.0], [2.0, 1.1]],
        [[2.2, 0.05], [2.2, 0.06], [2.2, 1.05], [2.2, 1.04]],
        [0.3, 0.2, 0.7, 0.8],
    )
    np.testing.assert_allclose(dets.xy, [[2.2, 1.04], [2.2, 0.05]])
    np.testing.assert_allclose(dets.scores, [0.8, 0.3])
    np.testing.assert_array_equal(dets.instance_mask, [2, 2, 1, 1])


def test_no_threshold_every_isolated_vote_is_a_detection() -> None:
    dets = detect(
        [[1.0, 0.0], [0.0, 3.0], [-4.0, 0.0]],
        [[1.0, 0.0], [0.0, 3.0], [-4.0, 0.0]],
        [0.01, 0.02, 0.001],
    )
    np.testing.assert_allclose(dets.scores, [0.02, 0.01, 0.001])
    np.testing.assert_array_equal(dets.instance_mask, [2, 1, 3])


def test_instance_is_the_weakest_detection_within_reach_as_in_the_release() -> None:
    # A (0.9) suppresses B (0.8) 0.4 m away; C (0.7) is 0.8 m from A, so it survives, and
    # being within 0.5 m of B it claims B too.
    points = [[3.0, 0.0], [3.0, 0.4], [3.0, 0.8]]
    dets = detect(points, points, [0.9, 0.8, 0.7])
    np.testing.assert_allclose(dets.xy, [[3.0, 0.0], [3.0, 0.8]])
    np.testing.assert_array_equal(dets.instance_mask, [1, 2, 2])


def test_suppression_is_strictly_within_min_dist() -> None:
    # Straight ahead with zero offsets the votes are exact: (3, 0) and (3.5, 0).
    still = [[0.0, 0.0]] * 2
    assert len(postprocess([3.0, 3.5], [0.0, 0.0], [0.9, 0.8], still).xy) == 2
    assert len(postprocess([3.0, 3.4999], [0.0, 0.0], [0.9, 0.8], still).xy) == 1
    assert len(postprocess([3.0, 3.4999], [0.0, 0.0], [0.9, 0.8], still, min_dist=0.3).xy) == 2


def test_equal_scores_go_in_beam_order() -> None:
    points = [[3.0, 0.0], [3.0, 0.1]]
    dets = detect(points, points, [0.5, 0.5])
    np.testing.assert_allclose(dets.xy, [[3.0, 0.0]])


def test_a_nan_vote_is_its_own_detection_with_no_instance() -> None:
    dets = postprocess([2.0, 2.0], [0.0, 0.1], [0.9, 0.5], [[np.nan, 0.0], [0.0, 0.0]])
    assert len(dets.xy) == 2 and np.isnan(dets.xy[0]).all()
    np.testing.assert_array_equal(dets.instance_mask, [0, 2])


def test_empty_scan_and_bad_scores() -> None:
    dets = postprocess(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    assert dets.xy.shape == (0, 2) and dets.scores.shape == (0,)
    with pytest.raises(ValueError, match="one score per beam"):
        postprocess([1.0, 2.0], [0.0, 0.1], [0.5], [[0.0, 0.0]] * 2)


def test_perfect_votes_on_a_simulated_scan_find_each_visible_person() -> None:
    frame = simulate_frames(jrdb_like(), seed=2, seconds=0.1)[0]
    assert frame.truth is not None
    scan = frame.scan
    phi = scan.angles()
    r = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)
    points = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    people = frame.truth.xy[frame.truth.visible].astype(float)
    assert len(people) >= 2
    dist = np.linalg.norm(points[:, None] - people[None], axis=2)  # (N, P)
    on_person = dist.min(axis=1) < 0.4
    targets = np.where(on_person[:, None], people[dist.argmin(axis=1)], points)
    scores = np.where(on_person, 0.9, 0.1) + np.linspace(0.0, 0.01, len(r))
    dets = postprocess(r, phi, scores, offsets_to(points, targets))
    confident = dets.xy[dets.scores > 0.5]
    assert len(confident) == len(people)
    gaps = np.linalg.norm(people[:, None] - confident[None], axis=2).min(axis=1)  # (P,)
    np.testing.assert_allclose(gaps, 0.0, atol=1e-6)
    assert np.all(np.diff(dets.scores) <= 0) and np.all(dets.instance_mask > 0)
