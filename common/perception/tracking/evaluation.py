"""Tracking metrics against the simulator's person ids: CLEAR-MOT (MOTA, MOTP, ID switches)
and IDF1 from motmetrics, HOTA (Luiten et al., IJCV 2021) as TrackEval computes it.

People are points, so a track and a person are compared by their distance: CLEAR-MOT and
IDF1 match within ``radius`` (0.5 m, the AP0.5 radius; MOTP is the mean distance of the
matches, in metres, lower is better); HOTA's similarity is ``max(0, 1 - d / (2 radius))``,
so its localisation thresholds alpha 0.05..0.95 run from 1.9 m down to 0.05 m and alpha 0.5
is the same 0.5 m.

Ground truth are the people the LiDAR sees (SPEC 7: at least 5 scan points within 0.5 m);
a track on a person it does not see (occluded, behind a wall: a track coasting through an
occlusion) is neither right nor wrong and is left out of that frame, as MOTChallenge's
evaluation drops tracker boxes on ignored people.

HOTA is not in motmetrics 1.4 and TrackEval's PyPI release requires opencv-python, which
clashes with the opencv-python-headless this project runs on; ``hota`` follows TrackEval's
``HOTA.eval_sequence`` step by step (``tests/common/perception/tracking/test_evaluation.py``
checks it on cases worked by hand).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

RADIUS_M = 0.5
HOTA_ALPHAS = np.arange(0.05, 0.99, 0.05)  # (19,) TrackEval's localisation thresholds
_EPS = np.finfo(float).eps
_CLEAR_METRICS = (
    "mota",
    "motp",
    "num_switches",
    "idf1",
    "num_false_positives",
    "num_misses",
    "num_objects",
    "mostly_tracked",
    "mostly_lost",
    "num_unique_objects",
)


@dataclass(frozen=True, eq=False)
class FrameTracks:
    """One scan: the people (truth) and the tracks, both in the scan frame."""

    truth_ids: np.ndarray  # (G,) int64
    truth_xy: np.ndarray  # (G, 2)
    truth_visible: np.ndarray  # (G,) bool
    track_ids: np.ndarray  # (H,) int64
    track_xy: np.ndarray  # (H, 2)


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise distances (A, B) of points (A, 2) and (B, 2)."""
    return np.linalg.norm(np.reshape(a, (-1, 1, 2)) - np.reshape(b, (1, -1, 2)), axis=2)


def scored_frame(frame: FrameTracks, radius: float = RADIUS_M) -> FrameTracks:
    """The frame as scored: visible people only, and without the tracks that match (one
    to one, within ``radius``) a person the LiDAR does not see and are near no person it
    sees."""
    visible = frame.truth_visible  # (G,)
    near_visible = (distances(frame.truth_xy[visible], frame.track_xy) <= radius).any(axis=0)
    candidates = np.flatnonzero(~near_visible)  # (H',) tracks that may be on hidden people
    keep_tracks = np.ones(len(frame.track_ids), dtype=bool)  # (H,)
    if (~visible).any() and len(candidates):
        d = distances(frame.truth_xy[~visible], frame.track_xy[candidates])  # (G_h, H')
        rows, cols = linear_sum_assignment(np.where(d <= radius, d, 1e9))
        keep_tracks[candidates[cols[d[rows, cols] <= radius]]] = False
    return FrameTracks(
        truth_ids=frame.truth_ids[visible],
        truth_xy=frame.truth_xy[visible],
        truth_visible=np.ones(int(visible.sum()), dtype=bool),
        track_ids=frame.track_ids[keep_tracks],
        track_xy=frame.track_xy[keep_tracks],
    )


def clear_mot(frames: Sequence[FrameTracks], radius: float = RADIUS_M) -> dict[str, float]:
    """MOTA, MOTP (m), ID switches, IDF1 and their counts over scored frames, by motmetrics."""
    import motmetrics  # an extra (rangeteach[trainer]): only this function needs it

    accumulator = motmetrics.MOTAccumulator(auto_id=True)
    for frame in frames:
        d = distances(frame.truth_xy, frame.track_xy)  # (G, H)
        accumulator.update(
            frame.truth_ids.tolist(), frame.track_ids.tolist(), np.where(d <= radius, d, np.nan)
        )
    summary = motmetrics.metrics.create().compute(
        accumulator, metrics=list(_CLEAR_METRICS), name="all"
    )
    return {name: float(summary[name].iloc[0]) for name in _CLEAR_METRICS}


