"""Static geometry of a simulated place, in the world frame (x, y in metres, z up).

Everything is arrays so that ray casting over a whole scan is a handful of numpy ops.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Annotated, Any, TypeVar

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    NonNegativeInt,
    model_validator,
)


class ObstacleKind(IntEnum):
    """Round static obstacles at scan height; several look like legs to a 2D LiDAR."""

    TABLE_LEG = 0
    CHAIR_LEG = 1
    POLE = 2
    BIN = 3
    BUSH = 4
    PILLAR = 5
    MANNEQUIN = 6


@dataclass(frozen=True)
class World:
    """A place: walls, round obstacles, low occluders, walkable areas.

    walls: full-height segments; they block LiDAR beams and camera rays alike.
    circles: round obstacles cut by the scan plane; ``circle_height`` is their top
    (camera occlusion), ``circle_noise`` extra range noise (foliage), ``*_dropout`` the
    probability that a beam hitting the surface gives no return (dark, shiny, glass).
    tables: axis-aligned boxes above the scan plane that hide what is behind and below
    them from the camera (table tops, counters); their legs are in ``circles``.
    walkable: axis-aligned rectangles where people and the robot may go.
    person_like: static things an image detector may mistake for a person (posters,
    mannequins, coats on a rack): x, y, height.
    """

    walls: np.ndarray  # (S, 4) x1 y1 x2 y2
    wall_dropout: np.ndarray  # (S,)
    circles: np.ndarray  # (C, 3) x y radius
    circle_kind: np.ndarray  # (C,) int, ObstacleKind
    circle_height: np.ndarray  # (C,)
    circle_noise: np.ndarray  # (C,) std of extra range noise, m
    circle_dropout: np.ndarray  # (C,)
    tables: np.ndarray  # (K, 6) x_min y_min x_max y_max z_bottom z_top
    walkable: np.ndarray  # (R, 4) x_min y_min x_max y_max
    person_like: np.ndarray  # (Q, 3) x y height
    outdoor: bool = False

    def __post_init__(self) -> None:
        shapes = {
            "walls": (self.walls, 4),
            "circles": (self.circles, 3),
            "tables": (self.tables, 6),
            "walkable": (self.walkable, 4),
            "person_like": (self.person_like, 3),
        }
        for name, (arr, width) in shapes.items():
            if arr.ndim != 2 or arr.shape[1] != width:
                raise ValueError(f"World.{name} must be (n, {width}), got {arr.shape}")
        c = len(self.circles)
        for name in ("circle_kind", "circle_height", "circle_noise", "circle_dropout"):
            if len(getattr(self, name)) != c:
                raise ValueError(f"World.{name} must have one entry per circle ({c})")
        if len(self.wall_dropout) != len(self.walls):
            raise ValueError("World.wall_dropout must have one entry per wall")
        if len(self.walkable) == 0:
            raise ValueError("a world needs at least one walkable area")


# ---------------------------------------------------------------------------
# Generators
# ---------------------------------------------------------------------------

_FROZEN = ConfigDict(frozen=True, extra="forbid")

_T = TypeVar("_T", int, float)


def _ordered(span: tuple[_T, _T]) -> tuple[_T, _T]:
    if span[0] > span[1]:
        raise ValueError(f"a range must be (low, high), got {span}")
    return span


Span = Annotated[tuple[NonNegativeFloat, NonNegativeFloat], AfterValidator(_ordered)]
"""A (low, high) interval that a generator samples uniformly."""
CountSpan = Annotated[tuple[NonNegativeInt, NonNegativeInt], AfterValidator(_ordered)]
"""An inclusive (low, high) range of counts."""
Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class Surfaces(BaseModel):
    """How often a wall is hard for a LiDAR to see: dark paint, glass, polished metal."""

    model_config = _FROZEN

    dark_prob: Probability = 0.1
    glass_prob: Probability = 0.08
    plain_dropout: Span = (0.0, 0.02)
    dark_dropout: Span = (0.1, 0.4)
    glass_dropout: Span = (0.6, 0.95)


class CorridorParams(BaseModel):
    """A hospital corridor: rooms behind doors, alcoves, side corridors, things by the walls."""

    model_config = _FROZEN

    length: Span = (30.0, 50.0)
    width: Span = (2.0, 3.5)
    bay_length: Span = (3.0, 6.0)
    room_depth: Span = (3.0, 5.0)
    door_prob: Probability = 0.35
    alcove_prob: Probability = 0.15
    junctions: CountSpan = (0, 2)
    junction_length: Span = (6.0, 12.0)
    furniture_prob: Probability = Field(0.6, description="per plain wall bay")
    posters: CountSpan = (1, 4)
    surfaces: Surfaces = Surfaces()

    @model_validator(mode="after")
    def _fits(self) -> CorridorParams:
        if self.door_prob + self.alcove_prob > 1.0:
            raise ValueError("door_prob + alcove_prob must not exceed 1")
        if self.bay_length[0] < 2.0 or self.length[0] < self.bay_length[0]:
            raise ValueError("bays must be at least 2 m long and fit into the corridor")
        return self


class HallParams(BaseModel):
    """A large room: pillars, tables with chairs, bins, a glass facade, mannequins."""

    model_config = _FROZEN

    size: Span = (10.0, 25.0)
    pillar_spacing: Span = (5.0, 8.0)
    square_pillar_prob: Probability = 0.3
    tables: CountSpan = (2, 8)
    bins: CountSpan = (1, 4)
    doors: CountSpan = (1, 3)
    glass_facade_prob: Probability = 0.5
    mannequins: CountSpan = (0, 2)
    posters: CountSpan = (1, 4)
    surfaces: Surfaces = Surfaces()


class CafeParams(BaseModel):
    """A cafe: a counter, a dense grid of small tables with chairs, a glass storefront."""

    model_config = _FROZEN

    size_x: Span = (8.0, 15.0)
    size_y: Span = (7.0, 12.0)
    spacing_x: Span = Field((2.4, 2.9), description="table grid along x; chairs sit on +-x")
    spacing_y: Span = (1.8, 2.3)
    table_prob: Probability = 0.8
    side_chair_prob: Probability = Field(0.2, description="an extra chair on a +-y side")
    counter_length: Span = (3.0, 6.0)
    stools: CountSpan = (0, 4)
    bins: CountSpan = (1, 2)
    posters: CountSpan = (1, 3)
    surfaces: Surfaces = Surfaces(dark_prob=0.2)


class PlazaParams(BaseModel):
    """An open square: facades at the border (some beyond range), street furniture, bushes."""

    model_config = _FROZEN

    size: Span = (30.0, 50.0)
    facade_prob: Probability = Field(0.6, description="per side of the square")
    facade_offset: Span = Field((0.0, 12.0), description="facade distance beyond the square, m")
    shopfront_prob: Probability = 0.35
    lamp_posts: CountSpan = (4, 10)
    bollard_rows: CountSpan = (1, 3)
    planters: CountSpan = (2, 5)
    trees: CountSpan = (2, 8)
    bins: CountSpan = (2, 6)
    benches: CountSpan = (2, 6)
    statues: CountSpan = (0, 2)
    surfaces: Surfaces = Surfaces(glass_prob=0.0)


def _uniform(rng: np.random.Generator, span: tuple[float, float]) -> float:
    return float(rng.uniform(span[0], span[1]))


def _count(rng: np.random.Generator, span: tuple[int, int]) -> int:
    return int(rng.integers(span[0], span[1] + 1))


def _wall_dropout(rng: np.random.Generator, surfaces: Surfaces) -> float:
    u = rng.random()
    if u < surfaces.glass_prob:
        return _uniform(rng, surfaces.glass_dropout)
    if u < surfaces.glass_prob + surfaces.dark_prob:
        return _uniform(rng, surfaces.dark_dropout)
    return _uniform(rng, surfaces.plain_dropout)


@dataclass
class _Parts:
    """A world under construction; ``footprints`` (x, y, r) keep placed things apart."""

    walls: list[tuple[float, float, float, float]] = field(default_factory=list)
    wall_dropout: list[float] = field(default_factory=list)
    circles: list[tuple[float, float, float]] = field(default_factory=list)
    circle_kind: list[int] = field(default_factory=list)
    circle_height: list[float] = field(default_factory=list)
    circle_noise: list[float] = field(default_factory=list)
    circle_dropout: list[float] = field(default_factory=list)
    tables: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    walkable: list[tuple[float, float, float, float]] = field(default_factory=list)
    person_like: list[tuple[float, float, float]] = field(default_factory=list)
    footprints: list[tuple[float, float, float]] = field(default_factory=list)

    def wall(self, x1: float, y1: float, x2: float, y2: float, dropout: float) -> None:
        if np.hypot(x2 - x1, y2 - y1) > 1e-6:
            self.walls.append((x1, y1, x2, y2))
            self.wall_dropout.append(dropout)

    def box(self, x0: float, y0: float, x1: float, y1: float, dropout: float) -> None:
        """The four walls of an axis-aligned box (a solid counter, a square pillar)."""
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
        for (ax, ay), (bx, by) in itertools.pairwise(corners):
            self.wall(ax, ay, bx, by, dropout)

    def circle(
        self,
        x: float,
        y: float,
        radius: float,
        kind: ObstacleKind,
        height: float,
        *,
        noise: float = 0.0,
        dropout: float = 0.0,
    ) -> None:
        self.circles.append((x, y, radius))
        self.circle_kind.append(int(kind))
        self.circle_height.append(height)
        self.circle_noise.append(noise)
        self.circle_dropout.append(dropout)

    def is_free(self, x: float, y: float, radius: float) -> bool:
        if not self.footprints:
            return True
        f = np.asarray(self.footprints)  # (F, 3)
        return bool(np.all(np.hypot(f[:, 0] - x, f[:, 1] - y) >= f[:, 2] + radius))

    def reserve(self, x: float, y: float, radius: float) -> None:
        self.footprints.append((x, y, radius))

    def build(self, *, outdoor: bool = False) -> World:
        def arr(rows: list[Any], width: int) -> np.ndarray:
            return np.asarray(rows, dtype=float).reshape(-1, width)

        return World(
            walls=arr(self.walls, 4),
            wall_dropout=np.asarray(self.wall_dropout, dtype=float),
            circles=arr(self.circles, 3),
            circle_kind=np.asarray(self.circle_kind, dtype=np.int64),
            circle_height=np.asarray(self.circle_height, dtype=float),
            circle_noise=np.asarray(self.circle_noise, dtype=float),
            circle_dropout=np.asarray(self.circle_dropout, dtype=float),
            tables=arr(self.tables, 6),
            walkable=arr(self.walkable, 4),
            person_like=arr(self.person_like, 3),
            outdoor=outdoor,
        )


def _place_free(
    parts: _Parts,
    rng: np.random.Generator,
    bounds: tuple[float, float, float, float],
    radius: float,
    tries: int = 40,
) -> tuple[float, float] | None:
    """A uniform point in bounds whose footprint overlaps nothing placed yet, or None."""
    x0, y0, x1, y1 = bounds
    if x1 <= x0 or y1 <= y0:
        return None
    for _ in range(tries):
        x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
        if parts.is_free(x, y, radius):
            return x, y
    return None


def _rotated(x: float, y: float, yaw: float, dx: float, dy: float) -> tuple[float, float]:
    c, s = np.cos(yaw), np.sin(yaw)
    return float(x + c * dx - s * dy), float(y + s * dx + c * dy)


# --- furniture: each draws its own sizes and adds its circles / walls / boxes -------------


def _legs(
    parts: _Parts,
    centre: tuple[float, float, float],
    half: tuple[float, float],
    radius: float,
    kind: ObstacleKind,
    height: float,
    dropout: float,
) -> None:
    """Four legs at the corners of a (2 half_x) x (2 half_y) rectangle rotated by yaw."""
    x, y, yaw = centre
    for sx, sy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        lx, ly = _rotated(x, y, yaw, sx * half[0], sy * half[1])
        parts.circle(lx, ly, radius, kind, height, dropout=dropout)


def _chair(parts: _Parts, rng: np.random.Generator, x: float, y: float, yaw: float) -> None:
    half = 0.5 * _uniform(rng, (0.38, 0.42))
    radius = _uniform(rng, (0.01, 0.025))
    # Chromed legs often give no echo.
    _legs(
        parts, (x, y, yaw), (half, half), radius, ObstacleKind.CHAIR_LEG, 0.85, rng.uniform(0, 0.1)
    )
    parts.reserve(x, y, 0.3)


def _table(
    parts: _Parts,
    rng: np.random.Generator,
    x: float,
    y: float,
    size: tuple[float, float],
    *,
    pedestal: bool = False,
) -> None:
    """A table top (a camera occluder at about 0.75 m) on four legs or one pedestal."""
    hx, hy = 0.5 * size[0], 0.5 * size[1]
    z_top = _uniform(rng, (0.72, 0.78))
    parts.tables.append((x - hx, y - hy, x + hx, y + hy, z_top - 0.03, z_top))
    if pedestal:
        parts.circle(x, y, _uniform(rng, (0.03, 0.05)), ObstacleKind.TABLE_LEG, z_top)
    else:
        inset = 0.04
        radius = _uniform(rng, (0.01, 0.025))
        _legs(
            parts,
            (x, y, 0.0),
            (hx - inset, hy - inset),
            radius,
            ObstacleKind.TABLE_LEG,
            z_top,
            rng.uniform(0, 0.05),
        )
    parts.reserve(x, y, float(np.hypot(hx, hy)))


def _chair_at_table(
    parts: _Parts,
    rng: np.random.Generator,
    seat: tuple[float, float],
    normal: tuple[float, float],
) -> None:
    """A chair at a seat position, pushed back along the table side's outward normal."""
    push = _uniform(rng, (0.0, 0.25))
    x, y = seat[0] + push * normal[0], seat[1] + push * normal[1]
    yaw = float(np.arctan2(normal[1], normal[0]) + rng.normal(0.0, 0.3))
    _chair(parts, rng, x, y, yaw)


