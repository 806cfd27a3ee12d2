"""Pseudo-label targets corrected from the truth (the paper's Table III ablation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.perception.detection import vote_positions
from common.perception.pseudo_labels import PseudoLabels
from trainer.corrections import LabelCorrections, correct_targets
from trainer.dataset import SampleConfig
from trainer.targets import IGNORED, NEGATIVE, POSITIVE, make_pseudo_targets, make_targets


def disk_scan(people: list[tuple[float, float]], beams: int = 720) -> tuple[np.ndarray, ...]:
    """A 360-degree scan of a round room (8 m) with a 0.15 m disk at each person."""
    phi = np.linspace(-np.pi, np.pi, beams, endpoint=False)
    r = np.full(beams, 8.0)
    for x, y in people:
        d, bearing = math.hypot(x, y), math.atan2(y, x)
        offset = np.angle(np.exp(1j * (phi - bearing)))
        r[np.abs(offset) < math.atan(0.15 / d)] = d - 0.1
    return r, phi


def test_corrections_remove_wrong_points_and_move_offsets_to_the_true_person() -> None:
    found, missed = (3.0, 0.0), (0.0, 4.0)
    r, phi = disk_scan([found, missed])
    # The camera located `found` 15 cm off, put a label on the wall behind the robot and
    # missed `missed`: its points lie outside every box, so they became negatives.
    labels_xy = np.array([[3.1, 0.1], [-8.0, 0.0]], dtype=np.float32)
    near_label = np.abs(np.angle(np.exp(1j * (phi - np.pi)))) < 0.2
    negative = (np.abs(phi) > 0.3) & ~near_label
    labels = PseudoLabels(
        labels_xy, np.zeros((2, 4), np.float32), negative, np.ones(2, np.float32), np.zeros(2)
    )
    pseudo = make_pseudo_targets(r, phi, labels)
    truth = make_targets(r, phi, np.array([found, missed]))
    on_wall = (pseudo.cls == POSITIVE) & (r > 7.0)
    on_missed = (pseudo.cls == NEGATIVE) & (truth.cls == POSITIVE)
    on_found = (pseudo.cls == POSITIVE) & (r < 7.0)
    assert on_wall.sum() > 5 and on_missed.sum() > 5 and on_found.sum() > 5

    no_fp = correct_targets(pseudo, truth, LabelCorrections(remove_false_positives=True))
    assert np.all(no_fp.cls[on_wall] == IGNORED)
    assert np.all(no_fp.cls[on_missed] == NEGATIVE)
    assert np.all(no_fp.cls[on_found] == POSITIVE)

    no_fn = correct_targets(pseudo, truth, LabelCorrections(remove_false_negatives=True))
    assert np.all(no_fn.cls[on_missed] == IGNORED)
    assert np.all(no_fn.cls[on_wall] == POSITIVE)
    untouched = ~on_missed
    np.testing.assert_array_equal(no_fn.cls[untouched], pseudo.cls[untouched])

    every = LabelCorrections(
        remove_false_positives=True, remove_false_negatives=True, correct_regression=True
    )
    fixed = correct_targets(pseudo, truth, every)
    before = vote_positions(r, phi, pseudo.reg)[on_found]
    after = vote_positions(r, phi, fixed.reg)[on_found]
    np.testing.assert_allclose(before, np.broadcast_to(labels_xy[0], before.shape), atol=1e-4)
    np.testing.assert_allclose(after, np.broadcast_to(found, after.shape), atol=1e-4)
    assert not np.any(fixed.reg[fixed.cls == IGNORED])


def test_regression_correction_needs_matching_classes() -> None:
    with pytest.raises(ValueError, match="remove_false_positives"):
        LabelCorrections(correct_regression=True)
    with pytest.raises(ValueError, match="pseudo-labels only"):
        SampleConfig(labels="gt", corrections=LabelCorrections(remove_false_negatives=True))
