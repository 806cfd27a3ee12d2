"""Person-sized clusters: legs are found where they are, walls and noise are not."""

from __future__ import annotations

import numpy as np

from common.perception.clusters import person_clusters, segment_bounds
from common.perception.pseudo_labels import PseudoLabelParams
from common.perception.tracking.evaluation import distances


def ray_cast(phi: np.ndarray, wall_x: float, circles: np.ndarray) -> np.ndarray:
    """Ranges (N,) along bearings phi (N,) to the nearest of a wall x = wall_x and circles
    (C, 3) x, y, radius: what a scanner at the origin measures."""
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1)  # (N, 2)
    wall = np.where(d[:, 0] > 0, wall_x / np.maximum(d[:, 0], 1e-9), np.inf)  # (N,)
    along = d @ circles[:, :2].T  # (N, C)
    miss = along**2 - (np.sum(circles[:, :2] ** 2, axis=1) - circles[:, 2] ** 2)  # (N, C)
    hit = np.where(miss >= 0, along - np.sqrt(np.maximum(miss, 0.0)), np.inf)
    return np.minimum(wall, np.where(hit > 0, hit, np.inf).min(axis=1))


def test_two_legs_are_one_person_and_a_wall_is_no_one() -> None:
    phi = np.radians(np.arange(-40.0, 40.0, 0.25))
    person = np.array([[3.0, 0.125, 0.06], [3.0, -0.125, 0.06]])  # two legs 0.25 m apart
    ranges = ray_cast(phi, 12.0, person)  # the wall seen between the legs is 0.5 m wide
    found = person_clusters(ranges, phi)
    assert found.shape == (1, 2)
    assert np.linalg.norm(found[0] - np.array([2.95, 0.0])) < 0.1


def two_legs(x: float, y: float) -> np.ndarray:
    """Circles (2, 3) of a person's legs, 0.25 m apart across the y axis."""
    return np.array([[x, y + 0.125, 0.06], [x, y - 0.125, 0.06]])


def test_two_people_apart_are_two_and_far_points_are_not_used() -> None:
    phi = np.radians(np.arange(-80.0, 80.0, 0.25))
    legs = np.concatenate([two_legs(2.0, -1.0), two_legs(4.0, 2.0), two_legs(25.0, 0.0)])
    ranges = ray_cast(phi, 30.0, legs)  # the wall and the third person beyond max_range
    found = person_clusters(ranges, phi, PseudoLabelParams(max_range=20.0))
    assert len(found) == 2
    nearest = distances(found, np.array([[2.0, -1.0], [4.0, 2.0]])).min(axis=1)
    assert np.all(nearest < 0.1)


def test_a_missing_beam_does_not_cut_but_a_jump_does() -> None:
    points = np.array([[1.0, 0.0], [1.0, 0.05], [1.0, 0.1], [2.0, 0.1]])
    beams = np.array([0, 2, 3, 4])  # beam 1 dropped out
    assert segment_bounds(points, beams, 0.15).tolist() == [[0, 3], [3, 4]]


def test_an_empty_scan_has_no_clusters() -> None:
    assert person_clusters(np.zeros(0), np.zeros(0)).shape == (0, 2)
    assert person_clusters(np.full(20, 29.99), np.linspace(-1.0, 1.0, 20)).shape == (0, 2)
