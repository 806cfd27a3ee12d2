"""Per-point training targets (SPEC 5): a class and canonical offsets to the nearest person.

The rules are those of the release's ``_get_regression_target`` and
``_get_regression_target_from_pseudo_labels`` (dr_spaam/dataset/jrdb_dataset.py). Every
point belongs to its nearest person p, valid or not: it is a positive only when p itself
is valid and within the small radius, so a point nearer to an unsupported person than to a
valid one is regression-only even inside the valid one's radius.

Ranges must be finite, no-returns padded as the networks see them
(``common.perception.cutout.sanitize_ranges``); padded points lie far from everyone and so are
background. Offsets are in the frame of the bearings given: targets built in REP-103 must
be mirrored (dx -> -dx) with the scan for a network trained in the DROW frame.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.data.geometry import global_to_canonical, polar_to_xy
from common.perception.pseudo_labels import PseudoLabels

POSITIVE = 1
NEGATIVE = 0
REGRESSION_ONLY = -1  # no classification loss, but regression
IGNORED = -2  # neither loss


class TargetParams(BaseModel):
    """The release's radii and support rule, alike for annotations and pseudo-labels."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    positive_radius: float = Field(0.4, gt=0.0, description="positives lie closer, m")
    negative_radius: float = Field(0.8, gt=0.0, description="negatives lie farther, m")
    min_close_points: int = Field(
        5, ge=0, description="a person is valid with MORE points than this within positive_radius"
    )

    @model_validator(mode="after")
    def _ordered(self) -> TargetParams:
        if self.negative_radius < self.positive_radius:
            raise ValueError(
                f"negative_radius ({self.negative_radius}) < positive_radius "
                f"({self.positive_radius})"
            )
        return self


DEFAULT_PARAMS = TargetParams()


class Targets(NamedTuple):
    cls: np.ndarray  # (N,) int8: POSITIVE, NEGATIVE, REGRESSION_ONLY or IGNORED
    reg: np.ndarray  # (N, 2) float32, canonical (dx, dy) to the nearest person; 0 without


def mirrored_offsets(reg: np.ndarray) -> np.ndarray:
    """Per-beam canonical offsets (N, 2) of the scene mirrored left-right: the beams in
    reverse order, the offset across the ray (dx) negated."""
    return reg[::-1] * np.array([-1.0, 1.0], dtype=np.float32)


def _regression_mask(cls: np.ndarray) -> np.ndarray:
    return (cls == POSITIVE) | (cls == REGRESSION_ONLY)


def _pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, B) Euclidean distances between points a (A, 2) and b (B, 2)."""
    dx = b[:, 0] - a[:, 0, None]  # (A, B)
    dy = b[:, 1] - a[:, 1, None]  # (A, B)
    return np.sqrt(dx * dx + dy * dy)  # np.hypot is twice as slow


def make_targets(
    scan_r: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    people_xy: npt.ArrayLike,
    *,
    params: TargetParams = DEFAULT_PARAMS,
) -> Targets:
    """Targets of a scan (N,), (N,) from person positions (P, 2) in the scan's frame.

    Positive: the nearest person is valid and closer than positive_radius; negative: the
    nearest person is farther than negative_radius (or there is none); regression-only
    otherwise. Offsets point to the nearest person, for positives and regression-only.
    """
    r = np.asarray(scan_r, dtype=np.float64)
    phi = np.asarray(scan_phi, dtype=np.float64)
    people = np.asarray(people_xy, dtype=np.float64).reshape(-1, 2)
    if r.ndim != 1 or phi.shape != r.shape:
        raise ValueError(f"scan_r and scan_phi must be (N,) alike, got {r.shape}, {phi.shape}")
    if not np.isfinite(r).all():
        raise ValueError("ranges must be finite: pad no-returns with sanitize_ranges first")
    if len(people) == 0:
        return Targets(np.zeros(len(r), dtype=np.int8), np.zeros((len(r), 2), dtype=np.float32))

    distance = _pairwise_distances(people, polar_to_xy(r, phi))  # (P, N)
    valid = np.count_nonzero(distance < params.positive_radius, axis=1) > params.min_close_points
    nearest = np.argmin(distance, axis=0)  # (N,)
    nearest_distance = distance[nearest, np.arange(len(r))]  # (N,)

    cls = np.full(len(r), REGRESSION_ONLY, dtype=np.int8)
    cls[valid[nearest] & (nearest_distance < params.positive_radius)] = POSITIVE
    cls[nearest_distance > params.negative_radius] = NEGATIVE

    target = people[nearest]  # (N, 2)
    offsets = global_to_canonical(
        r, phi, np.hypot(*target.T), np.arctan2(target[:, 1], target[:, 0])
    )
    reg = np.where(_regression_mask(cls)[:, None], np.stack(offsets, axis=1), 0.0)
    return Targets(cls, reg.astype(np.float32))


def make_pseudo_targets(
    scan_r: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    labels: PseudoLabels,
    *,
    params: TargetParams = DEFAULT_PARAMS,
) -> Targets:
    """Targets from pseudo-labels: far from every label is not known to be background.

    Points that would be negatives are ignored instead; the labels' negatives (outside
    every box) become the negatives, whatever they would have been.
    """
    targets = make_targets(scan_r, scan_phi, labels.locations, params=params)
    cls = np.where(targets.cls == NEGATIVE, IGNORED, targets.cls).astype(np.int8)
    cls[labels.negative] = NEGATIVE
    reg = np.where(_regression_mask(cls)[:, None], targets.reg, 0.0).astype(np.float32)
    return Targets(cls, reg)


def label_quality(pseudo: Targets, truth: Targets) -> tuple[float, float]:
    """(TPR, TNR) of pseudo-label classes against ground-truth ones, as the paper's Table I.

    The release's ``analyze_pseudo_labels``: TPR is the share of pseudo positives whose true
    class is positive or regression-only; TNR the share of pseudo negatives whose true
    class is negative or regression-only. Both are shares of the labels trained on (how
    many are right), not of the true classes; NaN where there are no such labels. Arrays
    of any matching shape: stack frames to rate a split.
    """
    positives = pseudo.cls == POSITIVE
    negatives = pseudo.cls == NEGATIVE
    true_positive = np.count_nonzero(positives & np.isin(truth.cls, (POSITIVE, REGRESSION_ONLY)))
    true_negative = np.count_nonzero(negatives & np.isin(truth.cls, (NEGATIVE, REGRESSION_ONLY)))
    n_positive, n_negative = np.count_nonzero(positives), np.count_nonzero(negatives)
    tpr = true_positive / n_positive if n_positive else float("nan")
    tnr = true_negative / n_negative if n_negative else float("nan")
    return tpr, tnr
