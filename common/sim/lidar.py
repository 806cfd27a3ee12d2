"""2D LiDAR simulation: exact ray casting and models of real scanners and merged scans.

A scan is cast against walls (segments) and round obstacles, static and dynamic (legs).
Each physical scanner casts its own beams from its own pose; several scanners are merged
into the robot's virtual LiDAR frame the way ROS scan mergers do it (hit points binned by
bearing, nearest kept), which gives merged scans their parallax and seams.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.data.geometry import Pose2D, wrap_angle
from common.data.sensors import LidarSpec
from common.sim.world import World

_FROZEN = ConfigDict(frozen=True, extra="forbid")
_TWO_PI = 2.0 * np.pi
# Widens the bearing interval of each object a little so that a beam grazing its edge
# is still tested exactly.
_ANGLE_SLACK = 1e-9
_CORNER_SLACK = 1e-9


class HitKind(IntEnum):
    NONE = 0
    WALL = 1
    CIRCLE = 2
    DYNAMIC = 3


class ScannerNoise(BaseModel):
    """Range errors and missing returns of a scanner.

    The range std is sqrt(range_std^2 + (rel * r)^2) with rel = rel_std_near up to
    rel_near_limit and rel_std_far beyond (triangulation scanners degrade with range).
    """

    model_config = _FROZEN

    range_std: float = Field(default=0.015, ge=0.0, le=0.5, description="constant part, m")
    rel_std_near: float = Field(default=0.0, ge=0.0, le=0.2)
    rel_std_far: float = Field(default=0.0, ge=0.0, le=0.2)
    rel_near_limit: float = Field(default=3.0, gt=0.0, description="m")
    dropout: float = Field(default=0.002, ge=0.0, le=1.0, description="per beam, any surface")
    mixed_pixel_prob: float = Field(
        default=0.2, ge=0.0, le=1.0, description="per depth edge: a range between both sides"
    )
    edge_jump: float = Field(
        default=0.3, gt=0.0, description="range step between neighbouring beams at an edge, m"
    )
    no_return: Literal["nan", "inf", "zero"] = Field(
        default="inf", description="what the driver reports for a beam without echo"
    )

    def no_return_value(self) -> float:
        return {"nan": np.nan, "inf": np.inf, "zero": 0.0}[self.no_return]


class ScannerMount(BaseModel):
    """One physical scanner: its pose in the merged LiDAR frame and its own beams."""

    model_config = _FROZEN

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    angle_min: float
    angle_max: float = Field(description="bearing of the last beam, inclusive")
    angle_increment: float = Field(gt=0.0, le=np.pi)
    range_max: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _fov(self) -> ScannerMount:
        if self.angle_max < self.angle_min:
            raise ValueError(f"angle_max ({self.angle_max}) is below angle_min ({self.angle_min})")
        if self.angle_max - self.angle_min > _TWO_PI + 1e-6:
            raise ValueError("a scanner's field of view cannot exceed 360 degrees")
        return self

    @property
    def beams(self) -> int:
        return int(np.floor((self.angle_max - self.angle_min) / self.angle_increment + 1e-6)) + 1

    def angles(self) -> np.ndarray:
        """Beam bearings (B,) in the scanner's own frame."""
        return self.angle_min + np.arange(self.beams) * self.angle_increment

    def casts_spec(self, spec: LidarSpec) -> bool:
        """Whether this scanner, alone, is the spec's scanner (same pose and beams)."""
        return (
            self.x == 0.0
            and self.y == 0.0
            and self.yaw == 0.0
            and self.beams == spec.beams
            and abs(self.angle_min - spec.angle_min) < 1e-9
            and abs(self.angle_increment - spec.angle_increment) < 1e-12
        )


# ---------------------------------------------------------------------------
# Ray casting
# ---------------------------------------------------------------------------


