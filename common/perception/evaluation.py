"""Detection precision/recall, AP, peak F1 and EER as the paper's release computes them (SPEC 7).

Detections are accepted one at a time by descending score; after each acceptance, the true
positives are the size of a maximum one-to-one matching, per frame, between accepted detections
and ground truth within the association radius. The release re-solves a 0/1-cost assignment of the
whole frame at every acceptance; the matching size is the same, so this module grows it by one
augmenting-path search from the new detection instead (200k detections: well under a second).

Where SPEC 7's wording leaves room, this follows the release:
- ties in score are accepted later-input-first (the release reverses a stable ascending sort);
- a detection exactly on the radius matches, and the radius is rounded to float32 first;
- AP is the trapezoid over the curve's points only, with no point prepended at recall 0, so
  even perfect detections of G people score 1 - 1/G.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.data.frame import (
    VISIBLE_MIN_POINTS,
    VISIBLE_RADIUS,
    GroundTruth,
    Scan,
    count_points_near,
)
from common.data.geometry import polar_to_xy

DISTANCE_BANDS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, math.inf))  # m from the sensor
REPORT_RADII = (0.3, 0.5)  # m, the paper's AP0.3 and AP0.5


@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous: compare fields explicitly
class EvalResult:
    """One precision-recall curve, a point per accepted detection, and its summaries.

    ``ap``, ``peak_f1`` and ``eer`` are NaN when there is no ground truth and 0 when nothing is
    ever matched (including no detections). ``eer`` is the mean of precision and recall at the
    first point, from the first true positive on, where they are closest (the release's choice).
    """

    ap: float
    peak_f1: float
    eer: float
    precisions: np.ndarray  # (D,) float64
    recalls: np.ndarray  # (D,) float64, non-decreasing
    thresholds: np.ndarray  # (D,) the scores in acceptance order, non-increasing


def evaluate(
    dets_xy: np.ndarray,
    dets_cls: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    radius: float,
) -> EvalResult:
    """Curve over detections xy (D, 2), scores (D,), frame ids (D,) against truth (G, 2), (G,)."""
    gains = matching_gains(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius)  # (D,)
    order = acceptance_order(dets_cls)  # (D,)
    return _curve(dets_cls, order, gains[order], len(gts_xy))


def acceptance_order(dets_cls: np.ndarray) -> np.ndarray:
    """(D,) detections by descending score; ties later input first, as released."""
    return np.argsort(dets_cls, kind="stable")[::-1]


def matching_gains(
    dets_xy: np.ndarray,
    dets_cls: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    radius: float,
) -> np.ndarray:
    """(D,) in input order: 1 where accepting the detection grows its frame's matching.

    A frame's gains depend only on its own detections' order, so they hold for any set of
    frames these are drawn from (a bootstrap resample): ``ap_of_gains`` then gives what
    ``evaluate`` would on the draw, without matching again.
    """
    _check_inputs(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame)
    order = acceptance_order(dets_cls)
    indptr, neighbours = _neighbours_within(dets_xy, dets_frame, gts_xy, gts_frame, radius)
    gains = np.empty(len(order), dtype=np.int64)
    gains[order] = _matching_gains(order, indptr, neighbours, len(gts_xy))
    return gains


def ap_of_gains(dets_cls: np.ndarray, gains: np.ndarray, n_gts: int) -> float:
    """AP of detections (D,) whose matching gains (D,, input order) are known."""
    order = acceptance_order(dets_cls)
    return _curve(dets_cls, order, gains[order], n_gts).ap


def _curve(dets_cls: np.ndarray, order: np.ndarray, gains: np.ndarray, n_gts: int) -> EvalResult:
    """The curve of detections accepted in ``order`` (D,) with their gains (D,, that order)."""
    true_positives = np.cumsum(gains)  # (D,)
    precisions = true_positives / np.arange(1, len(order) + 1)
    # Without ground truth recall is undefined: NaN, as in the release.
    recalls = true_positives / n_gts if n_gts else np.full(len(order), np.nan)
    ap, peak_f1, eer = _summarise(recalls, precisions, n_gts)
    return EvalResult(
        ap=ap,
        peak_f1=peak_f1,
        eer=eer,
        precisions=precisions,
        recalls=recalls,
        thresholds=dets_cls[order],
    )


def evaluate_by_distance(
    dets_xy: np.ndarray,
    dets_cls: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    radius: float,
    bands: Sequence[tuple[float, float]] = DISTANCE_BANDS,
) -> dict[str, EvalResult]:
    """One curve per band of range [lo, hi) from the sensor, keyed "lo-hi m".

    Detections and ground truth each go to the band of their own range, so a detection just
    inside a band edge whose person is just outside counts as a false positive in one band and a
    miss in the other; bands narrower than a few radii exaggerate this.
    """
    det_range = np.hypot(dets_xy[:, 0], dets_xy[:, 1])  # (D,)
    gt_range = np.hypot(gts_xy[:, 0], gts_xy[:, 1])  # (G,)
    results = {}
    for lo, hi in bands:
        d = (det_range >= lo) & (det_range < hi)
        g = (gt_range >= lo) & (gt_range < hi)
        results[f"{lo:g}-{hi:g} m"] = evaluate(
            dets_xy[d], dets_cls[d], dets_frame[d], gts_xy[g], gts_frame[g], radius
        )
    return results


def filter_visible(
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    num_points: np.ndarray,
    min_points: int = VISIBLE_MIN_POINTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Keep people with at least min_points scan points near them -> xy (G', 2), frame (G',).

    Detections of the dropped people then count as false positives, as in the release.
    """
    keep = num_points >= min_points  # (G,)
    return gts_xy[keep], gts_frame[keep]


def count_scan_points(
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    scans: Sequence[Scan],
    radius: float = VISIBLE_RADIUS,
) -> np.ndarray:
    """Valid scan points within radius of each person (G,) int32; gts_frame indexes scans."""
    counts = np.zeros(len(gts_xy), dtype=np.int32)
    for frame in np.unique(gts_frame).tolist():
        scan = scans[frame]
        valid = scan.valid()
        points = polar_to_xy(scan.ranges[valid], scan.angles()[valid])  # (N', 2)
        mine = gts_frame == frame
        counts[mine] = count_points_near(gts_xy[mine], points, radius)
    return counts


def stack_detections(
    detections: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame (xy (D_f, 2), scores (D_f,)) -> xy (D, 2), scores (D,), frame (D,) = list index."""
    xy = np.concatenate([np.reshape(d[0], (-1, 2)) for d in detections] or [np.zeros((0, 2))])
    cls = np.concatenate([np.ravel(d[1]) for d in detections] or [np.zeros(0)])
    frame = np.repeat(np.arange(len(detections)), [len(d[1]) for d in detections])
    return xy, cls, frame


def stack_truth(truths: Sequence[GroundTruth]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame truth -> xy (G, 2), frame (G,) = list index, num_points (G,)."""
    xy = np.concatenate([t.xy for t in truths] or [np.zeros((0, 2))])
    frame = np.repeat(np.arange(len(truths)), [len(t.ids) for t in truths])
    num_points = np.concatenate([t.num_points for t in truths] or [np.zeros(0, dtype=np.int32)])
    return xy, frame, num_points


def ap_report(
    detections: Sequence[tuple[np.ndarray, np.ndarray]],
    truths: Sequence[GroundTruth],
    radii: Sequence[float] = REPORT_RADII,
) -> dict[str, float]:
    """AP, peak F1 and EER per radius over aligned per-frame detections and truth.

    Keys are "AP0.3", "peak_F1_0.3", "EER_0.3", ... as fractions; only visible people count.
    """
    if len(detections) != len(truths):
        raise ValueError(f"{len(detections)} frames of detections but {len(truths)} of truth")
    dets_xy, dets_cls, dets_frame = stack_detections(detections)
    gts_xy, gts_frame = filter_visible(*stack_truth(truths))
    report = {}
    for radius in radii:
        result = evaluate(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, radius)
        report[f"AP{radius:g}"] = result.ap
        report[f"peak_F1_{radius:g}"] = result.peak_f1
        report[f"EER_{radius:g}"] = result.eer
    return report


def format_report(report: Mapping[str, float]) -> str:
    """One line, percentages, in the order the report was built."""
    return "  ".join(f"{key} {100.0 * value:.1f}" for key, value in report.items())


def _check_inputs(
    dets_xy: np.ndarray,
    dets_cls: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
) -> None:
    n_dets, n_gts = len(dets_cls), len(gts_frame)
    if dets_xy.shape != (n_dets, 2) or dets_frame.shape != (n_dets,):
        raise ValueError(f"detections: xy {dets_xy.shape}, frame {dets_frame.shape}, {n_dets=}")
    if gts_xy.shape != (n_gts, 2):
        raise ValueError(f"ground truth: xy {gts_xy.shape}, {n_gts=}")
    if np.isnan(dets_cls).any():
        raise ValueError("detection scores contain NaN: the acceptance order is undefined")


def _neighbours_within(
    dets_xy: np.ndarray,
    dets_frame: np.ndarray,
    gts_xy: np.ndarray,
    gts_frame: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Same-frame ground truth within radius of each detection, as CSR: indptr (D+1,), gt (E,)."""
    gt_order = np.argsort(gts_frame, kind="stable")  # (G,)
    sorted_frames = gts_frame[gt_order]  # (G,)
    first = np.searchsorted(sorted_frames, dets_frame, side="left")  # (D,)
    count = np.searchsorted(sorted_frames, dets_frame, side="right") - first  # (D,)
    det_of_pair = np.repeat(np.arange(len(dets_frame)), count)  # (P,) every same-frame pair
    rank_in_frame = np.arange(len(det_of_pair)) - (np.cumsum(count) - count)[det_of_pair]  # (P,)
    gt_of_pair = gt_order[first[det_of_pair] + rank_in_frame]  # (P,)
    diff = np.asarray(dets_xy, np.float64)[det_of_pair] - np.asarray(gts_xy, np.float64)[gt_of_pair]
    # The release compares cdist's sqrt(dx^2 + dy^2) with a float32 radius, inclusive.
    near = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) <= float(np.float32(radius))
    per_det = np.bincount(det_of_pair[near], minlength=len(dets_frame))  # (D,)
    return np.concatenate([[0], np.cumsum(per_det)]), gt_of_pair[near]


def _matching_gains(
    order: np.ndarray, indptr: np.ndarray, neighbours: np.ndarray, n_gts: int
) -> np.ndarray:
    """(D,) 1 where accepting order[k] grows its frame's maximum matching, else 0.

    A maximum matching stays maximum when a vertex joins unless an augmenting path starts at the
    newcomer (Berge), so one search per acceptance suffices. Frames never share ground truth,
    so one owner table serves all of them.
    """
    ptr, flat = indptr.tolist(), neighbours.tolist()
    adjacency = [flat[a:b] for a, b in itertools.pairwise(ptr)]
    owner = [-1] * n_gts  # detection matched to each ground truth person
    gains = np.zeros(len(order), dtype=np.int64)
    dets = order.tolist()
    for step in np.flatnonzero(np.diff(indptr)[order] > 0).tolist():
        gains[step] = _augment(dets[step], adjacency, owner, set())
    return gains


def _augment(det: int, adjacency: list[list[int]], owner: list[int], seen: set[int]) -> bool:
    """Kuhn's search: match det, re-matching owners along an alternating path if needed."""
    for gt in adjacency[det]:
        if gt in seen:
            continue
        seen.add(gt)
        if owner[gt] < 0 or _augment(owner[gt], adjacency, owner, seen):
            owner[gt] = det
            return True
    return False


def _summarise(
    recalls: np.ndarray, precisions: np.ndarray, n_gts: int
) -> tuple[float, float, float]:
    """AP, peak F1 and EER of one curve."""
    if n_gts == 0:
        return math.nan, math.nan, math.nan
    hits = np.flatnonzero(precisions > 0)  # precision and recall leave 0 together, at the first TP
    if not len(hits):  # the release raises here; nothing matched is plainly 0
        return 0.0, 0.0, 0.0
    ap = float(np.trapezoid(precisions, recalls))  # sklearn's auc, as the release; 1 point: 0
    f1 = 2.0 * precisions * recalls / np.clip(precisions + recalls, 1e-16, 2.0 + 1e-16)
    p, r = precisions[hits[0] :], recalls[hits[0] :]
    k = int(np.argmin(np.abs(p - r)))
    return ap, float(np.max(f1)), float((p[k] + r[k]) / 2.0)
