"""A simulated image person detector (Faster R-CNN-like) for any camera of the rig.

Each body is a grid of samples: rows from the feet (z = 0) to the top of the head, columns
at -r, 0, +r across the shoulders, perpendicular to the viewing ray. A sample is visible
when it projects into the image and the 3D ray from the camera centre to it misses every
wall, every nearer person (an upright cylinder), every round obstacle up to its height and
every table box. The visible samples, refined where visibility changes between two
samples, give the modal (visible-extent) box and the visible fraction. The detector then
misses small and occluded people, scores, jitters, duplicates and merges boxes, and adds
false positives: persistent confusers at ``World.person_like`` and random clutter.

The panorama is cut at u = 0 / width; a body straddling the cut keeps the side that is
wider in the image, truncated at that border, as a detector run on the stitched image does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.data.frame import BoxTruth, CameraBoxes
from common.data.geometry import Transform
from common.data.sensors import CameraModel, CylindricalCamera
from common.sim.people import Bodies
from common.sim.world import World


def _constant(values: np.ndarray) -> np.ndarray:
    values.setflags(write=False)
    return values


_BODY_ROWS = 8
_BODY_COLUMNS = 3
_ROW_LEVELS = _constant(np.linspace(0.0, 1.0, _BODY_ROWS))  # of the body height
_COLUMN_OFFSETS = _constant(np.array([-1.0, 0.0, 1.0]))  # of the body radius
_SAMPLE_INDEX = _constant(np.arange(_BODY_ROWS * _BODY_COLUMNS).reshape(_BODY_ROWS, _BODY_COLUMNS))
# Neighbouring samples (J, 2): vertical pairs, then horizontal pairs.
_NEIGHBOURS = _constant(
    np.concatenate(
        [
            np.stack([_SAMPLE_INDEX[:-1].ravel(), _SAMPLE_INDEX[1:].ravel()], axis=1),
            np.stack([_SAMPLE_INDEX[:, :-1].ravel(), _SAMPLE_INDEX[:, 1:].ravel()], axis=1),
        ]
    )
)
_CORNERS = _constant(_SAMPLE_INDEX[[0, -1]][:, [0, -1]].ravel())  # feet and head, both sides
# Sub-points between a visible and an invisible neighbour, as fractions of the way.
_REFINE_STEPS = _constant(np.arange(1, 6) / 6.0)
_RAY_END = 1.0 - 1e-6  # occluders must lie strictly before the sample
_PRUNE_MARGIN = 0.01  # m added to radii, keeps the bearing pruning conservative
_CONFUSER_RADIUS = 0.22
_CLUTTER_HEIGHT = (1.2, 1.9)
_CLUTTER_RADIUS = (0.15, 0.35)
_CLUTTER_MIN_DISTANCE = 1.0
_CLUTTER_WALL_GAP = 0.05
_FOV_PROBE_BEARINGS = 180
_FOV_PROBE_RANGE = 4.0
_FOV_PROBE_Z = 1.0
_SCORE_RANGE = (0.01, 0.999)
_LOW_FP_SCORES = (0.05, 0.75)
_HIGH_FP_SCORES = (0.75, 0.95)
_DUPLICATE_SCALE_STD = 0.1
_DUPLICATE_SCORE_FACTOR = (0.5, 0.9)


class DetectorModel(BaseModel):
    """How the image detector behaves; defaults follow Faster R-CNN on pedestrian data."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_recall: float = Field(0.95, gt=0.0, le=1.0, description="large, unoccluded person")
    min_height_px: float = Field(20.0, ge=0.0, description="box height with no recall left")
    full_height_px: float = Field(50.0, gt=0.0, description="box height from which recall is full")
    min_visible: float = Field(
        0.3, ge=0.0, lt=1.0, description="visible fraction below which nobody is found"
    )
    full_visible: float = Field(
        0.6, gt=0.0, le=1.0, description="visible fraction from which recall is full"
    )
    truncated_recall: float = Field(
        0.85, ge=0.0, le=1.0, description="recall factor for a body cut by the image border"
    )
    score_max: float = Field(0.97, gt=0.0, le=1.0, description="mean score of a clear, near person")
    score_full_height_px: float = Field(
        100.0, gt=0.0, description="box height from which size no longer lowers the score"
    )
    score_size_drop: float = Field(0.4, ge=0.0, le=1.0, description="score lost at min_height_px")
    score_occlusion_drop: float = Field(
        0.5, ge=0.0, le=1.0, description="score lost per unit of hidden fraction"
    )
    score_noise: float = Field(0.03, ge=0.0, le=0.5, description="std of the score")
    jitter: float = Field(0.03, ge=0.0, le=0.5, description="std of each box edge / box height")
    false_positives_per_frame: float = Field(
        0.3, ge=0.0, le=50.0, description="Poisson mean of clutter boxes per image"
    )
    fp_high_score_fraction: float = Field(
        0.15, ge=0.0, le=1.0, description="clutter boxes scoring above 0.75"
    )
    fp_on_wall_fraction: float = Field(0.5, ge=0.0, le=1.0, description="clutter placed on walls")
    fp_max_distance: float = Field(12.0, gt=1.0, description="farthest free-standing clutter, m")
    confuser_probability: float = Field(
        0.6, ge=0.0, le=1.0, description="per-frame detection rate of a clear person-like object"
    )
    confuser_score_gap: float = Field(
        0.08, ge=0.0, le=1.0, description="how much less a confuser scores than a person"
    )
    duplicate_probability: float = Field(
        0.03, ge=0.0, le=1.0, description="a second, shifted, lower-scored box"
    )
    duplicate_shift: float = Field(0.15, ge=0.0, le=1.0, description="std of its shift / height")
    merge_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="overlapping people at similar depth get one box"
    )
    merge_overlap: float = Field(
        0.4, gt=0.0, le=1.0, description="amodal intersection / smaller box area for a merge"
    )
    merge_depth_m: float = Field(0.8, ge=0.0, description="depth difference that allows a merge")

    @model_validator(mode="after")
    def _ordered(self) -> DetectorModel:
        if self.full_height_px <= self.min_height_px:
            raise ValueError("full_height_px must exceed min_height_px")
        if self.score_full_height_px <= self.min_height_px:
            raise ValueError("score_full_height_px must exceed min_height_px")
        if self.full_visible <= self.min_visible:
            raise ValueError("full_visible must exceed min_visible")
        return self


