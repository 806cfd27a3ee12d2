"""Pedestrians: waypoint walkers with a leg gait, standing people, groups, wide clothing.

A ``Crowd`` keeps every person as a row of a few arrays, so one ``step`` is a fixed
handful of numpy operations whatever the crowd does. Walkers follow a social-force
model (Helbing & Molnar 1995): a pull toward their waypoint plus exponential
repulsion from walls, round obstacles, other people and the robot, with hard
constraints on top so that nobody walks through a wall or into someone else.

The LiDAR sees people as the cross-sections of their legs with the scan plane. Each leg
is a straight line from its hip joint to its foot; walking feet swing sinusoidally in
anti-phase along the direction of travel, so the cut at height h swings by the foot's
swing scaled by (hip - h) / hip and the legs pass each other once per step. Long skirts
and coats are one wide blob between hem and hip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, NonNegativeFloat, model_validator

from common.sim.world import World


@dataclass(frozen=True)
class Bodies:
    """People as the camera sees them: upright cylinders standing on the ground (z = 0)."""

    ids: np.ndarray  # (P,) int64
    xy: np.ndarray  # (P, 2) world frame, centre between the legs
    height: np.ndarray  # (P,) m, 1.5-1.95
    radius: np.ndarray  # (P,) m, half the shoulder width


def _ordered(bounds: tuple[float, float]) -> tuple[float, float]:
    if bounds[0] > bounds[1]:
        raise ValueError(f"range {bounds} must be (low, high) with low <= high")
    return bounds


Range = Annotated[tuple[NonNegativeFloat, NonNegativeFloat], AfterValidator(_ordered)]

# Leg radius against height above ground for a 1.75 m person (scaled with body height):
# ankle, calf (widest at 30-40 cm), knee, thigh.
_PROFILE_BODY_HEIGHT = 1.75
_PROFILE_Z = (0.0, 0.12, 0.22, 0.35, 0.45, 0.50, 0.60, 0.80, 0.93)
_PROFILE_RADIUS = (0.034, 0.035, 0.045, 0.056, 0.050, 0.048, 0.068, 0.078, 0.080)

# Stance stagger fades out between standing still and this speed (m/s).
_STANCE_FADE_SPEED = 0.3
# Below this speed the heading no longer follows the velocity (m/s).
_HEADING_FROM_VELOCITY_SPEED = 0.3
# Spawn: candidate anchors drawn per round, and rounds before a unit gives up.
_PLACE_BATCH = 64
_PLACE_ROUNDS = 16
# Points sampled along a candidate path to check that it stays on walkable ground.
_PATH_SAMPLES = 16
# Obstacle capsules listed per person (a Verlet list) for the per-step physics.
_VERLET_SIZE = 24
_EPS = 1e-9


class CrowdConfig(BaseModel):
    """How people look, walk, gather and avoid things; defaults are typical indoor crowds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Walking.
    speed: Range = Field(default=(0.5, 1.8), description="preferred walking speeds, m/s")
    speed_typical: float = Field(default=1.3, gt=0.0)
    speed_std: float = Field(default=0.25, ge=0.0)
    cadence_typical: Range = Field(
        default=(1.8, 2.0), description="steps per second at the reference speed"
    )
    cadence_reference_speed: float = Field(default=1.3, gt=0.0)
    cadence_exponent: float = Field(
        default=0.5, ge=0.0, le=1.0, description="cadence ~ speed**e, step length ~ speed**(1-e)"
    )
    stop_and_turn_fraction: float = Field(default=0.3, ge=0.0, le=1.0)
    stop_rate_hz: float = Field(
        default=0.05, ge=0.0, description="spontaneous stops of stop-and-turn walkers"
    )
    pause_s: Range = Field(default=(1.0, 5.0))
    turn_rate: float = Field(default=3.0, gt=0.0, description="rad/s")
    waypoint_tolerance: float = Field(default=0.4, gt=0.0)
    min_trip: float = Field(default=2.0, ge=0.0, description="preferred waypoint distance, m")
    waypoint_candidates: int = Field(default=16, ge=1, le=256)
    stuck_s: float = Field(default=4.0, gt=0.0, description="blocked this long: new waypoint")

    # Standing and groups.
    standing_fraction: float = Field(
        default=0.25, ge=0.0, le=1.0, description="of spawned units (singles or groups)"
    )
    standing_near_wall_fraction: float = Field(
        default=0.5, ge=0.0, le=1.0, description="of standing singles, back to a wall"
    )
    wall_standing_distance: Range = Field(default=(0.25, 0.45))
    group_fraction: float = Field(
        default=0.3, ge=0.0, le=1.0, description="probability that a spawned unit is a group"
    )
    group_size: tuple[int, int] = Field(default=(2, 4))
    group_spacing: Range = Field(default=(0.6, 0.9), description="between neighbours, m")
    formation_gain: float = Field(default=1.5, gt=0.0, description="1/s, pull to one's slot")
    sway_amplitude: float = Field(default=0.01, ge=0.0, le=0.05, description="m, at the hip")
    sway_hz: float = Field(default=0.25, gt=0.0)

    # Bodies and clothing.
    height: Range = Field(default=(1.5, 1.95))
    hip_ratio: float = Field(default=0.53, gt=0.3, lt=0.7, description="hip height / height")
    leg_separation: Range = Field(default=(0.15, 0.25), description="leg centres, m")
    leg_build: Range = Field(default=(0.9, 1.15), description="scale of the leg radii")
    trouser_looseness: Range = Field(default=(0.0, 0.03), description="extra leg radius, m")
    stance_stagger: Range = Field(default=(0.0, 0.15), description="feet front-back when still")
    shoulder_radius: Range = Field(default=(0.18, 0.25))
    wide_clothing_fraction: float = Field(default=0.12, ge=0.0, le=1.0)
    wide_radius: Range = Field(default=(0.15, 0.30), description="skirt or coat at scan height")
    hem_height: Range = Field(
        default=(0.05, 0.35), description="scan planes between hem and hip cut one blob"
    )
    dropout: Range = Field(default=(0.0, 0.03), description="LiDAR no-return probability")
    dark_clothing_fraction: float = Field(default=0.15, ge=0.0, le=1.0)
    dark_dropout: Range = Field(default=(0.2, 0.6))

    # Avoidance (accelerations in m/s^2, ranges in m).
    relaxation_s: float = Field(default=0.5, gt=0.0)
    max_accel: float = Field(default=2.0, gt=0.0)
    personal_radius: float = Field(default=0.3, gt=0.0, description="social-force body radius")
    contact_radius: float = Field(default=0.22, gt=0.0, description="hard, person to person")
    wall_clearance: float = Field(default=0.22, gt=0.0, description="hard, centre to wall")
    person_repulsion: float = Field(default=3.0, ge=0.0)
    person_repulsion_range: float = Field(default=0.6, gt=0.0)
    anisotropy: float = Field(
        default=0.35, ge=0.0, le=1.0, description="weight of people behind vs ahead"
    )
    pass_bias: float = Field(default=0.8, ge=0.0, description="sidestep to the right")
    wall_repulsion: float = Field(default=3.0, ge=0.0)
    wall_repulsion_range: float = Field(default=0.15, gt=0.0)
    robot_repulsion: float = Field(default=5.0, ge=0.0)
    robot_repulsion_range: float = Field(default=0.5, gt=0.0)
    robot_radius: float = Field(default=0.35, gt=0.0)

    @model_validator(mode="after")
    def _consistent(self) -> CrowdConfig:
        lo, hi = self.speed
        if not lo <= self.speed_typical <= hi or lo <= 0.0:
            raise ValueError(f"speed_typical {self.speed_typical} must lie in speed {self.speed}")
        if not 2 <= self.group_size[0] <= self.group_size[1]:
            raise ValueError(f"group_size {self.group_size} must be (low, high), 2 <= low <= high")
        if self.wall_standing_distance[0] < self.wall_clearance:
            raise ValueError("wall_standing_distance must not be below wall_clearance")
        if self.contact_radius > self.personal_radius:
            raise ValueError("contact_radius must not exceed personal_radius")
        return self


