"""Pseudo-labels from camera person boxes (SPEC 5, paper III): person locations and negatives.

Per camera: keep confident, upright, unoccluded boxes; in each, take the scan points that
project into its bottom half, split them by range into a close and a far cluster (2-means)
and mean-shift from the close cluster to the person's location. Points a camera sees
outside all of its (widened) boxes are negatives. The numbers are those of the release's
``generate_pseudo_labels``; the docstrings say where this module differs from it.

Without ground truth (every real robot) the trainer's gate and the edge's probation score
detections against these labels, and only inside the views of the cameras whose boxes came
with the frame, where the labels say anything (``pseudo_truth``, ``in_frame_views``).

Ranges are expected as the networks see them, no-returns padded to 29.99 m
(``common.perception.cutout.sanitize_ranges``): padded points lie beyond ``max_range`` and so never
join a label, but, as in the release, they may be negatives. Non-finite or non-positive
ranges are never label points either.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from common.data.frame import VISIBLE_MIN_POINTS, Frame, GroundTruth
from common.data.geometry import polar_to_xy
from common.data.sensors import Rig, in_camera_views, project_scan
from common.perception.cutout import sanitize_ranges


class PseudoLabelParams(BaseModel):
    """The paper's thresholds (T_c, T_AR, T_o) and the release's clustering constants."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_score: float = Field(0.75, ge=0.0, le=1.0, description="T_c: keep boxes scoring above")
    max_aspect_ratio: float = Field(0.45, gt=0.0, description="T_AR: keep boxes with w/h below")
    max_overlap: float = Field(0.4, gt=0.0, description="T_o: keep boxes overlapping less")
    max_range: float = Field(20.0, gt=0.0, description="label points lie closer than this, m")
    mean_shift_radius: float = Field(0.5, gt=0.0, description="circular kernel radius, m")
    widen: float = Field(0.1, ge=0.0, description="negatives: box widened by this * w each side")
    tolerance: float = Field(0.1, gt=0.0, description="2-means and mean shift converge, m")
    max_iterations: int = Field(100, ge=1, description="of 2-means and mean shift, then fail")
    unseen_negative: bool = Field(
        False,
        description="the release's rule: points no camera sees are negatives too (right only "
        "for a 360-degree panorama; kept to measure what it costs a forward camera)",
    )


DEFAULT_PARAMS = PseudoLabelParams()


class PseudoLabels(NamedTuple):
    locations: np.ndarray  # (P, 2) float32, person positions in the scan frame
    boxes: np.ndarray  # (P, 4) float32, the box of each label, in its camera's pixels
    negative: np.ndarray  # (N,) bool, scan points to train as background
    scores: np.ndarray  # (P,) float32, the score of each label's box
    camera: np.ndarray  # (P,) int64, index of each label's camera in the views given


class CameraView(NamedTuple):
    """One camera's look at the scan: where each point lands and the boxes it detected."""

    pixel_uv: np.ndarray  # (N, 2) float, u right, v down
    in_view: np.ndarray  # (N,) bool, points in front of the camera and inside the image
    boxes: np.ndarray  # (M, 4) float, x1 y1 x2 y2 pixels
    scores: np.ndarray  # (M,) float


class ConvergenceError(RuntimeError):
    """2-means or mean shift did not settle within the iteration bound."""


def box_sizes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Widths and heights (M,) of boxes (M, 4), in the release's inclusive convention (+1)."""
    return boxes[:, 2] - boxes[:, 0] + 1.0, boxes[:, 3] - boxes[:, 1] + 1.0


def overlap_ratios(boxes: np.ndarray) -> np.ndarray:
    """(M,) the largest intersection with any other box over the box's own area (+1 convention).

    The ratio is not symmetric: a small box inside a large one overlaps it fully, the large
    one only by the small one's share.
    """
    x1, y1, x2, y2 = (boxes[:, k] for k in range(4))
    inter_w = np.maximum(0.0, np.minimum(x2[:, None], x2) - np.maximum(x1[:, None], x1) + 1.0)
    inter_h = np.maximum(0.0, np.minimum(y2[:, None], y2) - np.maximum(y1[:, None], y1) + 1.0)
    inter = inter_w * inter_h  # (M, M)
    np.fill_diagonal(inter, 0.0)
    w, h = box_sizes(boxes)
    return inter.max(axis=1, initial=0.0) / (w * h)


