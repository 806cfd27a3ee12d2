import numpy as np
import pytest

from common.data.geometry import canonical_to_global
from common.perception.cutout import PADDING, sanitize_ranges
from common.perception.pseudo_labels import PseudoLabels, pseudo_labels_for_frame
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from trainer.targets import (
    IGNORED,
    NEGATIVE,
    POSITIVE,
    REGRESSION_ONLY,
    TargetParams,
    Targets,
    label_quality,
    make_pseudo_targets,
    make_targets,
)


def polar(points_xy: list[list[float]] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points_xy, dtype=float)
    return np.hypot(*p.T), np.arctan2(p[:, 1], p[:, 0])


def support(centre: tuple[float, float], count: int) -> list[list[float]]:
    """count points about 0.1 m in front of centre, across the ray."""
    x, y = centre
    return [[x - 0.1, y + 0.02 * (i - count / 2)] for i in range(count)]


def pseudo_labels(locations: list[list[float]], negative: np.ndarray) -> PseudoLabels:
    p = len(locations)
    return PseudoLabels(
        locations=np.array(locations, dtype=np.float32).reshape(-1, 2),
        boxes=np.zeros((p, 4), dtype=np.float32),
        negative=negative,
        scores=np.ones(p, dtype=np.float32),
        camera=np.zeros(p, dtype=np.int64),
    )


def test_a_person_needs_more_than_five_points_to_be_a_positive() -> None:
    for count, expected in ((5, REGRESSION_ONLY), (6, POSITIVE)):
        r, phi = polar(support((3.0, 0.0), count))
        targets = make_targets(r, phi, [[3.0, 0.0]])
        assert (targets.cls == expected).all(), count


def test_radii_split_positive_band_and_negative() -> None:
    centre = (4.0, 0.0)
    probes = [[4.39, 0.0], [4.41, 0.0], [4.79, 0.0], [4.81, 0.0], [PADDING, 0.0]]
    r, phi = polar(support(centre, 6) + probes)
    cls = make_targets(r, phi, [centre]).cls
    expected = [POSITIVE, REGRESSION_ONLY, REGRESSION_ONLY, NEGATIVE, NEGATIVE]
    assert cls[6:].tolist() == expected
    assert cls.dtype == np.int8


def test_radii_are_strict_at_exactly_representable_distances() -> None:
    params = TargetParams(positive_radius=0.5, negative_radius=1.0)
    probes = [[2.5, 0.0], [3.0, 0.0], [3.25, 0.0]]  # exactly 0.5, 1.0 and 1.25 from (2, 0)
    r, phi = polar(support((2.0, 0.0), 6) + probes)
    cls = make_targets(r, phi, [[2.0, 0.0]], params=params).cls
    assert cls[6:].tolist() == [REGRESSION_ONLY, REGRESSION_ONLY, NEGATIVE]


def test_points_belong_to_the_nearest_person_even_an_invalid_one() -> None:
    # A point 0.3 m from a valid person but 0.2 m from an unsupported one: the release
    # regresses it towards the unsupported one and trains no class.
    valid, lonely = (3.0, 0.0), (3.0, 0.5)
    r, phi = polar([*support(valid, 8), [3.0, 0.3]])
    targets = make_targets(r, phi, [valid, lonely])
    assert targets.cls[:8].tolist() == [POSITIVE] * 8
    assert targets.cls[8] == REGRESSION_ONLY
    r_to, phi_to = canonical_to_global(r[8], phi[8], *targets.reg[8])
    np.testing.assert_allclose([r_to * np.cos(phi_to), r_to * np.sin(phi_to)], lonely, atol=1e-6)


def test_regression_targets_are_canonical_offsets() -> None:
    # (2, 0) -> person at (2, 0.3): 0.3 m to the left of the ray, no depth change.
    # (0, 1) -> person at (0.2, 1.1): 0.2 m to the right (clockwise), 0.1 m deeper.
    r, phi = polar([[2.0, 0.0], [0.0, 1.0]])
    targets = make_targets(r, phi, [[2.0, 0.3], [0.2, 1.1]])
    np.testing.assert_allclose(targets.reg, [[0.3, 0.0], [-0.2, 0.1]], atol=1e-6)
    assert targets.reg.dtype == np.float32


