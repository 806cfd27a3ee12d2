"""From per-beam network outputs to person detections (SPEC 4): votes and greedy NMS."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.spatial import KDTree

from common.data.geometry import canonical_to_global, polar_to_xy


class Detections(NamedTuple):
    xy: np.ndarray  # (D, 2) float64, in the frame of the scan's bearings
    scores: np.ndarray  # (D,) descending
    instance_mask: np.ndarray  # (N,) int32, 1 + index of the detection a beam belongs to, or 0


def vote_positions(
    scan_r: npt.ArrayLike, scan_phi: npt.ArrayLike, reg: npt.ArrayLike
) -> np.ndarray:
    """The position (N, 2) each beam (N,) votes for with its canonical offsets (N, 2)."""
    offsets = np.asarray(reg, dtype=np.float64)
    r, phi = canonical_to_global(scan_r, scan_phi, offsets[:, 0], offsets[:, 1])
    return polar_to_xy(r, phi)


def _neighbours(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the points (N, 2) strictly within radius of each, itself included:
    (indptr (N+1,), indices (P,)). Non-finite points have none, not even themselves.

    Distances are the release's sqrt(dx^2 + dy^2) < radius, so ties resolve as there; the
    tree only proposes candidates, with a margin against its own rounding.
    """
    finite = np.flatnonzero(np.isfinite(points).all(axis=1))  # (F,)
    candidates = KDTree(points[finite]).query_pairs(
        radius * (1.0 + 1e-9) + 1e-12, output_type="ndarray"
    )  # (C, 2), first < second
    a, b = finite[candidates[:, 0]], finite[candidates[:, 1]]
    diff = points[a] - points[b]  # (C, 2)
    close = np.sqrt(np.square(diff[:, 0]) + np.square(diff[:, 1])) < radius
    a, b = a[close], b[close]
    rows = np.concatenate([a, b, finite])
    cols = np.concatenate([b, a, finite])
    by_row = np.argsort(rows, kind="stable")
    indptr = np.searchsorted(rows[by_row], np.arange(len(points) + 1))
    return indptr, cols[by_row]


def postprocess(
    scan_r: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    cls_prob: npt.ArrayLike,
    reg: npt.ArrayLike,
    min_dist: float = 0.5,
) -> Detections:
    """Greedy NMS over every beam's vote, strongest first; each survivor is a detection.

    A vote survives unless a stronger survivor lies within min_dist (no score threshold).
    As in the release's ``nms_predicted_center``, a beam's instance is the weakest detection
    within min_dist of its vote (each survivor claims its neighbours, overwriting claims of
    stronger ones), so every beam with a finite vote belongs to one; a non-finite vote
    becomes a detection of its own and keeps instance 0. Equal scores go in beam order.
    """
    votes = vote_positions(scan_r, scan_phi, reg)  # (N, 2)
    scores = np.asarray(cls_prob).reshape(-1)  # (N,)
    if scores.shape != (len(votes),):
        raise ValueError(f"cls_prob must hold one score per beam, got {scores.shape}")
    order = np.argsort(-scores, kind="stable")  # (N,)
    ranked = votes[order]
    indptr, neighbours = _neighbours(ranked, min_dist)  # in rank order

    suppressed = np.zeros(len(order), dtype=bool)
    ranked_instance = np.zeros(len(order), dtype=np.int32)
    kept: list[int] = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        claimed = neighbours[indptr[i] : indptr[i + 1]]
        suppressed[claimed] = True
        kept.append(i)
        ranked_instance[claimed] = len(kept)

    instance_mask = np.empty_like(ranked_instance)
    instance_mask[order] = ranked_instance
    return Detections(ranked[kept], scores[order[kept]], instance_mask)