def _table_with_chairs(
    parts: _Parts, rng: np.random.Generator, x: float, y: float, along_x: bool
) -> None:
    """A 0.8 x 1.2 m table with up to six chairs: one at each end, two on each long side."""
    half_long, half_short = 0.5 * _uniform(rng, (1.15, 1.25)), 0.5 * _uniform(rng, (0.75, 0.85))
    # Seats in the table's (long, short) axes: position and outward normal.
    seats = [((half_long + 0.3, 0.0), (1.0, 0.0)), ((-half_long - 0.3, 0.0), (-1.0, 0.0))]
    seats += [
        ((su * 0.3, sv * (half_short + 0.3)), (0.0, sv)) for su in (-1.0, 1.0) for sv in (-1.0, 1.0)
    ]
    if along_x:
        _table(parts, rng, x, y, (2 * half_long, 2 * half_short))
    else:
        _table(parts, rng, x, y, (2 * half_short, 2 * half_long))
        seats = [((v, u), (nv, nu)) for (u, v), (nu, nv) in seats]
    for (dx, dy), normal in seats:
        if rng.random() < 0.7:
            _chair_at_table(parts, rng, (x + dx, y + dy), normal)


def _bin(parts: _Parts, rng: np.random.Generator, x: float, y: float, radius: float) -> None:
    parts.circle(
        x, y, radius, ObstacleKind.BIN, _uniform(rng, (0.6, 1.0)), dropout=rng.uniform(0, 0.2)
    )
    parts.reserve(x, y, radius)