def select_boxes(
    boxes: np.ndarray, scores: np.ndarray, params: PseudoLabelParams = DEFAULT_PARAMS
) -> np.ndarray:
    """(M,) True for boxes confident, upright and unoccluded enough to locate a person."""
    w, h = box_sizes(boxes)
    return (
        (scores > params.min_score)
        & (w / h < params.max_aspect_ratio)
        & (overlap_ratios(boxes) < params.max_overlap)
    )


def label_candidates(ranges: np.ndarray, max_range: float) -> np.ndarray:
    """(N,) True for ranges that may join a label: finite, positive and below max_range."""
    return np.isfinite(ranges) & (ranges > 0.0) & (ranges < max_range)


def points_in_boxes(pixel_uv: np.ndarray, boxes: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(M, N) True where usable point n projects strictly inside the bottom half of box m.

    The bottom half, where the legs are at the scan's height, cuts out most of what stands
    behind a person's upper body.
    """
    u, v = pixel_uv[:, 0], pixel_uv[:, 1]  # (N,)
    x1, y1, x2, y2 = (boxes[:, k, None] for k in range(4))  # (M, 1)
    inside = (u > x1) & (u < x2) & (v > 0.5 * (y1 + y2)) & (v < y2)  # (M, N)
    return inside & usable


def split_close_far(
    ranges: np.ndarray, tolerance: float = 0.1, max_iterations: int = 100
) -> np.ndarray:
    """(K,) True for the close cluster of a 2-means on ranges (K,), K >= 1.

    Centres start at the smallest and largest range; a point joins the nearer centre (on a
    tie the far one); stop once neither centre moved more than tolerance (the release's
    test; its iteration bound is never counted, ours raises).
    The close cluster is empty only when all ranges are equal.
    """
    close_centre, far_centre = float(ranges.min()), float(ranges.max())
    for _ in range(max_iterations):
        close = np.abs(ranges - close_centre) < np.abs(ranges - far_centre)  # (K,)
        # The farthest point always joins the far centre, so only the close one can be empty.
        new_close = float(ranges[close].mean()) if close.any() else close_centre
        new_far = float(ranges[~close].mean())
        moved = max(abs(new_close - close_centre), abs(new_far - far_centre))
        close_centre, far_centre = new_close, new_far
        if moved <= tolerance:
            return close
    raise ConvergenceError(f"2-means on {len(ranges)} ranges unsettled after {max_iterations}")


def seed_point(points_xy: np.ndarray, close: np.ndarray) -> np.ndarray:
    """The point (2,) of points_xy (K, 2) nearest the close cluster's mean.

    With no close cluster (all ranges equal) the mean of all points stands in; the release
    takes a NaN mean there and so its first point.
    """
    cluster = points_xy[close] if close.any() else points_xy
    distance = np.linalg.norm(points_xy - cluster.mean(axis=0), axis=1)  # (K,)
    return points_xy[np.argmin(distance)]


def mean_shift(
    points_xy: np.ndarray,
    start: np.ndarray,
    radius: float = 0.5,
    tolerance: float = 0.1,
    max_iterations: int = 100,
) -> np.ndarray:
    """Flat-kernel mean shift over points_xy (K, 2) from start (2,), one of the points.

    Each step moves to the mean of the points strictly within radius; it stops after a step
    of at most tolerance. The kernel is never empty: it starts on a point, and the mean of
    points within radius of a centre has one of them within radius.
    """
    centre = start
    for _ in range(max_iterations):
        near = np.linalg.norm(points_xy - centre, axis=1) < radius  # (K,)
        shifted = points_xy[near].mean(axis=0)
        moved = float(np.linalg.norm(shifted - centre))
        centre = shifted
        if moved <= tolerance:
            return centre
    raise ConvergenceError(
        f"mean shift over {len(points_xy)} points unsettled after {max_iterations}"
    )


def locate_person(
    points_xy: np.ndarray, ranges: np.ndarray, params: PseudoLabelParams = DEFAULT_PARAMS
) -> np.ndarray:
    """The person's position (2,) from the points (K, 2), ranges (K,) inside one box."""
    close = split_close_far(ranges, params.tolerance, params.max_iterations)
    return mean_shift(
        points_xy,
        seed_point(points_xy, close),
        params.mean_shift_radius,
        params.tolerance,
        params.max_iterations,
    )


def in_widened_boxes(pixel_u: np.ndarray, boxes: np.ndarray, widen: float) -> np.ndarray:
    """(N,) True where u lies strictly inside some box widened by widen * w on each side.

    Only u counts (the release's rule): a point below or above a box still belongs to it.
    """
    w, _ = box_sizes(boxes)
    left, right = boxes[:, 0] - widen * w, boxes[:, 2] + widen * w  # (M,)
    inside = (pixel_u[:, None] > left) & (pixel_u[:, None] < right)  # (N, M)
    return np.any(inside, axis=1)


def deduplicate(
    locations: np.ndarray, scores: np.ndarray, camera: np.ndarray, radius: float
) -> np.ndarray:
    """(P,) True for labels to keep when cameras overlap: one label per person.

    Strongest box first, a label is dropped when a kept label of another camera lies
    strictly within radius (the mean-shift radius: such labels mean-shifted onto the same
    points). Labels of one camera are kept as the release keeps them.
    """
    gap = np.linalg.norm(locations[:, None, :] - locations[None, :, :], axis=-1)  # (P, P)
    rivals = (gap < radius) & (camera[:, None] != camera[None, :])  # (P, P)
    keep = np.zeros(len(locations), dtype=bool)
    for i in np.argsort(-scores, kind="stable"):
        keep[i] = not np.any(rivals[i] & keep)
    return keep


def _checked_view(raw: tuple[np.ndarray, ...], n: int) -> CameraView:
    """A view as float64 arrays of consistent shapes; points without a finite pixel unseen."""
    view = CameraView(*raw)
    uv = np.asarray(view.pixel_uv, dtype=np.float64)
    in_view = np.asarray(view.in_view, dtype=bool)
    boxes = np.asarray(view.boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(view.scores, dtype=np.float64).reshape(-1)
    if uv.shape != (n, 2) or in_view.shape != (n,) or scores.shape != (len(boxes),):
        raise ValueError(
            f"a view of {n} points needs pixel_uv ({n}, 2), in_view ({n},), boxes (M, 4) and "
            f"scores (M,), got {uv.shape}, {in_view.shape}, {boxes.shape}, {scores.shape}"
        )
    return CameraView(uv, in_view & np.isfinite(uv).all(axis=1), boxes, scores)


def _labels_in_view(
    points_xy: np.ndarray,
    ranges: np.ndarray,
    usable: np.ndarray,
    view: CameraView,
    params: PseudoLabelParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Locations (L, 2) and box indices (L,) of the selected boxes of one view with a label."""
    selected = np.flatnonzero(select_boxes(view.boxes, view.scores, params))  # (S,)
    inside = points_in_boxes(view.pixel_uv, view.boxes[selected], usable)  # (S, N)
    found = [
        (locate_person(points_xy[mask], ranges[mask], params), box)
        for box, mask in zip(selected, inside, strict=True)
        if np.count_nonzero(mask) >= 2
    ]
    if not found:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    locations, indices = zip(*found, strict=True)
    return np.stack(locations), np.array(indices, dtype=np.int64)


def generate_pseudo_labels_multi(
    scan_r: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    *,
    params: PseudoLabelParams = DEFAULT_PARAMS,
) -> PseudoLabels:
    """Pseudo-labels of one scan (N,) from any number of cameras' ``CameraView``s.

    Labels come from every camera, deduplicated across cameras (``deduplicate``). A point
    is negative when some camera sees it and no camera that sees it has it inside a
    widened box: a person one camera detects is not background because another camera,
    seeing the same point, missed them.
    """
    ranges = np.asarray(scan_r, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # inf * cos(pi / 2); such points are never used
        points_xy = polar_to_xy(ranges, np.asarray(scan_phi, dtype=np.float64))  # (N, 2)
    candidates = label_candidates(ranges, params.max_range)  # (N,)
    seen = np.zeros(len(ranges), dtype=bool)
    claimed = np.zeros(len(ranges), dtype=bool)
    locations, boxes, scores = [np.zeros((0, 2))], [np.zeros((0, 4))], [np.zeros(0)]
    camera = [np.zeros(0, dtype=np.int64)]
    for c, raw in enumerate(views):
        view = _checked_view(raw, len(ranges))
        found_xy, found = _labels_in_view(
            points_xy, ranges, candidates & view.in_view, view, params
        )
        locations.append(found_xy)
        boxes.append(view.boxes[found])
        scores.append(view.scores[found])
        camera.append(np.full(len(found), c, dtype=np.int64))
        seen |= view.in_view
        claimed |= view.in_view & in_widened_boxes(view.pixel_uv[:, 0], view.boxes, params.widen)
    # Without any view nothing is known about the frame, under either rule.
    negative = ~claimed if params.unseen_negative and len(views) else seen & ~claimed
    labels = PseudoLabels(
        locations=np.concatenate(locations).astype(np.float32),
        boxes=np.concatenate(boxes).astype(np.float32),
        negative=negative,
        scores=np.concatenate(scores).astype(np.float32),
        camera=np.concatenate(camera),
    )
    keep = deduplicate(labels.locations, labels.scores, labels.camera, params.mean_shift_radius)
    return labels._replace(
        locations=labels.locations[keep],
        boxes=labels.boxes[keep],
        scores=labels.scores[keep],
        camera=labels.camera[keep],
    )


def generate_pseudo_labels(
    scan_r: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    pixel_uv: npt.ArrayLike,
    boxes: npt.ArrayLike,
    scores: npt.ArrayLike,
    visible: npt.ArrayLike | None = None,
    *,
    params: PseudoLabelParams = DEFAULT_PARAMS,
) -> PseudoLabels:
    """Pseudo-labels of one scan (N,) from one camera's boxes (M, 4) and scores (M,).

    pixel_uv (N, 2) is where each point projects; visible (N,) marks the points the camera
    sees (None: all of them, the release's 360-degree panorama). Points it does not see
    neither join labels nor become negatives.
    """
    uv = np.asarray(pixel_uv, dtype=np.float64)
    seen = np.ones(len(uv), dtype=bool) if visible is None else np.asarray(visible, dtype=bool)
    view = CameraView(uv, seen, np.asarray(boxes), np.asarray(scores))
    return generate_pseudo_labels_multi(scan_r, scan_phi, [view], params=params)


def pseudo_labels_for_frame(
    frame: Frame, rig: Rig, *, params: PseudoLabelParams = DEFAULT_PARAMS
) -> PseudoLabels:
    """Pseudo-labels of a recorded frame: its scan projected into the cameras of its boxes.

    Only cameras with boxes paired to the frame take part: without them nothing is known
    about what the camera saw, so its view yields neither labels nor negatives. Labels'
    ``camera`` indexes ``frame.boxes``.
    """
    scan = frame.scan
    ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max)  # (N,)
    angles = scan.angles()
    cameras = [rig.camera(boxes.camera) for boxes in frame.boxes]
    pixel_uv, in_view = project_scan(cameras, ranges, angles)  # (C, N, 2), (C, N)
    views = [
        CameraView(uv, seen, boxes.boxes, boxes.scores)
        for uv, seen, boxes in zip(pixel_uv, in_view, frame.boxes, strict=True)
    ]
    return generate_pseudo_labels_multi(ranges, angles, views, params=params)


# ---------------------------------------------------------------- pseudo-labels as truth


def in_frame_views(frame: Frame, rig: Rig, xy: npt.ArrayLike) -> np.ndarray:
    """(N,) whether each scan-plane point (N, 2) lies in the view of a camera whose boxes
    came with the frame: outside them the frame's pseudo-labels know nothing."""
    cameras = [rig.camera(b.camera) for b in frame.boxes]
    return in_camera_views(cameras, np.asarray(xy, dtype=np.float64).reshape(-1, 2))


def pseudo_truth(
    frame: Frame, rig: Rig, *, params: PseudoLabelParams = DEFAULT_PARAMS
) -> GroundTruth:
    """The frame's pseudo-labels inside its cameras' views, as visible people to score
    detections against (a proxy for truth, never the truth)."""
    located = pseudo_labels_for_frame(frame, rig, params=params).locations  # (P, 2)
    located = located[in_frame_views(frame, rig, located)]
    return GroundTruth(
        stamp_ns=frame.scan.stamp_ns,
        ids=np.arange(len(located), dtype=np.int64),
        xy=located.astype(np.float32),
        num_points=np.full(len(located), VISIBLE_MIN_POINTS, dtype=np.int32),
    )