def lidar_from_world(camera: CameraModel, T_world_camera: Transform) -> Transform:
    """T_lidar_world of the LiDAR frame the camera's own T_camera_lidar implies.

    ``camera.project`` takes LiDAR-frame points; mapping world points through this frame
    makes it apply exactly the inverse of ``T_world_camera``.
    """
    return T_world_camera.compose(camera.transform).inverse()


@dataclass(frozen=True)
class _View:
    """One camera placed in the world."""

    camera: CameraModel
    T_lidar_world: Transform
    eye: np.ndarray  # (3,) camera centre in the world

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height

    @property
    def wraps(self) -> bool:
        """The panorama's u is an angle: a body can straddle u = 0 / width."""
        return isinstance(self.camera, CylindricalCamera)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2) and in-view mask (N,)."""
        return self.camera.project(self.T_lidar_world.apply(points_world))


@dataclass(frozen=True)
class _Occluders:
    """What can hide a body sample, each with the bodies (B) it may hide.

    The ``*_near`` masks come from bearing intervals seen from the eye: an occluder whose
    interval misses a body's (or that is behind it) is never ray-cast against it.
    """

    walls: np.ndarray  # (S, 4) x1 y1 x2 y2
    wall_near: np.ndarray  # (B, S) bool
    cylinders: np.ndarray  # (M, 5) x y radius z_bottom z_top: people, then round obstacles
    cylinder_near: np.ndarray  # (B, M) bool
    boxes: np.ndarray  # (K, 6) x_min y_min x_max y_max z_bottom z_top
    box_near: np.ndarray  # (B, K) bool


@dataclass(frozen=True)
class _Sightings:
    """What the camera sees of each body (people first, then confusers)."""

    boxes: np.ndarray  # (B, 4) modal box x1 y1 x2 y2 in the image, NaN when unseen
    amodal: np.ndarray  # (B, 4) box of the body's in-image extent, occluded parts too
    visible_fraction: np.ndarray  # (B,)
    depth: np.ndarray  # (B,) horizontal distance from the camera
    truncated: np.ndarray  # (B,) bool, the body continues past the image border


@dataclass(frozen=True)
class _Detections:
    boxes: np.ndarray  # (M, 4)
    scores: np.ndarray  # (M,)
    ids: np.ndarray  # (M,) int64, -1 for false positives

    @staticmethod
    def concat(parts: list[_Detections]) -> _Detections:
        return _Detections(
            np.concatenate([p.boxes for p in parts]).reshape(-1, 4),
            np.concatenate([p.scores for p in parts]),
            np.concatenate([p.ids for p in parts]).astype(np.int64),
        )


def detect_people(
    camera: CameraModel,
    T_world_camera: Transform,
    world: World,
    bodies: Bodies,
    model: DetectorModel,
    rng: np.random.Generator,
    stamp_ns: int,
) -> CameraBoxes:
    """The detector's boxes for one image, with the truth behind them.

    ``T_world_camera`` is the true camera pose; boxes carry the exposure stamp.
    """
    view = _View(camera, lidar_from_world(camera, T_world_camera), T_world_camera.translation)
    n_people = len(bodies.ids)
    confusers = world.person_like
    xy = np.concatenate([bodies.xy.reshape(-1, 2), confusers[:, :2]])
    height = np.concatenate([bodies.height, confusers[:, 2]])
    radius = np.concatenate([bodies.radius, np.full(len(confusers), _CONFUSER_RADIUS)])
    sight = _sight_bodies(view, world, xy, height, radius, n_people)

    seen = np.flatnonzero(sight.visible_fraction[:n_people] > 0)
    people = _detect_seen_people(sight, seen, bodies.ids, model, rng)
    confused = _detect_confusers(sight, n_people, model, rng)
    found = _with_duplicates(_Detections.concat([people, confused]), model, rng)
    found = _Detections.concat([found, _clutter(view, world, model, rng)])

    order = np.argsort(-found.scores, kind="stable")
    truth = BoxTruth(
        box_person_ids=found.ids[order],
        person_ids=bodies.ids[seen].astype(np.int64),
        person_boxes=_clip_boxes(sight.boxes[seen], view.width, view.height).astype(np.float32),
        visible_fraction=sight.visible_fraction[seen].astype(np.float32),
    )
    return CameraBoxes(
        stamp_ns=stamp_ns,
        camera=camera.name,
        boxes=_clip_boxes(found.boxes[order], view.width, view.height).astype(np.float32),
        scores=found.scores[order].astype(np.float32),
        truth=truth,
    )


# --- geometry: what the camera sees of each body -------------------------------------


def _sight_bodies(
    view: _View,
    world: World,
    xy: np.ndarray,
    height: np.ndarray,
    radius: np.ndarray,
    n_people: int,
) -> _Sightings:
    """Modal boxes and visible fractions of bodies (B,); the first n_people occlude."""
    n = len(xy)
    grid = _body_grid(view.eye[:2], xy, height, radius)  # (B, S, 3)
    samples = grid.shape[1]
    uv, in_view = view.project(grid.reshape(-1, 3))
    uv, in_view = uv.reshape(n, samples, 2), in_view.reshape(n, samples)

    occ = _occluders(world, xy, height, radius, n_people, view.eye)
    # Bodies with nothing in view need no ray casting.
    candidate = np.flatnonzero(in_view.any(axis=1))
    occluded = np.zeros((n, samples), dtype=bool)
    occluded[candidate] = _occluded(occ, view.eye, grid[candidate], candidate)
    visible = in_view & ~occluded  # (B, S)

    edges, exits = _refine_boundaries(view, occ, grid, visible, in_view, occluded, uv)
    boxes, split = _pixel_boxes(np.concatenate([_masked(uv, visible), edges], axis=2), view)
    return _Sightings(
        boxes=boxes,
        amodal=_pixel_boxes(_masked(uv, in_view), view)[0],
        visible_fraction=visible.mean(axis=1) if n else np.zeros(0),
        depth=np.linalg.norm(xy - view.eye[:2], axis=1),
        truncated=split | exits,
    )


def _masked(uv: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Pixels (B, S, 2) -> (B, 2, S), NaN where keep (B, S) is false.

    Pixel sets keep the samples on the last axis, where numpy reduces fast.
    """
    return np.where(keep[:, None, :], uv.transpose(0, 2, 1), np.nan)