class Activity(IntEnum):
    """What a person is doing; standing people never walk, paused ones walk on."""

    WALKING = 0
    PAUSED = 1
    STANDING = 2


@dataclass(frozen=True)
class Appearance:
    """Per-person body and clothing, fixed at spawn."""

    height: np.ndarray  # (P,) m
    hip_height: np.ndarray  # (P,) m
    leg_separation: np.ndarray  # (P,) m, leg centre to leg centre
    leg_build: np.ndarray  # (P,) scale of the radius profile
    looseness: np.ndarray  # (P,) m, extra leg radius
    stance: np.ndarray  # (P,) m, front-back stagger of the feet when still
    shoulder_radius: np.ndarray  # (P,) m
    cadence: np.ndarray  # (P,) steps/s at the reference speed
    wide: np.ndarray  # (P,) bool, skirt or long coat
    wide_radius: np.ndarray  # (P,) m
    hem_height: np.ndarray  # (P,) m
    dropout: np.ndarray  # (P,) LiDAR no-return probability


@dataclass(frozen=True)
class Roles:
    """Per-person behaviour, fixed at spawn: speed, stopping, place in a group."""

    preferred_speed: np.ndarray  # (P,) m/s
    max_speed: np.ndarray  # (P,) m/s
    stop_and_turn: np.ndarray  # (P,) bool
    standing: np.ndarray  # (P,) bool, never walks
    group: np.ndarray  # (P,) int64, -1 when alone
    leader: np.ndarray  # (P,) int64, row of the person this one walks beside; itself if none
    slot: np.ndarray  # (P,) complex, place beside the leader in its frame: forward + i left
    trail_slot: np.ndarray  # (P,) complex, place behind the leader when the side is walled off

    @cached_property
    def follower(self) -> np.ndarray:
        """(P,) bool: walks in someone else's formation."""
        return np.asarray(self.leader != np.arange(len(self.leader)))

    @cached_property
    def navigator(self) -> np.ndarray:
        """(P,) bool: chooses its own waypoints."""
        return ~self.follower & ~self.standing


# Planar vectors are complex numbers x + iy on the hot paths: a rotation is a product, a
# norm is abs, and a sum over pairs is one reduction over a contiguous axis.


def _complex(xy: np.ndarray) -> np.ndarray:
    """(..., 2) -> (...) complex."""
    return np.asarray(xy[..., 0] + 1j * xy[..., 1])