def _mannequin(parts: _Parts, rng: np.random.Generator, x: float, y: float) -> None:
    """A figure the camera takes for a person; on two legs it fools the LiDAR as well."""
    height = _uniform(rng, (1.7, 1.85))
    parts.person_like.append((x, y, height))
    if rng.random() < 0.5:
        yaw = float(rng.uniform(-np.pi, np.pi))
        half_gap = 0.5 * _uniform(rng, (0.15, 0.25))
        radius = _uniform(rng, (0.04, 0.06))
        for side in (-1.0, 1.0):
            lx, ly = _rotated(x, y, yaw, 0.0, side * half_gap)
            parts.circle(lx, ly, radius, ObstacleKind.MANNEQUIN, height)
    else:
        parts.circle(x, y, _uniform(rng, (0.015, 0.025)), ObstacleKind.POLE, height)
    parts.reserve(x, y, 0.35)


def _coat_rack(parts: _Parts, rng: np.random.Generator, x: float, y: float) -> None:
    """Coats hanging on a pole: person-like to the camera, a thin pole to the LiDAR."""
    height = _uniform(rng, (1.65, 1.85))
    parts.circle(x, y, _uniform(rng, (0.015, 0.025)), ObstacleKind.POLE, height)
    parts.person_like.append((x, y, height))
    parts.reserve(x, y, 0.3)


def _walking_frame(parts: _Parts, rng: np.random.Generator, x: float, y: float, yaw: float) -> None:
    half = (0.5 * _uniform(rng, (0.4, 0.5)), 0.5 * _uniform(rng, (0.45, 0.55)))
    _legs(parts, (x, y, yaw), half, _uniform(rng, (0.01, 0.015)), ObstacleKind.POLE, 0.85, 0.1)
    parts.reserve(x, y, 0.35)


def _wheelchair(parts: _Parts, rng: np.random.Generator, x: float, y: float, yaw: float) -> None:
    """Two big wheels (short, spoked segments) and the front frame tubes."""
    half_track = 0.5 * _uniform(rng, (0.55, 0.65))
    half_wheel = 0.5 * _uniform(rng, (0.5, 0.6))
    for side in (-1.0, 1.0):
        ax, ay = _rotated(x, y, yaw, -half_wheel, side * half_track)
        bx, by = _rotated(x, y, yaw, half_wheel, side * half_track)
        parts.wall(ax, ay, bx, by, dropout=_uniform(rng, (0.3, 0.5)))
        fx, fy = _rotated(x, y, yaw, half_wheel + 0.3, side * (half_track - 0.1))
        parts.circle(fx, fy, 0.012, ObstacleKind.POLE, 0.6)
    parts.reserve(x, y, 0.55)


def _pole(parts: _Parts, rng: np.random.Generator, x: float, y: float) -> None:
    """An IV stand or sign post."""
    parts.circle(x, y, _uniform(rng, (0.012, 0.03)), ObstacleKind.POLE, _uniform(rng, (1.5, 2.2)))
    parts.reserve(x, y, 0.25)