def cast_rays(
    origins: np.ndarray,
    angles: np.ndarray,
    segments: np.ndarray,
    circles: np.ndarray,
    max_range: float,
    dynamic: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of each ray against segments, static circles and dynamic circles.

    origins (2,) or (B, 2), angles (B,) world bearings, segments (S, 4) x1 y1 x2 y2,
    circles (C, 3) and dynamic (D, 3) x y radius. Circles that contain the ray's origin
    are ignored. Returns ranges (B,) (inf without a hit within max_range), hit_kind (B,)
    int8 (``HitKind``) and hit_index (B,) int64 into the array of that kind (-1: none).
    With one origin, only the beams inside each object's bearing interval are tested.
    """
    angles = np.asarray(angles, dtype=float).reshape(-1)
    origins = np.asarray(origins, dtype=float)
    segments = np.asarray(segments, dtype=float).reshape(-1, 4)
    static = np.asarray(circles, dtype=float).reshape(-1, 3)
    moving = (
        np.zeros((0, 3)) if dynamic is None else np.asarray(dynamic, dtype=float).reshape(-1, 3)
    )
    all_circles = np.concatenate([static, moving])  # (C + D, 3)
    n = len(angles)
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (B, 2)
    if origins.shape == (2,):
        order, doubled = _sorted_bearings(angles)
        seg_beam, seg_obj = _beams_in_intervals(
            order, doubled, *_segment_intervals(origins, segments, max_range)
        )
        circ_beam, circ_obj = _beams_in_intervals(
            order, doubled, *_circle_intervals(origins, all_circles, max_range)
        )
        seg_origin: np.ndarray = origins
        circ_origin: np.ndarray = origins
    elif origins.shape == (n, 2):
        seg_beam, seg_obj = _all_pairs(n, len(segments))
        circ_beam, circ_obj = _all_pairs(n, len(all_circles))
        seg_origin, circ_origin = origins[seg_beam], origins[circ_beam]
    else:
        raise ValueError(f"origins must be (2,) or ({n}, 2), got {origins.shape}")

    t_seg = _ray_segment_t(seg_origin, directions[seg_beam], segments[seg_obj])
    t_circ = _ray_circle_t(circ_origin, directions[circ_beam], all_circles[circ_obj])
    is_dynamic = circ_obj >= len(static)
    beam = np.concatenate([seg_beam, circ_beam])  # (P,)
    t = np.concatenate([t_seg, t_circ])
    kind = np.concatenate(
        [
            np.full(len(seg_beam), HitKind.WALL, dtype=np.int8),
            np.where(is_dynamic, HitKind.DYNAMIC, HitKind.CIRCLE).astype(np.int8),
        ]
    )
    index = np.concatenate([seg_obj, np.where(is_dynamic, circ_obj - len(static), circ_obj)])
    t[t > max_range] = np.inf
    return _nearest_per_beam(n, beam, t, kind, index)


def _sorted_bearings(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam order by wrapped bearing, and the sorted bearings twice over (2B,), +2pi."""
    wrapped = wrap_angle(angles)
    order = np.argsort(wrapped, kind="stable")
    sorted_bearings = wrapped[order]
    return order, np.concatenate([sorted_bearings, sorted_bearings + _TWO_PI])


def _beams_in_intervals(
    order: np.ndarray, doubled: np.ndarray, start: np.ndarray, width: np.ndarray, obj: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(beam, object) pairs for every beam inside [start, start + width] of each object.

    Intervals are narrower than a full turn, so searching the doubled bearings finds an
    interval that wraps past pi as one run; ``pos % B`` folds it back.
    """
    n = len(order)
    lo = wrap_angle(start - _ANGLE_SLACK)
    first = np.searchsorted(doubled, lo, side="left")
    last = np.searchsorted(doubled, lo + width + 2.0 * _ANGLE_SLACK, side="right")
    counts = np.minimum(last - first, n)  # (K,)
    run_start = np.cumsum(counts) - counts
    pos = np.arange(int(counts.sum())) + np.repeat(first - run_start, counts)
    return order[pos % n], np.repeat(obj, counts)


def _all_pairs(n_beams: int, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    beam = np.repeat(np.arange(n_beams), n_objects)
    obj = np.tile(np.arange(n_objects), n_beams)
    return beam, obj


def _segment_intervals(
    origin: np.ndarray, segments: np.ndarray, max_range: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bearing interval (start, width) of each segment within range, and its index."""
    near = _origin_segment_distance(origin, segments) <= max_range
    obj = np.flatnonzero(near)
    seg = segments[obj]
    a1 = np.arctan2(seg[:, 1] - origin[1], seg[:, 0] - origin[0])
    a2 = np.arctan2(seg[:, 3] - origin[1], seg[:, 2] - origin[0])
    sweep = wrap_angle(a2 - a1)  # a segment not through the origin spans less than pi
    return a1 + np.minimum(sweep, 0.0), np.abs(sweep), obj


def _circle_intervals(
    origin: np.ndarray, circles: np.ndarray, max_range: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bearing interval (start, width) of each circle within range and not around the origin."""
    dx, dy = circles[:, 0] - origin[0], circles[:, 1] - origin[1]
    dist = np.hypot(dx, dy)
    radius = circles[:, 2]
    obj = np.flatnonzero((dist > radius) & (dist - radius <= max_range))
    half = np.arcsin(radius[obj] / dist[obj])
    return np.arctan2(dy[obj], dx[obj]) - half, 2.0 * half, obj


def _origin_segment_distance(origin: np.ndarray, segments: np.ndarray) -> np.ndarray:
    a = segments[:, :2]  # (S, 2)
    ab = segments[:, 2:] - a
    t = np.clip(((origin - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return np.hypot(closest[:, 0] - origin[0], closest[:, 1] - origin[1])  # (S,)


def _ray_segment_t(origin: np.ndarray, direction: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """Pairwise ray parameter t (P,) where ray o + t d meets segment p + u (q - p), u in [0, 1]."""
    p = segment[:, :2]
    e = segment[:, 2:] - p  # (P, 2)
    w = p - origin
    denom = direction[:, 0] * e[:, 1] - direction[:, 1] * e[:, 0]
    parallel = np.abs(denom) < 1e-12
    safe = np.where(parallel, 1.0, denom)
    t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / safe
    u = (w[:, 0] * direction[:, 1] - w[:, 1] * direction[:, 0]) / safe
    # Joined walls must not leak a beam through their shared corner by rounding.
    hit = ~parallel & (t > 0.0) & (u >= -_CORNER_SLACK) & (u <= 1.0 + _CORNER_SLACK)
    return np.where(hit, t, np.inf)


def _ray_circle_t(origin: np.ndarray, direction: np.ndarray, circle: np.ndarray) -> np.ndarray:
    """Pairwise entry distance t (P,) of rays into circles, for origins outside the circle."""
    f = origin - circle[:, :2]  # (P, 2)
    b = (f * direction).sum(axis=1)
    c = (f * f).sum(axis=1) - circle[:, 2] ** 2
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (c > 0.0) & (disc >= 0.0) & (t > 0.0)
    return np.where(hit, t, np.inf)


def _nearest_per_beam(
    n: int, beam: np.ndarray, t: np.ndarray, kind: np.ndarray, index: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ranges = np.full(n, np.inf)
    np.minimum.at(ranges, beam, t)
    won = np.isfinite(t) & (t == ranges[beam])
    hit_kind = np.zeros(n, dtype=np.int8)
    hit_index = np.full(n, -1, dtype=np.int64)
    hit_kind[beam[won]] = kind[won]
    hit_index[beam[won]] = index[won]
    return ranges, hit_kind, hit_index


# ---------------------------------------------------------------------------
# Scanner models
# ---------------------------------------------------------------------------


def simulate_scan(
    world: World,
    spec: LidarSpec,
    mounts: tuple[ScannerMount, ...],
    noise: ScannerNoise,
    pose: Pose2D,
    dynamic_circles: np.ndarray,
    dynamic_dropout: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """The scan (spec.beams,) float32 the robot's driver reports at ``pose`` (merged frame).

    dynamic_circles (D, 3) are moving round things (legs) with their own dropout (D,).
    No-returns are encoded as ``noise.no_return`` says.
    """
    if not mounts:
        raise ValueError("a scan needs at least one scanner")
    dynamic = np.asarray(dynamic_circles, dtype=float).reshape(-1, 3)
    dynamic_dropout = np.asarray(dynamic_dropout, dtype=float).reshape(-1)
    if len(dynamic_dropout) != len(dynamic):
        raise ValueError("dynamic_dropout needs one entry per dynamic circle")
    scene = (world, dynamic, dynamic_dropout)
    if len(mounts) == 1 and mounts[0].casts_spec(spec):
        ranges = _scanner_ranges(scene, mounts[0], spec.range_min, noise, pose, rng)
    else:
        bearings, dists = [], []
        for mount in mounts:
            r = _scanner_ranges(scene, mount, spec.range_min, noise, pose, rng)
            bearing, dist = _to_merged_frame(mount, r)
            bearings.append(bearing)
            dists.append(dist)
        ranges = _bin_into_beams(spec, np.concatenate(bearings), np.concatenate(dists))
    ranges[~((ranges >= spec.range_min) & (ranges <= spec.range_max))] = np.nan
    return np.where(np.isnan(ranges), noise.no_return_value(), ranges).astype(np.float32)


def _scanner_ranges(
    scene: tuple[World, np.ndarray, np.ndarray],
    mount: ScannerMount,
    range_min: float,
    noise: ScannerNoise,
    pose: Pose2D,
    rng: np.random.Generator,
) -> np.ndarray:
    """One scanner's measured ranges (B,) along its own beams, NaN for no return."""
    world, dynamic, dynamic_dropout = scene
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    origin = np.array([pose.x + c * mount.x - s * mount.y, pose.y + s * mount.x + c * mount.y])
    bearings = pose.yaw + mount.yaw + mount.angles()  # (B,) world
    ranges, kind, index = cast_rays(
        origin, bearings, world.walls, world.circles, mount.range_max, dynamic
    )
    ranges[kind == HitKind.NONE] = np.nan
    ranges = _mixed_pixels(ranges, noise, rng)
    ranges = ranges + _range_error(ranges, kind, index, world, noise, rng)
    p_surface = _surface_dropout(kind, index, world, dynamic_dropout)
    p_drop = 1.0 - (1.0 - p_surface) * (1.0 - noise.dropout)
    ranges[rng.random(len(ranges)) < p_drop] = np.nan
    ranges[~((ranges >= range_min) & (ranges <= mount.range_max))] = np.nan
    return ranges


def _mixed_pixels(ranges: np.ndarray, noise: ScannerNoise, rng: np.random.Generator) -> np.ndarray:
    """At depth edges the beam's footprint covers both sides; the echo lands in between."""
    jump = np.abs(np.diff(ranges))  # (B-1,), NaN next to a no-return
    edges = np.flatnonzero(jump > noise.edge_jump)
    edges = edges[rng.random(len(edges)) < noise.mixed_pixel_prob]
    side = rng.integers(0, 2, size=len(edges))
    beam, other = edges + side, edges + 1 - side
    blended = ranges.copy()
    w = rng.uniform(0.1, 0.9, size=len(edges))
    blended[beam] = ranges[beam] + w * (ranges[other] - ranges[beam])
    return blended


def _range_error(
    ranges: np.ndarray,
    kind: np.ndarray,
    index: np.ndarray,
    world: World,
    noise: ScannerNoise,
    rng: np.random.Generator,
) -> np.ndarray:
    """Gaussian range noise (B,) plus foliage scatter (echoes from inside a bush, not before)."""
    rel = np.where(ranges <= noise.rel_near_limit, noise.rel_std_near, noise.rel_std_far)
    std = np.sqrt(noise.range_std**2 + (rel * np.nan_to_num(ranges)) ** 2)
    error = std * rng.standard_normal(len(ranges))
    on_circle = kind == HitKind.CIRCLE
    foliage = np.zeros(len(ranges))
    foliage[on_circle] = world.circle_noise[index[on_circle]]
    return error + np.abs(foliage * rng.standard_normal(len(ranges)))


def _surface_dropout(
    kind: np.ndarray, index: np.ndarray, world: World, dynamic_dropout: np.ndarray
) -> np.ndarray:
    """No-echo probability (B,) of the surface each beam hit."""
    p = np.zeros(len(kind))
    for hit, table in (
        (HitKind.WALL, world.wall_dropout),
        (HitKind.CIRCLE, world.circle_dropout),
        (HitKind.DYNAMIC, dynamic_dropout),
    ):
        on = kind == hit
        p[on] = table[index[on]]
    return p


def _to_merged_frame(mount: ScannerMount, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A scanner's returns (B,) -> bearing and range (M,) of its hit points in the merged frame."""
    ok = np.isfinite(ranges)
    a = mount.yaw + mount.angles()[ok]
    x = mount.x + ranges[ok] * np.cos(a)
    y = mount.y + ranges[ok] * np.sin(a)
    return np.arctan2(y, x), np.hypot(x, y)


def _bin_into_beams(spec: LidarSpec, bearing: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Nearest point per beam of the spec (beams,), NaN where no point falls."""
    inc = spec.angle_increment
    # Shift by half a beam so that points just before angle_min round to beam 0.
    offset = np.mod(bearing - spec.angle_min + 0.5 * inc, _TWO_PI) - 0.5 * inc
    k = np.rint(offset / inc).astype(np.int64)
    if spec.beams * inc >= _TWO_PI - 0.5 * inc:
        k %= spec.beams
    inside = (k >= 0) & (k < spec.beams)
    ranges = np.full(spec.beams, np.inf)
    np.minimum.at(ranges, k[inside], dist[inside])
    ranges[np.isinf(ranges)] = np.nan
    return ranges