def _body_grid(
    eye_xy: np.ndarray, xy: np.ndarray, height: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """Body samples (B, R*L, 3), row-major: rows feet to head, columns across the view."""
    ray = xy - eye_xy  # (B, 2)
    norm = np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-9)
    across = np.stack([-ray[:, 1], ray[:, 0]], axis=1) / norm[:, None]  # (B, 2)
    lateral = _COLUMN_OFFSETS[None, :] * radius[:, None]  # (B, L)
    grid = np.empty((len(xy), _BODY_ROWS, _BODY_COLUMNS, 3))
    grid[..., :2] = (xy[:, None, :] + lateral[..., None] * across[:, None, :])[:, None]
    grid[..., 2] = (height[:, None] * _ROW_LEVELS[None, :])[:, :, None]
    return grid.reshape(len(xy), _BODY_ROWS * _BODY_COLUMNS, 3)


def _occluders(
    world: World,
    xy: np.ndarray,
    height: np.ndarray,
    radius: np.ndarray,
    n_people: int,
    eye: np.ndarray,
) -> _Occluders:
    """Walls, people, round obstacles and tables, with the bodies (B) each may hide.

    Bodies are (B,) xy, height, radius; the first n_people are people and occlude.
    """
    n, tables = len(xy), world.tables
    n_static = len(world.circles)
    # One disc per body, round obstacle and table (its circumscribed circle).
    discs = _Disc.of(
        np.concatenate([xy, world.circles[:, :2], (tables[:, :2] + tables[:, 2:4]) / 2.0]),
        np.concatenate(
            [
                radius,
                world.circles[:, 2],
                np.linalg.norm(tables[:, 2:4] - tables[:, :2], axis=1) / 2.0,
            ]
        ),
        eye,
    )
    body = discs.first(n)
    near = body.hidden_by(discs)  # (B, B + C + K)
    # A person hides neither itself nor anyone nearer than itself.
    nearer = body.distance[None, :n_people] < body.distance[:, None]  # (B, P)

    cylinders = np.empty((n_people + n_static, 5))
    cylinders[:n_people, :2] = xy[:n_people]
    cylinders[:n_people, 2] = radius[:n_people]
    cylinders[:n_people, 4] = height[:n_people]
    cylinders[n_people:, :3] = world.circles
    cylinders[n_people:, 4] = world.circle_height
    cylinders[:, 3] = 0.0
    return _Occluders(
        walls=world.walls,
        wall_near=body.hidden_by_segments(world.walls, eye),
        cylinders=cylinders,
        cylinder_near=np.concatenate(
            [near[:, :n_people] & nearer, near[:, n : n + n_static]], axis=1
        ),
        boxes=tables,
        box_near=near[:, n + n_static :],
    )