def test_background_has_zero_offsets_and_no_people_means_all_background() -> None:
    r, phi = polar([[1.0, 0.0], [9.0, 0.0]])
    targets = make_targets(r, phi, [[1.0, 0.2]])
    assert targets.cls[1] == NEGATIVE
    assert targets.reg[1].tolist() == [0.0, 0.0]
    empty = make_targets(r, phi, np.zeros((0, 2)))
    assert empty.cls.tolist() == [NEGATIVE, NEGATIVE]
    assert empty.reg.shape == (2, 2) and not empty.reg.any()


def test_targets_refuse_unsanitised_ranges() -> None:
    with pytest.raises(ValueError, match="sanitize_ranges"):
        make_targets(np.array([1.0, np.nan]), np.array([0.0, 0.1]), [[1.0, 0.0]])
    with pytest.raises(ValueError, match="alike"):
        make_targets(np.array([1.0, 2.0]), np.array([0.0]), [[1.0, 0.0]])


def test_pseudo_targets_ignore_unknown_background_and_train_negatives() -> None:
    probes = [[3.6, 0.0], [9.0, 1.0], [9.0, -1.0], [3.05, 0.1]]
    r, phi = polar(support((3.0, 0.0), 6) + probes)
    negative = np.zeros(len(r), dtype=bool)
    negative[[8, 9]] = True  # a far point outside every box, and one inside the label's radius
    targets = make_pseudo_targets(r, phi, pseudo_labels([[3.0, 0.0]], negative))
    expected = [POSITIVE] * 6 + [REGRESSION_ONLY, IGNORED, NEGATIVE, NEGATIVE]
    assert targets.cls.tolist() == expected
    assert targets.reg[:7].any(axis=1).all()
    assert not targets.reg[7:].any()


def test_pseudo_targets_without_labels_are_negatives_or_ignored() -> None:
    r, phi = polar([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    targets = make_pseudo_targets(r, phi, pseudo_labels([], np.array([True, False, True])))
    assert targets.cls.tolist() == [NEGATIVE, IGNORED, NEGATIVE]
    assert not targets.reg.any()


def test_label_quality_is_the_share_of_labels_that_are_right() -> None:
    pseudo = np.array([1, 1, 1, 0, 0, 0, 0, -2, -1], dtype=np.int8)
    truth = np.array([1, -1, 0, 0, -1, 1, 0, 1, 0], dtype=np.int8)
    zeros = np.zeros((9, 2), dtype=np.float32)
    tpr, tnr = label_quality(Targets(pseudo, zeros), Targets(truth, zeros))
    assert tpr == pytest.approx(2 / 3)
    assert tnr == pytest.approx(3 / 4)
    none = np.full(9, IGNORED, dtype=np.int8)
    assert np.isnan(label_quality(Targets(none, zeros), Targets(truth, zeros))).all()


def test_pseudo_labels_of_simulated_jrdb_frames_agree_with_truth() -> None:
    preset = jrdb_like()
    frames = simulate_frames(preset, 4, 2.0)
    pseudo, truth = [], []
    for frame in frames:
        scan = frame.scan
        assert frame.truth is not None
        ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)
        labels = pseudo_labels_for_frame(frame, preset.rig)
        pseudo.append(make_pseudo_targets(ranges, scan.angles(), labels).cls)
        truth.append(make_targets(ranges, scan.angles(), frame.truth.xy).cls)
    stacked = Targets(np.stack(pseudo), np.zeros(0)), Targets(np.stack(truth), np.zeros(0))
    tpr, tnr = label_quality(*stacked)
    positives = int(np.count_nonzero(stacked[0].cls == POSITIVE))
    print(f"jrdb-like seed 4, {len(frames)} frames: TPR {tpr:.3f} TNR {tnr:.3f}, {positives} pos")
    assert positives > 100
    assert tpr > 0.8
    assert tnr > 0.95