def _bush(parts: _Parts, rng: np.random.Generator, x: float, y: float) -> None:
    radius = _uniform(rng, (0.3, 0.7))
    parts.circle(
        x,
        y,
        radius,
        ObstacleKind.BUSH,
        _uniform(rng, (0.6, 1.5)),
        noise=_uniform(rng, (0.05, 0.15)),
        dropout=_uniform(rng, (0.15, 0.4)),
    )
    parts.reserve(x, y, radius)


def _bench(parts: _Parts, rng: np.random.Generator, x: float, y: float, along_x: bool) -> None:
    """A bench: four legs under a low seat (the seat hides little, but it is a box)."""
    long_, deep = 0.5 * _uniform(rng, (1.5, 2.0)), 0.5 * _uniform(rng, (0.4, 0.5))
    hx, hy = (long_, deep) if along_x else (deep, long_)
    seat = _uniform(rng, (0.42, 0.48))
    parts.tables.append((x - hx, y - hy, x + hx, y + hy, seat - 0.05, seat))
    _legs(
        parts,
        (x, y, 0.0),
        (hx - 0.05, hy - 0.05),
        _uniform(rng, (0.025, 0.05)),
        ObstacleKind.CHAIR_LEG,
        seat,
        0.05,
    )
    parts.reserve(x, y, long_ + 0.1)


def _poster(
    parts: _Parts, rng: np.random.Generator, wall: tuple[float, float, float, float], inward: float
) -> None:
    """A person-sized picture on a wall, 2 cm in front of it on the room's side."""
    x1, y1, x2, y2 = wall
    u = rng.uniform(0.2, 0.8)
    length = np.hypot(x2 - x1, y2 - y1)
    nx, ny = -(y2 - y1) / length * inward, (x2 - x1) / length * inward
    parts.person_like.append(
        (
            float(x1 + u * (x2 - x1) + 0.02 * nx),
            float(y1 + u * (y2 - y1) + 0.02 * ny),
            _uniform(rng, (1.5, 1.9)),
        )
    )


# --- hospital corridor ---------------------------------------------------------------------


def hospital_corridor(rng: np.random.Generator, params: CorridorParams | None = None) -> World:
    """A straight corridor along +x with rooms, alcoves and side corridors on both sides."""
    p = params or CorridorParams()
    length, half_width = _uniform(rng, p.length), 0.5 * _uniform(rng, p.width)
    parts = _Parts()
    parts.walkable.append((0.0, -half_width, length, half_width))
    end_dropouts = [_wall_dropout(rng, p.surfaces) for _ in range(2)]
    parts.wall(0.0, -half_width, 0.0, half_width, end_dropouts[0])
    parts.wall(length, -half_width, length, half_width, end_dropouts[1])
    bays = {side: _bay_edges(rng, p.bay_length, length) for side in (-1.0, 1.0)}
    junction_bays = _pick_junction_bays(rng, bays, _count(rng, p.junctions))
    plain_walls: list[tuple[float, float, float, float, float]] = []
    for side, edges in bays.items():
        room_depth = _uniform(rng, p.room_depth)
        prev_room = False
        for i, (x0, x1) in enumerate(itertools.pairwise(edges)):
            y_wall = side * half_width
            u = rng.random()
            is_room = False
            if (side, i) in junction_bays:
                _side_corridor(parts, rng, p, (x0, x1), y_wall, side)
            elif u < p.door_prob:
                _door_room(parts, rng, p.surfaces, (x0, x1), y_wall, side * room_depth, prev_room)
                is_room = True
            elif u < p.door_prob + p.alcove_prob:
                _alcove(parts, rng, p.surfaces, (x0, x1), y_wall, side)
            else:
                parts.wall(x0, y_wall, x1, y_wall, _wall_dropout(rng, p.surfaces))
                plain_walls.append((x0, y_wall, x1, y_wall, side))
                if rng.random() < p.furniture_prob:
                    _wall_furniture(parts, rng, (x0, x1), y_wall, side)
            prev_room = is_room
    for k in rng.permutation(len(plain_walls))[: _count(rng, p.posters)]:
        x0, y_wall, x1, _, side = plain_walls[k]
        _poster(parts, rng, (x0, y_wall, x1, y_wall), -side)
    return parts.build()


def _bay_edges(
    rng: np.random.Generator, bay_length: tuple[float, float], length: float
) -> list[float]:
    """Bay boundaries 0 = x_0 < ... < x_n = length; the last bay takes the remainder.

    Every bay is at least bay_length[0] long, the last one at most the sum of both bounds.
    """
    edges = [0.0]
    while length - edges[-1] > bay_length[0] + bay_length[1]:
        edges.append(edges[-1] + _uniform(rng, bay_length))
    edges.append(length)
    return edges


def _pick_junction_bays(
    rng: np.random.Generator, bays: dict[float, list[float]], n: int
) -> set[tuple[float, int]]:
    """Inner bays wide enough for a side corridor's opening."""
    candidates = [
        (side, i)
        for side, edges in bays.items()
        for i in range(1, len(edges) - 2)
        if edges[i + 1] - edges[i] >= 2.6
    ]
    chosen = rng.permutation(len(candidates))[:n]
    return {candidates[k] for k in chosen}


def _side_corridor(
    parts: _Parts,
    rng: np.random.Generator,
    p: CorridorParams,
    bay: tuple[float, float],
    y_wall: float,
    side: float,
) -> None:
    x0, x1 = bay
    opening = min(_uniform(rng, (2.0, 3.0)), x1 - x0 - 0.6)
    j0 = x0 + float(rng.uniform(0.3, x1 - x0 - 0.3 - opening))
    j1 = j0 + opening
    y_end = y_wall + side * _uniform(rng, p.junction_length)
    parts.wall(x0, y_wall, j0, y_wall, _wall_dropout(rng, p.surfaces))
    parts.wall(j1, y_wall, x1, y_wall, _wall_dropout(rng, p.surfaces))
    parts.wall(j0, y_wall, j0, y_end, _wall_dropout(rng, p.surfaces))
    parts.wall(j1, y_wall, j1, y_end, _wall_dropout(rng, p.surfaces))
    parts.wall(j0, y_end, j1, y_end, _wall_dropout(rng, p.surfaces))
    # Overlaps the main corridor so that routes can turn into it.
    parts.walkable.append((j0, min(0.0, y_end), j1, max(0.0, y_end)))