@dataclass(frozen=True)
class _Disc:
    """Discs on the ground seen from the eye: direction and angular half-width.

    Angles are kept as unit vectors and cosines/sines so that the pairwise tests are
    outer products, not trigonometry.
    """

    direction: np.ndarray  # (n, 2) unit vector from the eye to the centre
    cos_half: np.ndarray  # (n,) cosine of the half-width seen from the eye
    sin_half: np.ndarray  # (n,)
    distance: np.ndarray  # (n,) from the eye to the centre
    radius: np.ndarray  # (n,)

    @staticmethod
    def of(xy: np.ndarray, radius: np.ndarray, eye: np.ndarray) -> _Disc:
        rel = xy - eye[:2]
        distance = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-9)
        sin_half = np.minimum((radius + _PRUNE_MARGIN) / distance, 1.0)
        return _Disc(
            rel / distance[:, None], np.sqrt(1.0 - sin_half**2), sin_half, distance, radius
        )

    def first(self, n: int) -> _Disc:
        return _Disc(
            self.direction[:n],
            self.cos_half[:n],
            self.sin_half[:n],
            self.distance[:n],
            self.radius[:n],
        )

    @property
    def far_edge(self) -> np.ndarray:
        return self.distance + self.radius

    def hidden_by(self, other: _Disc) -> np.ndarray:
        """(n, m) bool: disc m may stand between the eye and disc n."""
        cos_apart = self.direction @ other.direction.T  # (n, m)
        # cos(a + b); both half-widths are at most pi / 2, so cos decreases over the sum.
        cos_reach = np.outer(self.cos_half, other.cos_half) - np.outer(
            self.sin_half, other.sin_half
        )
        before = (other.distance - other.radius)[None, :] < self.far_edge[:, None]
        return (cos_apart >= cos_reach) & before

    def hidden_by_segments(self, walls: np.ndarray, eye: np.ndarray) -> np.ndarray:
        """(n, S) bool: wall segment s may cross a ray from the eye to disc n."""
        a, b = walls[:, :2] - eye[:2], walls[:, 2:] - eye[:2]  # (S, 2) ends from the eye
        a = a / np.maximum(np.hypot(a[:, 0], a[:, 1]), 1e-9)[:, None]
        b = b / np.maximum(np.hypot(b[:, 0], b[:, 1]), 1e-9)[:, None]
        u = self.direction
        end_inside = (u @ a.T >= self.cos_half[:, None]) | (u @ b.T >= self.cos_half[:, None])
        # The disc's central ray lies in the wall's (short, < pi) arc from a to b.
        turn = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]  # (S,)
        a_to_u = u @ np.stack([-a[:, 1], a[:, 0]])  # (n, S) cross(a, u)
        u_to_b = u @ np.stack([b[:, 1], -b[:, 0]])  # cross(u, b)
        between = (a_to_u * turn >= 0.0) & (u_to_b * turn >= 0.0)
        before = _distance_to_segments(eye[:2], walls)[None, :] < self.far_edge[:, None]
        return (end_inside | between) & before