def _xy(z: np.ndarray) -> np.ndarray:
    """(...) complex -> (..., 2)."""
    return np.stack([z.real, z.imag], axis=-1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray((a.conj() * b).real)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product a x b."""
    return np.asarray((a.conj() * b).imag)


def _clip_norm(v: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """Vectors v scaled down to at most limit (broadcast)."""
    return np.asarray(v * np.minimum(1.0, limit / np.maximum(np.abs(v), _EPS)))


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi)


def _inside_rects(points: np.ndarray, rects: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Complex points (...) inside any of the rectangles (R, 4) shrunk by margin -> (...)."""
    x, y = points.real[..., None], points.imag[..., None]  # (..., 1)
    inside = (
        (x >= rects[:, 0] + margin)
        & (x <= rects[:, 2] - margin)
        & (y >= rects[:, 1] + margin)
        & (y <= rects[:, 3] - margin)
    )  # (..., R)
    return np.asarray(inside.any(-1))


def _clamp_to_rects(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Complex points (N,) moved to the nearest point of the union of rectangles (R, 4)."""
    x = np.minimum(np.maximum(points.real[:, None], rects[:, 0]), rects[:, 2])  # (N, R)
    y = np.minimum(np.maximum(points.imag[:, None], rects[:, 1]), rects[:, 3])
    nearest = x + 1j * y
    best = np.abs(nearest - points[:, None]).argmin(1)
    return np.asarray(nearest[np.arange(len(points)), best])


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from complex points to segments a -> b, all broadcast."""
    d = b - a
    t = np.clip(_dot(d, points - a) / np.maximum(np.abs(d) ** 2, _EPS), 0.0, 1.0)
    return np.asarray(np.abs(points - a - t * d))


def _rect_edges(rects: np.ndarray) -> np.ndarray:
    """Axis-aligned rectangles (K, 4) x_min y_min x_max y_max -> edges (4K, 4)."""
    x0, y0, x1, y1 = rects.T
    edges = [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
    return np.concatenate([np.stack(e, axis=-1) for e in edges]).reshape(-1, 4)


def _capsule_offsets(
    points: np.ndarray, start: np.ndarray, delta: np.ndarray, len2: np.ndarray
) -> np.ndarray:
    """Vectors from the nearest point of each capsule axis to each point.

    points (N, 1) against capsules (S,) shared by all, or (N, S) one set per point.
    """
    rel = points - start  # (N, S)
    t = np.minimum(np.maximum(_dot(delta, rel) / len2, 0.0), 1.0)
    return np.asarray(rel - t * delta)


def _crossings(p0: np.ndarray, p1: np.ndarray, start: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """(N,) bool: the moves p0 -> p1 (N,) cross or touch one of the segments (W,) or (N, W).

    Segments of length 0 (round obstacles) are never crossed.
    """
    move = (p1 - p0)[:, None]  # (N, 1)
    to_start = start - p0[:, None]  # (N, W)
    denom = _cross(move, delta)
    sign = np.sign(denom)
    span = np.abs(denom)
    t = _cross(to_start, delta) * sign  # where along the move, times span
    u = _cross(to_start, move) * sign  # where along the segment, times span
    hit = (span > _EPS) & (t >= 0.0) & (t <= span) & (u >= 0.0) & (u <= span)
    return np.asarray(hit.any(1))


@dataclass(frozen=True)
class _Obstacles:
    """What people cannot walk through, as capsules: segments with a radius.

    Walls and table edges are segments of radius 0 (people walk around tables, not under
    them); round obstacles are segments of length 0 with their radius. The first
    ``segments`` capsules are the true segments, the only ones a move can cross.
    """

    start: np.ndarray  # (S,) complex
    delta: np.ndarray  # (S,) complex, end - start
    len2: np.ndarray  # (S,) squared length, never 0
    radius: np.ndarray  # (S,)
    segments: int
    tables: np.ndarray  # (K, 4) x_min y_min x_max y_max
    walkable: np.ndarray  # (R, 4)

    @staticmethod
    def of(world: World) -> _Obstacles:
        tables = world.tables[:, :4].astype(float)
        segments = np.concatenate([world.walls.astype(float), _rect_edges(tables)])  # (W, 4)
        start = np.concatenate([_complex(segments[:, :2]), _complex(world.circles[:, :2])])
        delta = np.concatenate(
            [_complex(segments[:, 2:] - segments[:, :2]), np.zeros(len(world.circles))]
        )
        return _Obstacles(
            start=start,
            delta=delta,
            len2=np.maximum(np.abs(delta) ** 2, _EPS),
            radius=np.concatenate([np.zeros(len(segments)), world.circles[:, 2]]),
            segments=len(segments),
            tables=tables,
            walkable=world.walkable.astype(float),
        )

    def offsets(self, points: np.ndarray) -> np.ndarray:
        """Vectors (N, S) from the nearest point of each capsule's axis to points (N,)."""
        return _capsule_offsets(points[:, None], self.start, self.delta, self.len2)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance (N,) from points (N,) to the nearest obstacle surface."""
        if len(self.start) == 0:
            return np.full(len(points), np.inf)
        return np.asarray((np.abs(self.offsets(points)) - self.radius).min(1))

    def free(self, points: np.ndarray, clearance: float) -> np.ndarray:
        """(N,) bool: on walkable ground, clear of obstacles by clearance, not at a table."""
        ok = _inside_rects(points, self.walkable) & (self.clearance(points) >= clearance)
        if len(self.tables):
            ok &= ~_inside_rects(points, self.tables, -clearance)
        return ok

    def crosses(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """(N,) bool: the moves p0 -> p1 (N,) cross or touch a segment."""
        w = self.segments
        return _crossings(p0, p1, self.start[:w], self.delta[:w])

    def path_clear(self, p0: np.ndarray, p1: np.ndarray, clearance: float) -> np.ndarray:
        """(N,) bool: the straight walks p0 -> p1 (N,) keep clearance and stay walkable."""
        a, b = p0[:, None], p1[:, None]  # (N, 1)
        end = self.start + self.delta
        gap = np.minimum(
            np.minimum(_segment_distance(self.start, a, b), _segment_distance(end, a, b)),
            np.minimum(np.abs(self.offsets(p0)), np.abs(self.offsets(p1))),
        )  # (N, S) between the path and each capsule axis, unless they cross
        clear = ~self.crosses(p0, p1) & (gap - self.radius >= clearance).all(1)
        along = p0 + np.linspace(0.0, 1.0, _PATH_SAMPLES)[:, None] * (p1 - p0)  # (K, N)
        return np.asarray(clear & _inside_rects(along, self.walkable).all(0))

    def sample(self, count: int, rng: np.random.Generator, margin: float) -> np.ndarray:
        """Uniform complex points (count,) on the walkable rectangles shrunk by margin."""
        r = self.walkable
        area = np.maximum((r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1]), _EPS)
        rects = r[rng.choice(len(r), count, p=area / area.sum())]
        lo = np.minimum(rects[:, :2] + margin, 0.5 * (rects[:, :2] + rects[:, 2:]))
        hi = np.maximum(rects[:, 2:] - margin, lo)
        return _complex(lo + rng.random((count, 2)) * (hi - lo))

    def nearest_direction(self, points: np.ndarray) -> np.ndarray:
        """Unit vectors (N,) from the nearest obstacle toward each point (N,)."""
        offsets = self.offsets(points)  # (N, S)
        nearest = offsets[np.arange(len(points)), (np.abs(offsets) - self.radius).argmin(1)]
        return np.asarray(nearest / np.maximum(np.abs(nearest), _EPS))


@dataclass(frozen=True)
class _Nearby:
    """The obstacle capsules listed for each person: (P, K) arrays."""

    start: np.ndarray  # (P, K) complex
    delta: np.ndarray  # (P, K) complex
    len2: np.ndarray  # (P, K)
    radius: np.ndarray  # (P, K)

    def offsets(self, points: np.ndarray) -> np.ndarray:
        """Vectors (P, K) from the nearest point of each listed capsule axis to points (P,)."""
        return _capsule_offsets(points[:, None], self.start, self.delta, self.len2)

    def crosses(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """(P,) bool: the moves p0 -> p1 (P,) cross a listed segment."""
        return _crossings(p0, p1, self.start, self.delta)


class _VerletList:
    """For each person the K obstacle capsules nearest to where its row was last built.

    Everything that acts on a person (repulsion, clearance, crossing) lies within
    ``reach``; a row is rebuilt before its person gets close enough to an unlisted
    capsule for that to matter, so a step costs O(P K) instead of O(P S).
    """

    def __init__(self, obstacles: _Obstacles, count: int, size: int, reach: float) -> None:
        self.obstacles = obstacles
        self.size = min(size, len(obstacles.start))
        self.reach = reach
        self.origin = np.zeros(count, dtype=complex)
        self.index = np.zeros((count, self.size), dtype=np.int64)
        self.slack = np.full(count, -np.inf)  # how far one may move from origin

    def nearby(self, points: np.ndarray, margin: np.ndarray) -> _Nearby:
        """Listed capsules for people at points (P,) who may move up to margin (P,) next."""
        stale = np.abs(points - self.origin) + margin > self.slack
        if stale.any():
            self._rebuild(points, stale)
        return self.listed(slice(None))

    def listed(self, rows: np.ndarray | slice) -> _Nearby:
        """The capsules listed for the given rows, as they stand."""
        o, i = self.obstacles, self.index[rows]
        return _Nearby(o.start[i], o.delta[i], o.len2[i], o.radius[i])

    def _rebuild(self, points: np.ndarray, rows: np.ndarray) -> None:
        o, k = self.obstacles, self.size
        self.origin[rows] = points[rows]
        if k == len(o.start):
            self.index[rows] = np.arange(k)
            self.slack[rows] = np.inf
            return
        gap = np.abs(o.offsets(points[rows])) - o.radius  # (M, S)
        order = np.argpartition(gap, k, axis=1)  # the K nearest first, then the next one
        self.index[rows] = order[:, :k]
        nearest_unlisted = np.take_along_axis(gap, order[:, k : k + 1], axis=1)[:, 0]
        self.slack[rows] = nearest_unlisted - self.reach


@dataclass(frozen=True)
class _Proximity:
    """Where each person is relative to each obstacle capsule, at the start of a step."""

    normal: np.ndarray  # (P, K) complex unit vectors from the capsule toward the person
    gap: np.ndarray  # (P, K) m, to the capsule's surface

    @staticmethod
    def of(nearby: _Nearby, points: np.ndarray) -> _Proximity:
        offsets = nearby.offsets(points)  # (P, K)
        dist = np.maximum(np.abs(offsets), _EPS)
        return _Proximity(offsets / dist, dist - nearby.radius)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], count: int) -> np.ndarray:
    return rng.uniform(bounds[0], bounds[1], count)


def _draw_appearance(config: CrowdConfig, count: int, rng: np.random.Generator) -> Appearance:
    """Bodies and clothing of count people."""
    height = _uniform(rng, config.height, count)
    dark = rng.random(count) < config.dark_clothing_fraction
    dropout = np.where(
        dark, _uniform(rng, config.dark_dropout, count), _uniform(rng, config.dropout, count)
    )
    return Appearance(
        height=height,
        hip_height=config.hip_ratio * height,
        leg_separation=_uniform(rng, config.leg_separation, count),
        leg_build=_uniform(rng, config.leg_build, count),
        looseness=_uniform(rng, config.trouser_looseness, count),
        stance=_uniform(rng, config.stance_stagger, count) * rng.choice([-1.0, 1.0], count),
        shoulder_radius=_uniform(rng, config.shoulder_radius, count),
        cadence=_uniform(rng, config.cadence_typical, count),
        wide=rng.random(count) < config.wide_clothing_fraction,
        wide_radius=_uniform(rng, config.wide_radius, count),
        hem_height=_uniform(rng, config.hem_height, count),
        dropout=dropout,
    )


def _draw_speeds(config: CrowdConfig, count: int, rng: np.random.Generator) -> np.ndarray:
    """Preferred walking speeds (count,): a normal around the typical speed, clipped."""
    return np.clip(rng.normal(config.speed_typical, config.speed_std, count), *config.speed)


@dataclass(frozen=True)
class _Unit:
    """People spawned together: one person or a group."""

    size: int
    standing: bool
    near_wall: bool = False
    stop_and_turn: bool = False


def _plan_units(config: CrowdConfig, count: int, rng: np.random.Generator) -> list[_Unit]:
    units: list[_Unit] = []
    left = count
    while left > 0:
        size = 1
        if left >= 2 and rng.random() < config.group_fraction:
            size = min(int(rng.integers(config.group_size[0], config.group_size[1] + 1)), left)
        standing = bool(rng.random() < config.standing_fraction)
        near_wall = size == 1 and standing and rng.random() < config.standing_near_wall_fraction
        stop_and_turn = not standing and rng.random() < config.stop_and_turn_fraction
        units.append(_Unit(size, standing, bool(near_wall), bool(stop_and_turn)))
        left -= size
    return units


@dataclass(frozen=True)
class _Layout:
    """Candidate placements of one unit: T tries of n members; member 0 leads."""

    xy: np.ndarray  # (T, n) complex
    heading: np.ndarray  # (T, n)
    slot: np.ndarray  # (n,) complex, leader frame


def _layout(unit: _Unit, spacing: float, anchors: np.ndarray, rng: np.random.Generator) -> _Layout:
    """Members around anchors (T,): a circle facing inward when standing, else abreast."""
    n = unit.size
    theta = rng.uniform(-np.pi, np.pi, len(anchors))[:, None]  # (T, 1)
    if n == 1:
        return _Layout(anchors[:, None], theta, np.zeros(1, dtype=complex))
    if unit.standing:
        radius = spacing / (2.0 * np.sin(np.pi / n))
        around = theta + 2.0 * np.pi * np.arange(n) / n  # (T, n)
        xy = anchors[:, None] + radius * np.exp(1j * around)
        return _Layout(xy, _wrap(around + np.pi), np.zeros(n, dtype=complex))
    # Abreast: the leader in the middle, the others alternately to its left and right.
    rank = np.arange(n)
    slot = 1j * spacing * np.where(rank % 2 == 1, (rank + 1) // 2, -(rank // 2))  # (n,)
    xy = anchors[:, None] + slot * np.exp(1j * theta)
    return _Layout(xy, np.repeat(theta, n, axis=1), slot)


def _acceptable(
    layout: _Layout, unit: _Unit, obstacles: _Obstacles, occupied: np.ndarray, config: CrowdConfig
) -> np.ndarray:
    """(T,) bool: tries whose members are all on free ground, apart, and reachable."""
    tries, n = layout.xy.shape
    flat = layout.xy.reshape(-1)  # (T n,)
    if unit.near_wall:
        lo, hi = config.wall_standing_distance
        gap = obstacles.clearance(flat)
        ok = (gap >= lo) & (gap <= hi) & obstacles.free(flat, config.wall_clearance)
    else:
        ok = obstacles.free(flat, config.personal_radius)
    if len(occupied):
        d = np.abs(flat[:, None] - _complex(occupied[:, :2]))  # (T n, O)
        ok &= (d >= occupied[:, 2] + config.personal_radius).all(1)
    if n > 1:
        centre = np.repeat(layout.xy.mean(1), n)  # (T n,)
        ok &= ~obstacles.crosses(centre, flat)
    return np.asarray(ok.reshape(tries, n).all(1))


@dataclass(frozen=True)
class _Placed:
    """Where one unit went."""

    xy: np.ndarray  # (n,) complex
    heading: np.ndarray  # (n,)
    slot: np.ndarray  # (n,) complex, leader frame (forward + i left), member 0 leads
    trail_slot: np.ndarray  # (n,) complex, single file behind the leader


def _place(
    unit: _Unit,
    obstacles: _Obstacles,
    occupied: np.ndarray,
    config: CrowdConfig,
    rng: np.random.Generator,
) -> _Placed | None:
    """A free place for the unit, or None where it fits nowhere."""
    if unit.near_wall and len(obstacles.start) == 0:
        unit = _Unit(1, unit.standing)
    spacing = float(_uniform(rng, config.group_spacing, 1)[0])
    for _ in range(_PLACE_ROUNDS):
        anchors = obstacles.sample(_PLACE_BATCH, rng, margin=config.wall_clearance)
        layout = _layout(unit, spacing, anchors, rng)
        ok = _acceptable(layout, unit, obstacles, occupied, config)
        if ok.any():
            k = int(ok.argmax())
            heading = layout.heading[k]
            if unit.near_wall:
                heading = np.angle(obstacles.nearest_direction(layout.xy[k]))
            trail = -spacing * np.arange(unit.size) + 0j
            return _Placed(layout.xy[k], heading, layout.slot, trail)
    return None


def _place_units(
    units: list[_Unit],
    obstacles: _Obstacles,
    keep_clear: np.ndarray,
    config: CrowdConfig,
    rng: np.random.Generator,
) -> list[tuple[_Unit, _Placed]]:
    """Place units one by one; a group that fits nowhere is broken up into singles."""
    occupied = keep_clear  # (O, 3) x y r
    queue = list(units)
    placed: list[tuple[_Unit, _Placed]] = []
    while queue:
        unit = queue.pop(0)
        spot = _place(unit, obstacles, occupied, config, rng)
        if spot is None:
            if unit.size == 1:
                raise RuntimeError(f"no free walkable space left after {len(placed)} units")
            queue[:0] = [_Unit(1, unit.standing, stop_and_turn=unit.stop_and_turn)] * unit.size
            continue
        placed.append((unit, spot))
        members = np.concatenate([_xy(spot.xy), np.full((unit.size, 1), config.personal_radius)], 1)
        occupied = np.concatenate([occupied, members])
    return placed


def _roles(
    placed: list[tuple[_Unit, _Placed]], config: CrowdConfig, rng: np.random.Generator
) -> Roles:
    count = sum(unit.size for unit, _ in placed)
    speed = _draw_speeds(config, count, rng)
    group = np.full(count, -1, dtype=np.int64)
    leader = np.arange(count, dtype=np.int64)
    standing = np.zeros(count, dtype=bool)
    stop_and_turn = np.zeros(count, dtype=bool)
    row = 0
    for g, (unit, _) in enumerate(placed):
        rows = slice(row, row + unit.size)
        standing[rows] = unit.standing
        stop_and_turn[rows] = unit.stop_and_turn
        if unit.size > 1:
            group[rows] = g
            if not unit.standing:
                leader[rows] = row
                # The group walks at the pace of its slowest member.
                speed[row] = speed[rows].min()
        row += unit.size
    empty = np.zeros(0, dtype=complex)
    return Roles(
        preferred_speed=speed,
        max_speed=1.3 * speed,
        stop_and_turn=stop_and_turn,
        standing=standing,
        group=group,
        leader=leader,
        slot=np.concatenate([empty, *(spot.slot for _, spot in placed)]),
        trail_slot=np.concatenate([empty, *(spot.trail_slot for _, spot in placed)]),
    )


def _pick_waypoints(
    obstacles: _Obstacles, xy: np.ndarray, config: CrowdConfig, rng: np.random.Generator
) -> np.ndarray:
    """New waypoints (M,) for people at xy (M,): free points reachable in a straight line.

    Prefers one at least min_trip away; where no candidate is reachable the person keeps
    its place as waypoint and tries again on the next step.
    """
    m, k = len(xy), config.waypoint_candidates
    candidates = obstacles.sample(m * k, rng, margin=config.personal_radius)  # (M K,)
    start = np.repeat(xy, k)  # (M K,)
    reachable = obstacles.free(candidates, config.personal_radius) & obstacles.path_clear(
        start, candidates, 0.5 * config.wall_clearance
    )
    far = np.abs(candidates - start) >= config.min_trip
    score = (reachable * (1 + far)).reshape(m, k)
    chosen = candidates.reshape(m, k)[np.arange(m), score.argmax(1)]
    return np.where(score.max(1) > 0, chosen, xy)


def _keep_off_walls(
    obstacles: _Obstacles,
    nearby: _Nearby,
    near: _Proximity,
    old: np.ndarray,
    new: np.ndarray,
    clearance: np.ndarray,
) -> np.ndarray:
    """Moves old -> new (P,) made legal, given where the obstacles are from old.

    Motion toward an obstacle is cut where it would come closer than clearance (P, K) (to
    first order, so a person slides along a wall), a move that would still cross a wall is
    dropped, and everyone ends on walkable ground.
    """
    step = new - old  # (P,)
    gap_after = near.gap + _dot(near.normal, step[:, None])  # (P, K)
    step = step + (np.maximum(clearance - gap_after, 0.0) * near.normal).sum(1)
    moved = np.where(nearby.crosses(old, old + step), old, old + step)
    return _clamp_to_rects(moved, obstacles.walkable)


def _wall_clearance(
    near: _Proximity, stride: np.ndarray, foot_reach: np.ndarray, body: float
) -> np.ndarray:
    """How close (P, K) each person's centre may come to each listed obstacle.

    The body keeps ``body`` off everything. Feet swing foot_reach (P,) to and fro along
    the stride direction (P,), so walking toward or away from an obstacle one keeps that
    much farther off; but that margin only stops one coming closer, it never shoves.
    """
    facing = np.abs(_dot(near.normal, stride[:, None]))  # (P, K)
    feet = body + foot_reach[:, None] * facing
    return np.asarray(np.minimum(feet, np.maximum(near.gap, body)))


def _slot_xy(lead_xy: np.ndarray, lead_forward: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """Slots in leader frames (forward + i left) -> world points, for leaders at lead_xy."""
    return np.asarray(lead_xy + slot * lead_forward)


@dataclass(eq=False)
class Crowd:
    """Everyone in a place, one row per person; ``step`` moves them all at once.

    Positions, velocities and waypoints are complex numbers x + iy in the world frame;
    ``centres``, ``bodies`` and ``leg_circles`` give them as (…, 2) / (…, 3) arrays.
    """

    config: CrowdConfig
    ids: np.ndarray  # (P,) int64
    looks: Appearance
    roles: Roles
    position: np.ndarray  # (P,) complex, the body centre between the hip joints
    velocity: np.ndarray  # (P,) complex, m/s
    heading: np.ndarray  # (P,) rad
    gait_phase: np.ndarray  # (P,) rad, half a turn per step; the sway's phase when standing
    activity: np.ndarray  # (P,) int64, Activity
    waypoint: np.ndarray  # (P,) complex
    anchor: np.ndarray  # (P,) complex, where a standing person's feet are planted
    pause_left: np.ndarray  # (P,) s
    stuck_for: np.ndarray  # (P,) s
    _pair_weight: np.ndarray = field(init=False, repr=False)  # (P, P) soft repulsion on/off
    _push_share: np.ndarray = field(init=False, repr=False)  # (P, P) i's share of an overlap
    _followers: np.ndarray = field(init=False, repr=False)  # (F,) rows
    _world: World | None = field(default=None, init=False, repr=False)
    _obstacles: _Obstacles | None = field(default=None, init=False, repr=False)
    _verlet: _VerletList | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        roles = self.roles
        others = ~np.eye(len(self.ids), dtype=bool)  # (P, P)
        # Group members keep their distance through the formation, not by repulsion.
        grouped = (roles.group[:, None] == roles.group[None, :]) & (roles.group[:, None] >= 0)
        self._pair_weight = (others & ~grouped).astype(float)
        mobile = (~roles.standing).astype(float)  # (P,)
        total = mobile[:, None] + mobile[None, :]
        self._push_share = others * mobile[:, None] / np.maximum(total, _EPS)
        self._followers = np.flatnonzero(roles.follower)

    @classmethod
    def spawn(
        cls,
        world: World,
        config: CrowdConfig,
        count: int,
        rng: np.random.Generator,
        keep_clear: Sequence[tuple[float, float, float]] = (),
        first_id: int = 0,
    ) -> Crowd:
        """Place count people on free walkable ground, apart from each other and outside
        the keep_clear circles (x, y, r), such as the robot's."""
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        obstacles = _Obstacles.of(world)
        clear = np.asarray(keep_clear, dtype=float).reshape(-1, 3)
        placed = _place_units(_plan_units(config, count, rng), obstacles, clear, config, rng)
        roles = _roles(placed, config, rng)
        looks = _draw_appearance(config, count, rng)
        empty = np.zeros(0, dtype=complex)
        position = np.concatenate([empty, *(spot.xy for _, spot in placed)])
        heading = np.concatenate([empty.real, *(spot.heading for _, spot in placed)])
        walking = roles.navigator
        waypoint = position.copy()
        waypoint[walking] = _pick_waypoints(obstacles, position[walking], config, rng)
        heading = np.where(walking, np.angle(waypoint - position), heading)
        heading = heading[roles.leader]  # followers set off the way their leader does
        velocity = walking * roles.preferred_speed * np.exp(1j * heading)
        activity = np.where(roles.standing, Activity.STANDING, Activity.WALKING)
        crowd = cls(
            config=config,
            ids=first_id + np.arange(count, dtype=np.int64),
            looks=looks,
            roles=roles,
            position=position,
            velocity=velocity[roles.leader],
            heading=heading,
            gait_phase=rng.uniform(0.0, 2.0 * np.pi, count),
            activity=activity.astype(np.int64),
            waypoint=waypoint,
            anchor=position.copy(),
            pause_left=np.zeros(count),
            stuck_for=np.zeros(count),
        )
        crowd._use(world, obstacles)
        return crowd

    def __len__(self) -> int:
        return len(self.ids)

    def step(
        self,
        dt: float,
        world: World,
        rng: np.random.Generator,
        robot_xy: np.ndarray | None = None,
    ) -> None:
        """Advance everyone by dt seconds; the robot at robot_xy (2,) is avoided."""
        if dt <= 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if len(self.ids) == 0:
            return
        cfg, roles = self.config, self.roles
        obstacles, verlet = self._obstacles_of(world)
        robot = None if robot_xy is None else complex(robot_xy[0], robot_xy[1])
        self._update_activity(dt, obstacles, rng)
        walking = self.activity == Activity.WALKING  # (P,)
        forward = np.exp(1j * self.heading)  # (P,)
        max_move = roles.max_speed * dt + cfg.contact_radius  # pushes included
        nearby = verlet.nearby(self.position, max_move)
        near = _Proximity.of(nearby, self.position)
        desired = self._desired_velocity(forward, walking, obstacles)
        accel = (desired - self.velocity) / cfg.relaxation_s
        accel = accel + self._repulsion(forward, near, robot) * walking
        velocity = self.velocity + _clip_norm(accel, cfg.max_accel) * dt
        proposed = self.position + _clip_norm(velocity, roles.max_speed) * dt
        proposed = self._keep_apart(proposed, robot)
        clearance = _wall_clearance(
            near, self._stride_direction(), 0.5 * self.step_length(), cfg.wall_clearance
        )
        moved = _keep_off_walls(obstacles, nearby, near, self.position, proposed, clearance)
        # Contact pushes may move one faster than one walks, but not speed up one's gait.
        walked = _clip_norm((moved - self.position) / dt, roles.max_speed)
        self.velocity = np.where(roles.standing, 0.0, walked)
        self._turn(dt, walking)
        self._advance_gait(dt)
        sway = cfg.sway_amplitude * np.sin(self.gait_phase) * 1j * np.exp(1j * self.heading)
        self.position = np.where(roles.standing, self.anchor + sway, moved)

    def _obstacles_of(self, world: World) -> tuple[_Obstacles, _VerletList]:
        if world is not self._world or self._obstacles is None or self._verlet is None:
            return self._use(world, _Obstacles.of(world))
        return self._obstacles, self._verlet

    def _use(self, world: World, obstacles: _Obstacles) -> tuple[_Obstacles, _VerletList]:
        cfg = self.config
        # Beyond this the wall repulsion is below exp(-6) of its contact value.
        reach = cfg.wall_clearance + 6.0 * cfg.wall_repulsion_range
        verlet = _VerletList(obstacles, len(self.ids), _VERLET_SIZE, reach)
        self._world, self._obstacles, self._verlet = world, obstacles, verlet
        return obstacles, verlet

    def _update_activity(self, dt: float, obstacles: _Obstacles, rng: np.random.Generator) -> None:
        """Arrivals, stops, the end of pauses and being stuck; followers copy their leader."""
        cfg, roles = self.config, self.roles
        walking_code, paused_code = Activity.WALKING, Activity.PAUSED
        walking = roles.navigator & (self.activity == walking_code)
        arrived = walking & (np.abs(self.waypoint - self.position) < cfg.waypoint_tolerance)
        spontaneous = rng.random(len(self.ids)) < cfg.stop_rate_hz * dt
        stops = walking & roles.stop_and_turn & (arrived | spontaneous)
        if stops.any():
            self.activity[stops] = paused_code
            self.pause_left[stops] = _uniform(rng, cfg.pause_s, int(stops.sum()))
        paused = roles.navigator & (self.activity == paused_code)
        self.pause_left = self.pause_left - dt * paused
        resume = paused & (self.pause_left <= 0.0)
        slow = np.abs(self.velocity) < 0.1 * roles.preferred_speed
        self.stuck_for = np.where(walking & ~stops & slow, self.stuck_for + dt, 0.0)
        repick = (arrived & ~stops) | resume | (self.stuck_for > cfg.stuck_s)
        if repick.any():
            self.waypoint[repick] = _pick_waypoints(obstacles, self.position[repick], cfg, rng)
            self.activity[resume] = walking_code
            self.stuck_for[repick] = 0.0
        if len(self._followers):
            self.activity = self.activity[roles.leader]
            self.waypoint = self.waypoint[roles.leader]

    def _desired_velocity(
        self, forward: np.ndarray, walking: np.ndarray, obstacles: _Obstacles
    ) -> np.ndarray:
        """(P,): toward the waypoint once turned to it; followers hold their slot."""
        roles = self.roles
        to_waypoint = self.waypoint - self.position  # (P,)
        direction = to_waypoint / np.maximum(np.abs(to_waypoint), _EPS)
        # Walk off only once roughly facing the way: full speed within 90 degrees.
        facing = np.clip(2.0 * _dot(forward, direction) + 1.0, 0.0, 1.0)
        desired = direction * (roles.preferred_speed * facing * (walking & roles.navigator))
        f = self._followers
        if len(f):
            lead = roles.leader[f]
            lead_xy, lead_forward = self.position[lead], forward[lead]  # (F,)
            beside = _slot_xy(lead_xy, lead_forward, roles.slot[f])
            behind = _slot_xy(lead_xy, lead_forward, roles.trail_slot[f])
            target = np.where(obstacles.crosses(lead_xy, beside), behind, beside)
            desired[f] = self.velocity[lead] + self.config.formation_gain * (
                target - self.position[f]
            )
        return _clip_norm(desired, roles.max_speed)

    def _repulsion(
        self, forward: np.ndarray, near: _Proximity, robot: complex | None
    ) -> np.ndarray:
        """Social-force accelerations (P,) away from people, obstacles and the robot.

        Only walkers feel them: paused and standing people stand their ground, and only
        contact moves them.
        """
        cfg = self.config
        diff = self.position[:, None] - self.position[None, :]  # (P, P) from j to i
        people = self._social_push(
            diff, forward[:, None], 2.0 * cfg.personal_radius, cfg.person_repulsion_range
        )
        accel = cfg.person_repulsion * (people * self._pair_weight).sum(1)
        wall = np.exp((cfg.wall_clearance - near.gap) / cfg.wall_repulsion_range)  # (P, K)
        accel = accel + cfg.wall_repulsion * (wall * near.normal).sum(1)
        if robot is not None:
            reach = cfg.robot_radius + cfg.personal_radius
            bot = self._social_push(
                self.position - robot, forward, reach, cfg.robot_repulsion_range
            )
            accel = accel + cfg.robot_repulsion * bot
        return np.asarray(accel)

    def _social_push(
        self, diff: np.ndarray, forward: np.ndarray, reach: float, falloff: float
    ) -> np.ndarray:
        """Unit-strength pushes along diff (from the other to oneself), broadcast.

        Exponential in the gap to reach, weaker for what is behind (anisotropy), and
        turned to one's right for what is ahead, which breaks head-on deadlocks.
        """
        cfg = self.config
        dist = np.maximum(np.abs(diff), _EPS)
        away = diff / dist
        ahead = -_dot(forward, away)  # cos of the bearing of the other from one's heading
        weight = cfg.anisotropy + (1.0 - cfg.anisotropy) * 0.5 * (1.0 + ahead)
        turn = np.where(ahead > 0.0, 1.0 + 1j * cfg.pass_bias, 1.0)
        return np.asarray(np.exp((reach - dist) / falloff) * weight * away * turn)

    def _keep_apart(self, proposed: np.ndarray, robot: complex | None) -> np.ndarray:
        """Hard contact: overlapping people are pushed apart, only the mobile ones moving."""
        cfg = self.config
        diff = proposed[:, None] - proposed[None, :]  # (P, P)
        dist = np.maximum(np.abs(diff), _EPS)
        overlap = np.maximum(2.0 * cfg.contact_radius - dist, 0.0) * self._push_share
        proposed = proposed + (overlap / dist * diff).sum(1)
        if robot is not None:
            rel = proposed - robot
            d = np.maximum(np.abs(rel), _EPS)
            overlap_robot = np.maximum(cfg.robot_radius + cfg.contact_radius - d, 0.0)
            proposed = proposed + overlap_robot * ~self.roles.standing / d * rel
        return np.asarray(proposed)

    def _turn(self, dt: float, walking: np.ndarray) -> None:
        """Headings follow the walking direction, or the way to go when slow, at a bounded rate."""
        roles = self.roles
        slow_target = np.where(
            roles.follower, self.heading[roles.leader], np.angle(self.waypoint - self.position)
        )
        slow_target = np.where(walking, slow_target, self.heading)
        moving = np.abs(self.velocity) > _HEADING_FROM_VELOCITY_SPEED
        target = np.where(moving, np.angle(self.velocity), slow_target)
        limit = self.config.turn_rate * dt
        turn = np.clip(_wrap(target - self.heading), -limit, limit) * ~roles.standing
        self.heading = _wrap(self.heading + turn)

    def _advance_gait(self, dt: float) -> None:
        cfg = self.config
        steps_per_s = self.looks.cadence * self._speed_ratio() ** cfg.cadence_exponent
        rate = np.where(self.roles.standing, 2.0 * np.pi * cfg.sway_hz, np.pi * steps_per_s)
        self.gait_phase = (self.gait_phase + rate * dt) % (2.0 * np.pi)

    def _stride_direction(self) -> np.ndarray:
        """Unit vectors (P,) along which the feet swing: the way one moves, else one faces.

        Moving other than straight ahead (pushed, or still turning) is stepping that way.
        """
        speed = np.abs(self.velocity)
        return np.where(
            speed > _EPS, self.velocity / np.maximum(speed, _EPS), np.exp(1j * self.heading)
        )

    def _speed_ratio(self) -> np.ndarray:
        return np.asarray(np.abs(self.velocity) / self.config.cadence_reference_speed)

    def step_length(self) -> np.ndarray:
        """Current step length (P,) in m: how far apart the feet are at double support.

        Cadence grows as speed**e and step length as speed**(1 - e), so that a slower walk
        has both shorter steps and fewer of them.
        """
        cfg = self.config
        typical = cfg.cadence_reference_speed / self.looks.cadence  # (P,)
        return np.asarray(typical * self._speed_ratio() ** (1.0 - cfg.cadence_exponent))

    def leg_circles(self, scan_height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cut of legs (or of a skirt, a coat, the hips) by the plane z = scan_height.

        Returns circles (D, 3) x y r in the world frame, the owner id of each (D,), and its
        LiDAR dropout probability (D,).
        """
        left, right, radius = self._legs_at(scan_height)
        blob, blob_radius = self._blobs_at(scan_height)
        two, one = np.flatnonzero(~blob), np.flatnonzero(blob)
        rows = np.concatenate([two, two, one])  # (D,)
        centres = np.concatenate([left[two], right[two], self._planted_at(scan_height)[one]])
        radii = np.concatenate([radius[two], radius[two], blob_radius[one]])
        centres = self._pressed_out(centres, radii, rows)
        circles = np.stack([centres.real, centres.imag, radii], axis=-1)
        return circles, self.ids[rows], self.looks.dropout[rows]

    def _planted_at(self, h: float) -> np.ndarray:
        """(P,) the point below the hips at height h: standing people sway above their feet."""
        planted = np.where(self.roles.standing, self.anchor - self.position, 0.0)
        return np.asarray(self.position + self._down(h) * planted)

    def _down(self, h: float) -> np.ndarray:
        """(P,) how far down the leg, from hip (0) to foot (1), height h cuts it."""
        return np.asarray(np.clip(1.0 - h / self.looks.hip_height, 0.0, 1.0))

    def _legs_at(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Left and right leg centres (P,) complex and their radius (P,) at height h.

        A leg is a line from its hip joint to its foot, so its cut swings like the foot,
        less and less toward the hip.
        """
        looks = self.looks
        lateral = 0.5j * looks.leg_separation * np.exp(1j * self.heading)  # (P,)
        still = np.clip(1.0 - np.abs(self.velocity) / _STANCE_FADE_SPEED, 0.0, 1.0)
        swing = 0.5 * (self.step_length() * np.sin(self.gait_phase) + looks.stance * still)
        foot = self._down(h) * swing * self._stride_direction()  # left foot from its hip
        middle = self._planted_at(h)
        radius = np.interp(h * _PROFILE_BODY_HEIGHT / looks.height, _PROFILE_Z, _PROFILE_RADIUS)
        radius = radius * looks.leg_build + looks.looseness
        return middle + lateral + foot, middle - lateral - foot, radius

    def _blobs_at(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(P,) bool: height h cuts one blob, not two legs (a skirt, a coat, the hips);
        and the blob's radius (P,)."""
        looks = self.looks
        above_hips = h >= looks.hip_height
        hips = 0.5 * looks.leg_separation + _PROFILE_RADIUS[-1] * looks.leg_build
        blob = above_hips | (looks.wide & (looks.hem_height < h))
        return blob, np.where(above_hips, hips, looks.wide_radius)

    def _pressed_out(self, centres: np.ndarray, radii: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Circles (D,) of the people in rows (D,) moved out of the obstacles they overlap,
        toward their owner's side: a foot brushes a wall, it never goes into it."""
        if self._verlet is None or self._verlet.size == 0 or len(rows) == 0:
            return centres
        nearby = self._verlet.listed(rows)  # (D, K)
        body = nearby.offsets(self.position[rows])
        side = body / np.maximum(np.abs(body), _EPS)  # (D, K) toward the owner
        height = _dot(side, nearby.offsets(centres))  # signed, above each capsule's axis
        overlap = np.maximum(nearby.radius + radii[:, None] - height, 0.0)
        return np.asarray(centres + (overlap * side).sum(1))

    def bodies(self) -> Bodies:
        """Everyone as upright cylinders, for the camera."""
        return Bodies(
            ids=self.ids.copy(),
            xy=_xy(self.position),
            height=self.looks.height.copy(),
            radius=self.looks.shoulder_radius.copy(),
        )

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth: ids (P,) and body centres (P, 2), between the hips, not the feet."""
        return self.ids.copy(), _xy(self.position)