def _door_room(
    parts: _Parts,
    rng: np.random.Generator,
    surfaces: Surfaces,
    bay: tuple[float, float],
    y_wall: float,
    depth: float,
    shares_wall: bool,
) -> None:
    """A door in the corridor wall and the room behind it (seen through the door, not entered)."""
    x0, x1 = bay
    door = _uniform(rng, (0.9, 1.4))
    d0 = x0 + float(rng.uniform(0.3, max(0.3, x1 - x0 - 0.3 - door)))
    d1 = min(d0 + door, x1 - 0.1)
    dropout = _wall_dropout(rng, surfaces)
    parts.wall(x0, y_wall, d0, y_wall, dropout)
    parts.wall(d1, y_wall, x1, y_wall, dropout)
    y_back = y_wall + depth
    if not shares_wall:
        parts.wall(x0, y_wall, x0, y_back, dropout)
    parts.wall(x1, y_wall, x1, y_back, dropout)
    parts.wall(x0, y_back, x1, y_back, _wall_dropout(rng, surfaces))
    inward = np.sign(depth)
    if rng.random() < 0.5:
        # A bed against the back wall: a solid box at scan height.
        bx = float(rng.uniform(x0 + 0.2, max(x0 + 0.2, x1 - 1.1)))
        y_far = y_back - inward * 0.05
        y_near = y_far - inward * 2.0
        parts.box(bx, min(y_near, y_far), bx + 0.9, max(y_near, y_far), 0.05)
    else:
        cx = float(rng.uniform(x0 + 0.4, x1 - 0.4))
        _chair(parts, rng, cx, y_back - inward * 0.4, float(rng.uniform(-np.pi, np.pi)))