def _distance_to_segments(point: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (S,) from a point (2,) to segments (S, 4)."""
    ax, ay = segments[:, 0] - point[0], segments[:, 1] - point[1]
    dx, dy = segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]
    t = -(ax * dx + ay * dy) / np.maximum(dx * dx + dy * dy, 1e-12)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    return np.hypot(ax + t * dx, ay + t * dy)


def _occluded(
    occ: _Occluders, eye: np.ndarray, points: np.ndarray, owner: np.ndarray
) -> np.ndarray:
    """(G, n) bool: rays from the eye to point groups (G, n, 3) of bodies owner (G,) blocked."""
    blocked = np.zeros(points.shape[:2], dtype=bool)
    kinds = (
        (occ.wall_near, occ.walls, _crosses_walls),
        (occ.cylinder_near, occ.cylinders, _crosses_cylinders),
        (occ.box_near, occ.boxes, _crosses_boxes),
    )
    for near, shapes, crosses in kinds:
        group, which = np.nonzero(near[owner])  # (K,) sorted by group
        if len(group) == 0:
            continue
        hit = crosses(eye, points[group], shapes[which][:, None, :])  # (K, n)
        starts = np.flatnonzero(np.concatenate([[True], group[1:] != group[:-1]]))
        blocked[group[starts]] |= np.logical_or.reduceat(hit, starts, axis=0)
    return blocked


def _crosses_walls(eye: np.ndarray, points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(K, n) bool: segments eye -> points (K, n, 3) strictly cross walls (K, 1, 4) in 2D."""
    ax, ay, bx, by = walls[..., 0], walls[..., 1], walls[..., 2], walls[..., 3]  # (K, 1)
    px, py = points[..., 0], points[..., 1]  # (K, n)
    ex, ey = eye[0], eye[1]
    dx, dy = bx - ax, by - ay
    eye_side = dx * (ey - ay) - dy * (ex - ax)
    point_side = dx * (py - ay) - dy * (px - ax)
    rx, ry = px - ex, py - ey
    a_side = rx * (ay - ey) - ry * (ax - ex)
    b_side = rx * (by - ey) - ry * (bx - ex)
    return (eye_side * point_side < 0.0) & (a_side * b_side < 0.0)


def _crosses_cylinders(eye: np.ndarray, points: np.ndarray, cylinders: np.ndarray) -> np.ndarray:
    """(K, n) bool: segments eye -> points (K, n, 3) pass through upright cylinders (K, 1, 5)."""
    dx, dy = points[..., 0] - eye[0], points[..., 1] - eye[1]  # (K, n)
    fx, fy = eye[0] - cylinders[..., 0], eye[1] - cylinders[..., 1]  # (K, 1)
    a = np.maximum(dx * dx + dy * dy, 1e-12)
    b = 2.0 * (dx * fx + dy * fy)
    c = fx * fx + fy * fy - cylinders[..., 2] ** 2
    disc = b * b - 4.0 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    z_lo, z_hi = _slab(eye[2], points[..., 2], cylinders[..., 3], cylinders[..., 4])
    lo = np.maximum(np.maximum((-b - root) / (2.0 * a), z_lo), 0.0)
    hi = np.minimum(np.minimum((-b + root) / (2.0 * a), z_hi), _RAY_END)
    return (disc > 0.0) & (lo < hi)


def _crosses_boxes(eye: np.ndarray, points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(K, n) bool: segments eye -> points (K, n, 3) pass through axis-aligned boxes (K, 1, 6)."""
    lo_x, hi_x = _slab(eye[0], points[..., 0], boxes[..., 0], boxes[..., 2])
    lo_y, hi_y = _slab(eye[1], points[..., 1], boxes[..., 1], boxes[..., 3])
    lo_z, hi_z = _slab(eye[2], points[..., 2], boxes[..., 4], boxes[..., 5])
    lo = np.maximum(np.maximum(np.maximum(lo_x, lo_y), lo_z), 0.0)
    hi = np.minimum(np.minimum(np.minimum(hi_x, hi_y), hi_z), _RAY_END)
    return lo < hi


def _slab(
    start: float, end: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters between which start + t (end - start) lies in [low, high] (broadcast)."""
    step = end - start
    step = np.where(np.abs(step) < 1e-12, 1e-12, step)
    t0 = (low - start) / step
    t1 = (high - start) / step
    return np.minimum(t0, t1), np.maximum(t0, t1)


def _refine_boundaries(
    view: _View,
    occ: _Occluders,
    grid: np.ndarray,
    visible: np.ndarray,
    in_view: np.ndarray,
    occluded: np.ndarray,
    uv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Where visibility changes between neighbouring samples, find where the body ends.

    Inputs are per body and sample (B, S[, k]). Returns per body and neighbour pair the
    last visible pixel and, where the body leaves the image, the first pixel outside
    (B, 2, 2J), NaN elsewhere; and (B,) whether the body leaves the image (truncated).
    Clipping the boxes puts the outside pixels on the image border.
    """
    n, pairs = len(grid), len(_NEIGHBOURS)
    edges = np.full((n, 2, 2 * pairs), np.nan)
    truncated = np.zeros(n, dtype=bool)
    first, second = _NEIGHBOURS[:, 0], _NEIGHBOURS[:, 1]
    body, pair = np.nonzero(visible[:, first] != visible[:, second])  # (E,)
    if len(body) == 0:
        return edges, truncated
    first_seen = visible[body, first[pair]]
    seen = np.where(first_seen, first[pair], second[pair])  # (E,)
    unseen = np.where(first_seen, second[pair], first[pair])

    a, b = grid[body, seen], grid[body, unseen]  # (E, 3)
    sub = a[:, None, :] + (b - a)[:, None, :] * _REFINE_STEPS[None, :, None]  # (E, T, 3)
    e, steps = len(body), len(_REFINE_STEPS)
    sub_uv, sub_in = view.project(sub.reshape(-1, 3))
    sub_occ = _occluded(occ, view.eye, sub, body)  # (E, T)

    # The invisible end closes every run of visible sub-points.
    run_uv = np.concatenate([sub_uv.reshape(e, steps, 2), uv[body, unseen][:, None]], axis=1)
    run_in = np.concatenate([sub_in.reshape(e, steps), in_view[body, unseen][:, None]], axis=1)
    run_occ = np.concatenate([sub_occ, occluded[body, unseen][:, None]], axis=1)
    stop = np.argmax(~run_in | run_occ, axis=1)  # (E,) first invisible step
    rows = np.arange(e)
    last = stop > 0
    edges[body[last], :, pair[last]] = run_uv[rows[last], stop[last] - 1]
    exits = ~run_in[rows, stop] & ~run_occ[rows, stop]  # left the image, nothing in the way
    edges[body[exits], :, pairs + pair[exits]] = run_uv[rows[exits], stop[exits]]
    truncated[body[exits]] = True
    return edges, truncated


def _pixel_boxes(uv: np.ndarray, view: _View) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (B, 4) around each body's pixels (B, 2, X; NaN = none), clipped; NaN if none.

    Also returns (B,) bool: the body straddled the panorama cut and lost its smaller side.
    """
    split = lower_kept = np.zeros(len(uv), dtype=bool)
    if view.wraps:
        uv, split, lower_kept = _wider_side(uv, view.width)
    lo, hi = np.fmin.reduce(uv, axis=2), np.fmax.reduce(uv, axis=2)  # (B, 2), NaN-blind
    lo[split & lower_kept, 0] = 0.0
    hi[split & ~lower_kept, 0] = view.width
    limits = np.array([view.width, view.height, view.width, view.height], dtype=float)
    return np.minimum(np.maximum(np.concatenate([lo, hi], axis=1), 0.0), limits), split


def _wider_side(uv: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (B, 2, X) with the narrower side of bodies across the panorama cut dropped.

    Also returns per body (B,) whether it was split and whether its low-u side was kept.
    """
    u = uv[:, 0]  # (B, X)
    split = np.fmax.reduce(u, axis=1) - np.fmin.reduce(u, axis=1) > width / 2.0
    if not split.any():  # no body spans half the panorama: only a cut makes it look so
        return uv, split, split
    low_side = u < width / 2.0
    low_reach = np.fmax.reduce(np.where(low_side, u, np.nan), axis=1)
    high_reach = width - np.fmin.reduce(np.where(low_side, np.nan, u), axis=1)
    lower_kept = split & (low_reach >= high_reach)
    drop = split[:, None] & (low_side != lower_kept[:, None])
    return np.where(drop[:, None, :], np.nan, uv), split, lower_kept


# --- the detector ---------------------------------------------------------------------


def _ramp(x: np.ndarray, zero: float, full: float) -> np.ndarray:
    """Smoothstep from 0 at ``zero`` to 1 at ``full``."""
    s = np.minimum(np.maximum((x - zero) / (full - zero), 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def _findability(
    model: DetectorModel, height_px: np.ndarray, visible: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """(n,) in [0, 1]: how much box size, occlusion and truncation leave of the recall."""
    size = _ramp(height_px, model.min_height_px, model.full_height_px)
    seen = _ramp(visible, model.min_visible, model.full_visible)
    return size * seen * np.where(truncated, model.truncated_recall, 1.0)


def _score(
    model: DetectorModel, height_px: np.ndarray, visible: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Scores (n,): lower for small and occluded boxes, with noise."""
    small = 1.0 - _ramp(height_px, model.min_height_px, model.score_full_height_px)
    mean = model.score_max - model.score_size_drop * small
    mean -= model.score_occlusion_drop * (1.0 - visible)
    return np.clip(mean + rng.normal(0.0, model.score_noise, len(mean)), *_SCORE_RANGE)


def _jitter(boxes: np.ndarray, model: DetectorModel, rng: np.random.Generator) -> np.ndarray:
    """Boxes (n, 4) with each edge moved by a few percent of the box height."""
    h = (boxes[:, 3] - boxes[:, 1])[:, None]
    moved = boxes + rng.normal(0.0, 1.0, boxes.shape) * model.jitter * h
    corners = moved[:, :2], moved[:, 2:]
    return np.concatenate([np.minimum(*corners), np.maximum(*corners)], axis=1)


def _merge_groups(
    boxes: np.ndarray, depth: np.ndarray, model: DetectorModel, rng: np.random.Generator
) -> np.ndarray:
    """Group label (Q,) per seen person: heavily overlapping, similar-depth people may merge.

    Overlap is measured on the amodal boxes (Q, 4): a partly hidden person overlaps the one
    in front in the image, its visible part does not.
    """
    q = len(boxes)
    x1 = np.maximum(boxes[:, None, 0], boxes[None, :, 0])
    y1 = np.maximum(boxes[:, None, 1], boxes[None, :, 1])
    x2 = np.minimum(boxes[:, None, 2], boxes[None, :, 2])
    y2 = np.minimum(boxes[:, None, 3], boxes[None, :, 3])
    inter = np.clip(x2 - x1, 0.0, None) * np.clip(y2 - y1, 0.0, None)  # (Q, Q)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    smaller = np.maximum(np.minimum(area[:, None], area[None, :]), 1e-9)
    close = np.abs(depth[:, None] - depth[None, :]) <= model.merge_depth_m
    merged = (inter / smaller >= model.merge_overlap) & close
    merged &= np.triu(rng.random((q, q)) < model.merge_probability, k=1)
    linked = merged | merged.T | np.eye(q, dtype=bool)
    labels = np.arange(q)
    while True:  # connected components by min-label propagation (a handful of rounds)
        spread = np.where(linked, labels[None, :], q).min(axis=1, initial=q)
        if np.array_equal(spread, labels):
            return labels
        labels = spread


def _detect_seen_people(
    sight: _Sightings,
    seen: np.ndarray,
    ids: np.ndarray,
    model: DetectorModel,
    rng: np.random.Generator,
) -> _Detections:
    """True-positive boxes; a merged group gets the union box and its nearest member's id."""
    boxes, depth = sight.boxes[seen], sight.depth[seen]
    labels = _merge_groups(sight.amodal[seen], depth, model, rng)
    rep, union, truncated = _merge(boxes, depth, sight.truncated[seen], labels)
    visible = sight.visible_fraction[seen][rep]
    h = union[:, 3] - union[:, 1]
    found = rng.random(len(rep)) < model.max_recall * _findability(model, h, visible, truncated)
    scores = _score(model, h[found], visible[found], rng)
    return _Detections(_jitter(union[found], model, rng), scores, ids[seen][rep[found]])


def _merge(
    boxes: np.ndarray, depth: np.ndarray, truncated: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group (G,): nearest member (index into Q), union box (G, 4), any member truncated."""
    q = len(labels)
    if np.array_equal(labels, np.arange(q)):
        return np.arange(q), boxes, truncated
    groups, group_of = np.unique(labels, return_inverse=True)
    g = len(groups)
    nearest = np.lexsort((depth, group_of))  # members by group, nearest first
    rep = nearest[np.searchsorted(group_of[nearest], np.arange(g))]
    starts = np.flatnonzero(np.concatenate([[True], np.diff(group_of[nearest]) != 0]))
    members = boxes[nearest]
    union = np.concatenate(
        [
            np.minimum.reduceat(members[:, :2], starts, axis=0),
            np.maximum.reduceat(members[:, 2:], starts, axis=0),
        ],
        axis=1,
    )
    return rep, union, np.bincount(group_of, weights=truncated, minlength=g) > 0


def _no_detections() -> _Detections:
    return _Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64))


def _detect_confusers(
    sight: _Sightings, n_people: int, model: DetectorModel, rng: np.random.Generator
) -> _Detections:
    """Persistent false positives on person-like objects: high rate, high scores."""
    visible = sight.visible_fraction[n_people:]
    seen = np.flatnonzero(visible > 0)
    if len(seen) == 0:
        return _no_detections()
    boxes = sight.boxes[n_people:][seen]
    h = boxes[:, 3] - boxes[:, 1]
    findable = _findability(model, h, visible[seen], sight.truncated[n_people:][seen])
    found = rng.random(len(seen)) < model.confuser_probability * findable
    scores = _score(model, h[found], visible[seen][found], rng) - model.confuser_score_gap
    return _Detections(
        _jitter(boxes[found], model, rng),
        np.clip(scores, *_SCORE_RANGE),
        np.full(int(found.sum()), -1, dtype=np.int64),
    )


def _with_duplicates(
    found: _Detections, model: DetectorModel, rng: np.random.Generator
) -> _Detections:
    """Adds, with some probability per box, a shifted, rescaled, lower-scored second box."""
    twice = rng.random(len(found.scores)) < model.duplicate_probability
    if not twice.any():
        return found
    boxes = found.boxes[twice]
    h = boxes[:, 3] - boxes[:, 1]
    w = boxes[:, 2] - boxes[:, 0]
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2.0 + rng.normal(
        0.0, 1.0, (len(boxes), 2)
    ) * model.duplicate_shift * h[:, None]
    scale = np.exp(rng.normal(0.0, _DUPLICATE_SCALE_STD, len(boxes)))
    half = np.stack([w, h], axis=1) * scale[:, None] / 2.0
    copies = _Detections(
        np.concatenate([centre - half, centre + half], axis=1),
        found.scores[twice] * rng.uniform(*_DUPLICATE_SCORE_FACTOR, len(boxes)),
        found.ids[twice],
    )
    return _Detections.concat([found, copies])


def _clutter(
    view: _View, world: World, model: DetectorModel, rng: np.random.Generator
) -> _Detections:
    """Random person-sized false positives standing on the ground, often against walls."""
    count = int(rng.poisson(model.false_positives_per_frame))
    bearings = _bearings_in_view(view, count, rng)
    n = len(bearings)
    if n == 0:
        return _no_detections()
    direction = np.stack([np.cos(bearings), np.sin(bearings)], axis=1)  # (F, 2)
    wall = _wall_distance(view.eye[:2], direction, world.walls)  # (F,)
    free = rng.uniform(_CLUTTER_MIN_DISTANCE, model.fp_max_distance, n)
    on_wall = (rng.random(n) < model.fp_on_wall_fraction) & (wall <= model.fp_max_distance)
    distance = np.where(on_wall, wall, np.minimum(free, wall)) - _CLUTTER_WALL_GAP
    distance = np.maximum(distance, _CLUTTER_MIN_DISTANCE)
    height = rng.uniform(*_CLUTTER_HEIGHT, n)
    radius = rng.uniform(*_CLUTTER_RADIUS, n)
    centre = view.eye[:2] + direction * distance[:, None]
    corners = _body_grid(view.eye[:2], centre, height, radius)[:, _CORNERS]  # (F, 4, 3)
    uv, _ = view.project(corners.reshape(-1, 3))
    uv = uv.reshape(n, 4, 2)
    boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)  # (F, 4)
    clipped = _clip_boxes(boxes, view.width, view.height)
    area = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    # A body across the panorama cut, or one outside the image, gives no box.
    keep = (boxes[:, 2] - boxes[:, 0] < view.width / 2.0) & (area > 4.0)
    high = rng.random(n) < model.fp_high_score_fraction
    scores = np.where(high, rng.uniform(*_HIGH_FP_SCORES, n), rng.uniform(*_LOW_FP_SCORES, n))
    return _Detections(boxes[keep], scores[keep], np.full(int(keep.sum()), -1, dtype=np.int64))


def _bearings_in_view(view: _View, count: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``count`` world bearings (F,) from the eye along which the camera sees."""
    if count == 0:
        return np.zeros(0)
    step = 2.0 * np.pi / _FOV_PROBE_BEARINGS
    probe = np.arange(_FOV_PROBE_BEARINGS) * step  # (A,)
    points = np.stack(
        [
            view.eye[0] + _FOV_PROBE_RANGE * np.cos(probe),
            view.eye[1] + _FOV_PROBE_RANGE * np.sin(probe),
            np.full(len(probe), _FOV_PROBE_Z),
        ],
        axis=1,
    )
    _, seen = view.project(points)
    if not seen.any():
        return np.zeros(0)
    picked = rng.choice(probe[seen], size=count)
    return picked + rng.uniform(-step / 2.0, step / 2.0, count)


def _wall_distance(eye_xy: np.ndarray, direction: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance (F,) along unit directions (F, 2) to the first wall, inf when none."""
    if len(walls) == 0 or len(direction) == 0:
        return np.full(len(direction), np.inf)
    a = walls[:, :2] - eye_xy  # (S, 2)
    along = walls[:, 2:] - walls[:, :2]  # (S, 2)
    denom = direction[:, 0:1] * along[None, :, 1] - direction[:, 1:2] * along[None, :, 0]
    safe = np.where(np.abs(denom) < 1e-12, np.nan, denom)  # parallel: never hits
    s = (a[None, :, 0] * along[None, :, 1] - a[None, :, 1] * along[None, :, 0]) / safe
    w = (a[None, :, 0] * direction[:, 1:2] - a[None, :, 1] * direction[:, 0:1]) / safe
    hit = (s > 0.0) & (w >= 0.0) & (w <= 1.0)
    return np.where(hit, s, np.inf).min(axis=1)


def _clip_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Boxes (n, 4) inside the image with x1 < x2 and y1 < y2 (at least one pixel)."""
    top_left = np.minimum(np.maximum(boxes[:, :2], 0.0), (width - 1.0, height - 1.0))
    bottom_right = np.minimum(np.maximum(boxes[:, 2:], top_left + 1.0), (width, height))
    return np.concatenate([top_left, bottom_right], axis=1)