def similarity(truth_xy: np.ndarray, track_xy: np.ndarray, radius: float = RADIUS_M) -> np.ndarray:
    """HOTA's similarity (G, H) in [0, 1]: 1 at the same spot, 0.5 at ``radius``."""
    return np.clip(1.0 - distances(truth_xy, track_xy) / (2.0 * radius), 0.0, 1.0)


def hota(frames: Sequence[FrameTracks], radius: float = RADIUS_M) -> dict[str, float]:
    """HOTA, DetA, AssA and LocA averaged over the alphas, as TrackEval's HOTA metric."""
    gt_index = _index(np.concatenate([f.truth_ids for f in frames] or [np.zeros(0, np.int64)]))
    tr_index = _index(np.concatenate([f.track_ids for f in frames] or [np.zeros(0, np.int64)]))
    n_gt_dets = sum(len(f.truth_ids) for f in frames)
    n_tr_dets = sum(len(f.track_ids) for f in frames)
    if n_gt_dets == 0 or n_tr_dets == 0:
        zero = 1.0 if n_gt_dets == n_tr_dets == 0 else 0.0
        return {"HOTA": zero, "DetA": zero, "AssA": zero, "LocA": 1.0}
    per_frame = [
        (
            np.searchsorted(gt_index, f.truth_ids),
            np.searchsorted(tr_index, f.track_ids),
            similarity(f.truth_xy, f.track_xy, radius),
        )
        for f in frames
    ]
    potential = np.zeros((len(gt_index), len(tr_index)))
    gt_count = np.zeros((len(gt_index), 1))
    tr_count = np.zeros((1, len(tr_index)))
    for g, t, sim in per_frame:
        denominator = sim.sum(0)[None, :] + sim.sum(1)[:, None] - sim  # (G, H)
        sim_iou = np.where(denominator > _EPS, sim / np.maximum(denominator, _EPS), 0.0)
        potential[g[:, None], t[None, :]] += sim_iou
        gt_count[g] += 1
        tr_count[0, t] += 1
    alignment = potential / (gt_count + tr_count - potential)  # (IDs_gt, IDs_tr)
    n_alphas = len(HOTA_ALPHAS)
    tp, loc_sum = np.zeros(n_alphas), np.zeros(n_alphas)
    matches = np.zeros((n_alphas, len(gt_index), len(tr_index)))
    for g, t, sim in per_frame:
        if not len(g) or not len(t):
            continue
        score = alignment[g[:, None], t[None, :]] * sim
        rows, cols = linear_sum_assignment(-score)
        for a, alpha in enumerate(HOTA_ALPHAS):
            ok = sim[rows, cols] >= alpha - _EPS
            tp[a] += ok.sum()
            loc_sum[a] += sim[rows[ok], cols[ok]].sum()
            matches[a, g[rows[ok]], t[cols[ok]]] += 1
    fn, fp = n_gt_dets - tp, n_tr_dets - tp
    ass_a = np.array(
        [
            (m * (m / np.maximum(1.0, gt_count + tr_count - m))).sum() / max(1.0, tp_a)
            for m, tp_a in zip(matches, tp, strict=True)
        ]
    )
    det_a = tp / np.maximum(1.0, tp + fn + fp)
    loc_a = np.maximum(_EPS, loc_sum) / np.maximum(_EPS, tp)
    return {
        "HOTA": float(np.sqrt(det_a * ass_a).mean()),
        "DetA": float(det_a.mean()),
        "AssA": float(ass_a.mean()),
        "LocA": float(loc_a.mean()),
    }


def track_metrics(frames: Sequence[FrameTracks], radius: float = RADIUS_M) -> dict[str, float]:
    """CLEAR-MOT, IDF1 and HOTA over raw frames (``scored_frame`` applied here)."""
    scored = [scored_frame(f, radius) for f in frames]
    return {**clear_mot(scored, radius), **hota(scored, radius)}


def _index(ids: np.ndarray) -> np.ndarray:
    """The sorted unique ids (K,): their positions are the metric's contiguous indices."""
    return np.unique(ids)