def _alcove(
    parts: _Parts,
    rng: np.random.Generator,
    surfaces: Surfaces,
    bay: tuple[float, float],
    y_wall: float,
    side: float,
) -> None:
    """A shallow recess with a row of waiting chairs facing the corridor."""
    x0, x1 = bay
    a0, a1 = x0 + 0.4, x1 - 0.4
    y_back = y_wall + side * _uniform(rng, (0.6, 1.2))
    dropout = _wall_dropout(rng, surfaces)
    parts.wall(x0, y_wall, a0, y_wall, dropout)
    parts.wall(a1, y_wall, x1, y_wall, dropout)
    parts.wall(a0, y_wall, a0, y_back, dropout)
    parts.wall(a1, y_wall, a1, y_back, dropout)
    parts.wall(a0, y_back, a1, y_back, dropout)
    n_chairs = int((a1 - a0 - 0.2) // 0.55)
    for k in range(n_chairs):
        if rng.random() < 0.85:
            _chair(parts, rng, a0 + 0.375 + 0.55 * k, y_back - side * 0.3, -side * np.pi / 2)


def _wall_furniture(
    parts: _Parts, rng: np.random.Generator, bay: tuple[float, float], y_wall: float, side: float
) -> None:
    """One thing against a plain corridor wall, kept within about 0.5 m of it."""
    x0, x1 = bay
    x = float(rng.uniform(x0 + 0.6, x1 - 0.6))
    inward = -side
    choice = rng.integers(6)
    if choice == 0:
        # A row of waiting chairs, as many as fit before the bay ends.
        fit = int((x1 - 0.3 - x) // 0.55) + 1
        for k in range(min(_count(rng, (2, 4)), fit)):
            _chair(parts, rng, x + 0.55 * k, y_wall + inward * 0.25, inward * np.pi / 2)
    elif choice == 1:
        radius = _uniform(rng, (0.15, 0.25))
        _bin(parts, rng, x, y_wall + inward * (radius + 0.05), radius)
    elif choice == 2:
        _walking_frame(parts, rng, x, y_wall + inward * 0.3, float(rng.uniform(-np.pi, np.pi)))
    elif choice == 3:
        _pole(parts, rng, x, y_wall + inward * 0.25)
    elif choice == 4:
        _wheelchair(parts, rng, x, y_wall + inward * 0.4, float(rng.normal(0.0, 0.15)))
    else:
        _coat_rack(parts, rng, x, y_wall + inward * 0.3)


# --- rooms: perimeter walls, doorways ------------------------------------------------------


def _perimeter(
    parts: _Parts,
    rng: np.random.Generator,
    surfaces: Surfaces,
    size: tuple[float, float],
    doors: tuple[int, int | None],
    glass_side: int | None,
) -> list[tuple[float, float, float, float]]:
    """Walls of a w x h room, counter-clockwise (inside on the left), split into panels.

    ``doors`` is (how many, on which side or None for any); a glass side gets glass
    panels with mullions, thin poles a beam hits much more often than the glass. Returns
    the opaque panels, where posters can hang.
    """
    w, h = size
    corners = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
    panels: list[tuple[int, tuple[float, float, float, float]]] = []
    for k in range(4):
        (ax, ay), (bx, by) = corners[k], corners[(k + 1) % 4]
        side_len = float(np.hypot(bx - ax, by - ay))
        ux, uy = (bx - ax) / side_len, (by - ay) / side_len
        for t0, t1 in itertools.pairwise(_bay_edges(rng, (3.0, 5.0), side_len)):
            panels.append((k, (ax + t0 * ux, ay + t0 * uy, ax + t1 * ux, ay + t1 * uy)))
    n_doors, door_side = doors
    eligible = [i for i, (k, _) in enumerate(panels) if door_side is None or k == door_side]
    door_panels = {eligible[i] for i in rng.permutation(len(eligible))[:n_doors]}
    opaque = []
    for i, (k, panel) in enumerate(panels):
        glass = k == glass_side
        dropout = _uniform(rng, surfaces.glass_dropout) if glass else _wall_dropout(rng, surfaces)
        if i in door_panels:
            _doorway(parts, rng, panel, dropout, stub=not glass)
        else:
            parts.wall(*panel, dropout)
            if not glass:
                opaque.append(panel)
        if glass:
            x0, y0, x1, y1 = panel
            nx, ny = -(y1 - y0), (x1 - x0)
            norm = float(np.hypot(nx, ny))
            mx, my = x0 + 0.05 * nx / norm, y0 + 0.05 * ny / norm
            parts.circle(mx, my, _uniform(rng, (0.03, 0.05)), ObstacleKind.POLE, 3.0)
    return opaque


def _doorway(
    parts: _Parts,
    rng: np.random.Generator,
    panel: tuple[float, float, float, float],
    dropout: float,
    *,
    stub: bool,
) -> None:
    """An opening in a panel; with ``stub`` a short corridor outside it (else open space)."""
    x0, y0, x1, y1 = panel
    length = float(np.hypot(x1 - x0, y1 - y0))
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    width = min(_uniform(rng, (1.2, 2.0)), length - 0.4)
    t0 = float(rng.uniform(0.2, length - 0.2 - width))
    t1 = t0 + width
    g0 = (x0 + t0 * ux, y0 + t0 * uy)
    g1 = (x0 + t1 * ux, y0 + t1 * uy)
    parts.wall(x0, y0, *g0, dropout)
    parts.wall(*g1, x1, y1, dropout)
    if stub:
        # Outside is on the right of a counter-clockwise perimeter.
        depth = _uniform(rng, (2.0, 4.0))
        ox, oy = uy * depth, -ux * depth
        parts.wall(*g0, g0[0] + ox, g0[1] + oy, dropout)
        parts.wall(*g1, g1[0] + ox, g1[1] + oy, dropout)
        parts.wall(g0[0] + ox, g0[1] + oy, g1[0] + ox, g1[1] + oy, dropout)


def _near_wall(
    rng: np.random.Generator, size: tuple[float, float], inset: float
) -> tuple[float, float]:
    """A random point ``inset`` from a random wall of a w x h room."""
    w, h = size
    side = int(rng.integers(4))
    if side == 0:
        return float(rng.uniform(inset, w - inset)), inset
    if side == 1:
        return w - inset, float(rng.uniform(inset, h - inset))
    if side == 2:
        return float(rng.uniform(inset, w - inset)), h - inset
    return inset, float(rng.uniform(inset, h - inset))


def _bins_by_walls(
    parts: _Parts, rng: np.random.Generator, size: tuple[float, float], n: int
) -> None:
    for _ in range(n):
        radius = _uniform(rng, (0.15, 0.3))
        x, y = _near_wall(rng, size, radius + 0.05)
        if parts.is_free(x, y, radius):
            _bin(parts, rng, x, y, radius)


def _posters(
    parts: _Parts,
    rng: np.random.Generator,
    walls: list[tuple[float, float, float, float]],
    n: int,
) -> None:
    for k in rng.permutation(len(walls))[:n]:
        _poster(parts, rng, walls[k], 1.0)


# --- indoor hall ---------------------------------------------------------------------------


def indoor_hall(rng: np.random.Generator, params: HallParams | None = None) -> World:
    """A large room with a pillar grid, tables and chairs, maybe a glass facade."""
    p = params or HallParams()
    size = (_uniform(rng, p.size), _uniform(rng, p.size))
    w, h = size
    parts = _Parts()
    parts.walkable.append((0.0, 0.0, w, h))
    glass_side = int(rng.integers(4)) if rng.random() < p.glass_facade_prob else None
    walls = _perimeter(parts, rng, p.surfaces, size, (_count(rng, p.doors), None), glass_side)
    _pillar_grid(parts, rng, p, size)
    for _ in range(_count(rng, p.tables)):
        spot = _place_free(parts, rng, (1.6, 1.6, w - 1.6, h - 1.6), _TABLE_GROUP_RADIUS)
        if spot is not None:
            _table_with_chairs(parts, rng, *spot, along_x=bool(rng.random() < 0.5))
            parts.reserve(*spot, _TABLE_GROUP_RADIUS)
    _bins_by_walls(parts, rng, size, _count(rng, p.bins))
    for _ in range(_count(rng, p.mannequins)):
        spot = _place_free(parts, rng, (1.0, 1.0, w - 1.0, h - 1.0), 0.6)
        if spot is not None:
            _mannequin(parts, rng, *spot)
    _posters(parts, rng, walls, _count(rng, p.posters))
    return parts.build()


# A table and its chairs reach about 1.1 m from the table's centre; this leaves aisles.
_TABLE_GROUP_RADIUS = 1.5


def _pillar_grid(
    parts: _Parts, rng: np.random.Generator, p: HallParams, size: tuple[float, float]
) -> None:
    spacing = _uniform(rng, p.pillar_spacing)
    nx, ny = (max(round(s / spacing) - 1, 0) for s in size)
    square = rng.random() < p.square_pillar_prob
    radius = _uniform(rng, (0.2, 0.35))
    for i in range(nx):
        for j in range(ny):
            x, y = size[0] * (i + 1) / (nx + 1), size[1] * (j + 1) / (ny + 1)
            if square:
                parts.box(
                    x - radius, y - radius, x + radius, y + radius, _wall_dropout(rng, p.surfaces)
                )
            else:
                parts.circle(x, y, radius, ObstacleKind.PILLAR, 4.0, dropout=rng.uniform(0, 0.02))
            parts.reserve(x, y, radius * np.sqrt(2.0) + 0.6)


# --- cafe ----------------------------------------------------------------------------------


def cafe(rng: np.random.Generator, params: CafeParams | None = None) -> World:
    """A small room: glass storefront at y = 0, a counter near the back, rows of tables."""
    p = params or CafeParams()
    size = (_uniform(rng, p.size_x), _uniform(rng, p.size_y))
    w = size[0]
    parts = _Parts()
    walls = _perimeter(parts, rng, p.surfaces, size, (1, 0), glass_side=0)
    counter_front = _counter(parts, rng, p, size)
    parts.walkable.append((0.0, 0.0, w, counter_front))
    _table_rows(parts, rng, p, (0.6, 0.6, w - 0.6, counter_front - 1.0))
    for _ in range(_count(rng, p.stools)):
        x = float(rng.uniform(0.5, w - 0.5))
        if parts.is_free(x, counter_front - 0.35, 0.2):
            parts.circle(
                x, counter_front - 0.35, _uniform(rng, (0.02, 0.03)), ObstacleKind.CHAIR_LEG, 0.75
            )
            parts.reserve(x, counter_front - 0.35, 0.2)
    _bins_by_walls(parts, rng, size, _count(rng, p.bins))
    _coat_rack(parts, rng, float(rng.uniform(0.4, 1.0)), 0.4)
    _posters(parts, rng, walls, _count(rng, p.posters))
    return parts.build()


def _counter(
    parts: _Parts, rng: np.random.Generator, p: CafeParams, size: tuple[float, float]
) -> float:
    """A solid counter with the staff's space behind it; returns the y of its front."""
    w, h = size
    length = min(_uniform(rng, p.counter_length), w - 2.0)
    x0 = float(rng.uniform(1.0, w - 1.0 - length))
    y1 = h - _uniform(rng, (1.0, 1.5))
    y0 = y1 - _uniform(rng, (0.6, 0.8))
    parts.box(x0, y0, x0 + length, y1, _wall_dropout(rng, p.surfaces))
    parts.tables.append((x0, y0, x0 + length, y1, 0.0, _uniform(rng, (1.0, 1.1))))
    return y0


def _table_rows(
    parts: _Parts,
    rng: np.random.Generator,
    p: CafeParams,
    bounds: tuple[float, float, float, float],
) -> None:
    """Small square tables on a jittered grid, chairs on their +-x sides."""
    x0, y0, x1, y1 = bounds
    sx, sy = _uniform(rng, p.spacing_x), _uniform(rng, p.spacing_y)
    nx, ny = int((x1 - x0) // sx), int((y1 - y0) // sy)
    for i in range(nx):
        for j in range(ny):
            if rng.random() >= p.table_prob:
                continue
            x = x0 + sx * (i + 0.5) + float(rng.uniform(-0.15, 0.15))
            y = y0 + sy * (j + 0.5) + float(rng.uniform(-0.15, 0.15))
            side = _uniform(rng, (0.6, 0.8))
            _table(parts, rng, x, y, (side, side), pedestal=bool(rng.random() < 0.4))
            seat = 0.5 * side + 0.3
            for ux, uy in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
                if rng.random() < (0.85 if uy == 0.0 else p.side_chair_prob):
                    _chair_at_table(parts, rng, (x + seat * ux, y + seat * uy), (ux, uy))


# --- outdoor plaza -------------------------------------------------------------------------


def outdoor_plaza(rng: np.random.Generator, params: PlazaParams | None = None) -> World:
    """An open square; building facades stand at some of its sides, some beyond range."""
    p = params or PlazaParams()
    size = (_uniform(rng, p.size), _uniform(rng, p.size))
    w, h = size
    parts = _Parts()
    parts.walkable.append((0.0, 0.0, w, h))
    for side in range(4):
        if rng.random() < p.facade_prob:
            _facade(parts, rng, p, size, side)
    inner = (1.0, 1.0, w - 1.0, h - 1.0)
    for _ in range(_count(rng, p.lamp_posts)):
        spot = _place_free(parts, rng, inner, 0.5)
        if spot is not None:
            parts.circle(*spot, _uniform(rng, (0.06, 0.12)), ObstacleKind.POLE, 5.0)
            parts.reserve(*spot, 0.5)
    for _ in range(_count(rng, p.bollard_rows)):
        _bollard_row(parts, rng, inner)
    for _ in range(_count(rng, p.planters)):
        spot = _place_free(parts, rng, inner, 1.5)
        if spot is not None:
            for _ in range(_count(rng, (2, 5))):
                _bush(
                    parts,
                    rng,
                    spot[0] + float(rng.uniform(-1, 1)),
                    spot[1] + float(rng.uniform(-1, 1)),
                )
    for _ in range(_count(rng, p.trees)):
        spot = _place_free(parts, rng, inner, 0.8)
        if spot is not None:
            radius = _uniform(rng, (0.1, 0.25))
            parts.circle(*spot, radius, ObstacleKind.POLE, 6.0, dropout=rng.uniform(0, 0.05))
            parts.reserve(*spot, radius + 0.6)
    for _ in range(_count(rng, p.bins)):
        spot = _place_free(parts, rng, inner, 0.6)
        if spot is not None:
            _bin(parts, rng, *spot, _uniform(rng, (0.2, 0.3)))
    for _ in range(_count(rng, p.benches)):
        spot = _place_free(parts, rng, inner, 1.3)
        if spot is not None:
            _bench(parts, rng, *spot, along_x=bool(rng.random() < 0.5))
    for _ in range(_count(rng, p.statues)):
        spot = _place_free(parts, rng, inner, 1.2)
        if spot is not None:
            # A figure on a plinth: the plinth is what the LiDAR sees.
            radius = _uniform(rng, (0.4, 0.7))
            parts.circle(*spot, radius, ObstacleKind.PILLAR, 1.2)
            parts.person_like.append((*spot, _uniform(rng, (2.0, 2.6))))
            parts.reserve(*spot, radius + 0.6)
    return parts.build(outdoor=True)


def _facade(
    parts: _Parts, rng: np.random.Generator, p: PlazaParams, size: tuple[float, float], side: int
) -> None:
    """Buildings along one side of the square, set back by an offset, with streets between."""
    w, h = size
    offset = _uniform(rng, p.facade_offset)
    # (start, direction, outward normal) of each side, counter-clockwise.
    frames = [
        ((-offset, -offset), (1.0, 0.0), (0.0, -1.0)),
        ((w + offset, -offset), (0.0, 1.0), (1.0, 0.0)),
        ((w + offset, h + offset), (-1.0, 0.0), (0.0, 1.0)),
        ((-offset, h + offset), (0.0, -1.0), (-1.0, 0.0)),
    ]
    (sx, sy), (ux, uy), (nx, ny) = frames[side]
    side_len = (w if side % 2 == 0 else h) + 2.0 * offset
    t = 0.0
    while t < side_len:
        length = min(_uniform(rng, (8.0, 20.0)), side_len - t)
        if rng.random() < p.shopfront_prob:
            dropout = _uniform(rng, p.surfaces.glass_dropout)
        else:
            dropout = _wall_dropout(rng, p.surfaces)
        a = (sx + t * ux, sy + t * uy)
        b = (sx + (t + length) * ux, sy + (t + length) * uy)
        parts.wall(*a, *b, dropout)
        t += length
        if t < side_len and rng.random() < 0.3:
            # A street: the building's side wall runs away from the square.
            depth = _uniform(rng, (4.0, 8.0))
            parts.wall(*b, b[0] + depth * nx, b[1] + depth * ny, _wall_dropout(rng, p.surfaces))
            gap = _uniform(rng, (6.0, 12.0))
            t += gap
            c = (sx + t * ux, sy + t * uy)
            if t < side_len:
                parts.wall(*c, c[0] + depth * nx, c[1] + depth * ny, _wall_dropout(rng, p.surfaces))


def _bollard_row(
    parts: _Parts, rng: np.random.Generator, bounds: tuple[float, float, float, float]
) -> None:
    """A straight row of short posts: a string of leg-sized blobs in a scan."""
    n = _count(rng, (4, 8))
    spacing = _uniform(rng, (1.2, 1.8))
    yaw = float(rng.choice([0.0, np.pi / 2]))
    ux, uy = np.cos(yaw), np.sin(yaw)
    half = 0.5 * (n - 1) * spacing
    x0, y0, x1, y1 = bounds
    spot = _place_free(parts, rng, (x0 + half, y0 + half, x1 - half, y1 - half), 0.5)
    if spot is None:
        return
    posts = [
        (spot[0] + (k * spacing - half) * ux, spot[1] + (k * spacing - half) * uy) for k in range(n)
    ]
    if not all(parts.is_free(x, y, 0.4) for x, y in posts):
        return
    radius = _uniform(rng, (0.05, 0.1))
    for x, y in posts:
        parts.circle(float(x), float(y), radius, ObstacleKind.POLE, 0.9)
        parts.reserve(float(x), float(y), 0.4)


# ---------------------------------------------------------------------------
# Queries used by route planning
# ---------------------------------------------------------------------------

_FREE_POINT_BATCH = 64
_FREE_POINT_ROUNDS = 50


def free_point(world: World, rng: np.random.Generator, clearance: float) -> np.ndarray:
    """A uniform random point (2,) of the walkable area at least ``clearance`` from obstacles.

    Obstacles are walls, round obstacles and table footprints (nobody stands under a table).
    """
    rects = world.walkable  # (R, 4)
    area = np.clip(rects[:, 2] - rects[:, 0], 0, None) * np.clip(rects[:, 3] - rects[:, 1], 0, None)
    if area.sum() <= 0:
        raise ValueError("the walkable area is empty")
    for _ in range(_FREE_POINT_ROUNDS):
        k = rng.choice(len(rects), size=_FREE_POINT_BATCH, p=area / area.sum())
        u = rng.random((_FREE_POINT_BATCH, 2))
        points = rects[k, :2] + u * (rects[k, 2:] - rects[k, :2])  # (N, 2)
        ok = obstacle_distance(world, points) >= clearance
        if ok.any():
            return points[int(np.argmax(ok))]
    raise RuntimeError(f"no walkable point with {clearance} m clearance found")


def obstacle_distance(world: World, points: np.ndarray) -> np.ndarray:
    """Distance (N,) from points (N, 2) to the nearest wall, round obstacle or table footprint."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    dist = np.full(len(pts), np.inf)
    if len(world.walls):
        dist = np.minimum(dist, _point_segment_distance(pts, world.walls).min(axis=1))
    if len(world.circles):
        c = world.circles
        to_centre = np.hypot(pts[:, None, 0] - c[:, 0], pts[:, None, 1] - c[:, 1])  # (N, C)
        dist = np.minimum(dist, (to_centre - c[:, 2]).min(axis=1))
    if len(world.tables):
        dist = np.minimum(dist, _point_box_distance(pts, world.tables[:, :4]).min(axis=1))
    return np.maximum(dist, 0.0)


def segment_is_clear(world: World, a: np.ndarray, b: np.ndarray, clearance: float) -> bool:
    """Whether the straight path a -> b keeps ``clearance`` from every obstacle."""
    path = np.concatenate([np.asarray(a, dtype=float), np.asarray(b, dtype=float)])  # (4,)
    if len(world.walls) and _segment_distance(path, world.walls).min() < clearance:
        return False
    if len(world.circles):
        c = world.circles
        gap = _point_segment_distance(c[:, :2], path[None])[:, 0] - c[:, 2]
        if gap.min() < clearance:
            return False
    if len(world.tables):
        edges = _box_edges(world.tables[:, :4])  # (4K, 4)
        inside = _point_box_distance(path[None, :2], world.tables[:, :4]).min() == 0.0
        if inside or _segment_distance(path, edges).min() < clearance:
            return False
    return True


def _point_segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Points (N, 2) x segments (S, 4) -> distances (N, S)."""
    a = segments[:, :2]  # (S, 2)
    ab = segments[:, 2:] - a  # (S, 2)
    ap = points[:, None, :] - a[None]  # (N, S, 2)
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-18)  # (S,)
    t = np.clip((ap * ab).sum(axis=2) / length2, 0.0, 1.0)  # (N, S)
    offset = ap - t[..., None] * ab
    return np.hypot(offset[..., 0], offset[..., 1])


def _cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """z of (p - o) x (q - o), broadcasting over leading axes of (..., 2) arrays."""
    return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (
        q[..., 0] - o[..., 0]
    )


def _segment_distance(path: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (S,) between one segment (4,) and segments (S, 4); 0 where they cross."""
    a, b = path[:2], path[2:]
    c, d = segments[:, :2], segments[:, 2:]
    crosses = (_cross(c, d, a) * _cross(c, d, b) < 0) & (_cross(a, b, c) * _cross(a, b, d) < 0)
    ends = np.stack([a, b])  # (2, 2)
    from_ends = _point_segment_distance(ends, segments).min(axis=0)  # (S,)
    to_path = _point_segment_distance(np.concatenate([c, d]), path[None])[:, 0]  # (2S,)
    nearest = np.minimum(from_ends, np.minimum(to_path[: len(c)], to_path[len(c) :]))
    return np.where(crosses, 0.0, nearest)


def _point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points (N, 2) x axis-aligned boxes (K, 4) -> distances (N, K), 0 inside."""
    px, py = points[:, None, 0], points[:, None, 1]
    dx = np.maximum(np.maximum(boxes[:, 0] - px, px - boxes[:, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[:, 1] - py, py - boxes[:, 3]), 0.0)
    return np.hypot(dx, dy)


def _box_edges(boxes: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes (K, 4) -> their edges as segments (4K, 4)."""
    x0, y0, x1, y1 = boxes.T
    return np.concatenate(
        [
            np.stack([x0, y0, x1, y0], 1),
            np.stack([x1, y0, x1, y1], 1),
            np.stack([x1, y1, x0, y1], 1),
            np.stack([x0, y1, x0, y0], 1),
        ]
    )
