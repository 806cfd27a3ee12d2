"""Simulated worlds and the LiDAR model: exact ray casting, merged scans, noise, generators."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import pytest
from pydantic import ValidationError

from common.data.geometry import Pose2D
from common.data.sensors import LidarSpec
from common.sim.lidar import HitKind, ScannerMount, ScannerNoise, cast_rays, simulate_scan
from common.sim.world import (
    ObstacleKind,
    World,
    cafe,
    free_point,
    hospital_corridor,
    indoor_hall,
    obstacle_distance,
    outdoor_plaza,
    segment_is_clear,
)

GENERATORS: list[Callable[[np.random.Generator], World]] = [
    hospital_corridor,
    indoor_hall,
    cafe,
    outdoor_plaza,
]
NO_CIRCLES = np.zeros((0, 3))
ORIGIN = np.zeros(2)
QUIET = ScannerNoise(range_std=0.0, dropout=0.0, mixed_pixel_prob=0.0, no_return="nan")


def make_world(
    walls: Sequence[Sequence[float]],
    circles: Sequence[Sequence[float]] = (),
    *,
    circle_noise: float = 0.0,
) -> World:
    """Plain walls and bushes around the origin."""
    n_c = len(circles)
    return World(
        walls=np.asarray(walls, dtype=float).reshape(-1, 4),
        wall_dropout=np.zeros(len(walls)),
        circles=np.asarray(circles, dtype=float).reshape(-1, 3),
        circle_kind=np.full(n_c, ObstacleKind.BUSH),
        circle_height=np.ones(n_c),
        circle_noise=np.full(n_c, circle_noise),
        circle_dropout=np.zeros(n_c),
        tables=np.zeros((0, 6)),
        walkable=np.array([[-10.0, -10.0, 10.0, 10.0]]),
        person_like=np.zeros((0, 3)),
    )


def round_room(radius: float, sides: int = 90) -> World:
    a = np.linspace(-np.pi, np.pi, sides + 1)
    pts = radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    return make_world([(*pts[i], *pts[i + 1]) for i in range(sides)])


def spec_360(beams: int = 720, angle_min: float = -np.pi, range_max: float = 29.0) -> LidarSpec:
    return LidarSpec(
        beams=beams,
        angle_min=angle_min,
        angle_increment=2.0 * np.pi / beams,
        range_min=0.05,
        range_max=range_max,
        mounting_height=0.4,
        rate_hz=15.0,
    )


def own_mount(spec: LidarSpec, range_max: float | None = None) -> tuple[ScannerMount, ...]:
    return (
        ScannerMount(
            name="main",
            angle_min=spec.angle_min,
            angle_max=spec.angle_max,
            angle_increment=spec.angle_increment,
            range_max=range_max or spec.range_max,
        ),
    )


def scan(
    world: World,
    spec: LidarSpec,
    noise: ScannerNoise = QUIET,
    *,
    mounts: tuple[ScannerMount, ...] | None = None,
    pose: Pose2D | None = None,
    dynamic: np.ndarray = NO_CIRCLES,
    dynamic_dropout: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    drop = np.zeros(len(dynamic)) if dynamic_dropout is None else dynamic_dropout
    return simulate_scan(
        world,
        spec,
        mounts or own_mount(spec),
        noise,
        pose or Pose2D(0.0, 0.0, 0.0),
        dynamic,
        drop,
        np.random.default_rng(seed),
    )


# --- ray casting -------------------------------------------------------------------------


def test_wall_range_is_exact_on_and_off_axis() -> None:
    angles = np.array([0.0, 0.3, -0.6, 1.2])
    ranges, kind, index = cast_rays(
        ORIGIN, angles, np.array([[5.0, -20.0, 5.0, 20.0]]), NO_CIRCLES, 30.0
    )
    np.testing.assert_allclose(ranges, 5.0 / np.cos(angles), rtol=1e-12)
    assert np.all(kind == HitKind.WALL) and np.all(index == 0)


def test_circle_range_is_its_near_surface() -> None:
    ranges, kind, index = cast_rays(
        ORIGIN, np.array([0.0]), np.zeros((0, 4)), np.array([[3.0, 0.0, 0.1]]), 30.0
    )
    np.testing.assert_allclose(ranges, [2.9], rtol=1e-12)
    assert kind[0] == HitKind.CIRCLE and index[0] == 0


def test_nearest_of_several_wins() -> None:
    walls = np.array([[5.0, -1.0, 5.0, 1.0], [4.0, -1.0, 4.0, 1.0]])
    circles = np.array([[7.0, 0.0, 0.2], [3.0, 0.0, 0.1]])
    ranges, kind, index = cast_rays(ORIGIN, np.array([0.0]), walls, NO_CIRCLES, 30.0)
    assert ranges[0] == pytest.approx(4.0) and index[0] == 1
    ranges, kind, index = cast_rays(ORIGIN, np.array([0.0]), walls, circles, 30.0)
    assert ranges[0] == pytest.approx(2.9) and kind[0] == HitKind.CIRCLE and index[0] == 1


def test_no_hit_and_out_of_range_give_no_return() -> None:
    walls = np.array([[5.0, -1.0, 5.0, 1.0]])
    ranges, kind, index = cast_rays(ORIGIN, np.array([np.pi, 0.0]), walls, NO_CIRCLES, 4.5)
    assert np.all(np.isinf(ranges)) and np.all(kind == HitKind.NONE) and np.all(index == -1)


def test_dynamic_circles_have_their_own_kind_and_index() -> None:
    static = np.array([[6.0, 0.0, 0.3]])
    legs = np.array([[0.0, 4.0, 0.06], [2.0, 0.0, 0.06]])
    ranges, kind, index = cast_rays(
        ORIGIN, np.array([0.0, np.pi / 2]), np.zeros((0, 4)), static, 30.0, legs
    )
    np.testing.assert_allclose(ranges, [1.94, 3.94])
    assert list(kind) == [HitKind.DYNAMIC, HitKind.DYNAMIC] and list(index) == [1, 0]


def test_a_circle_around_the_origin_is_ignored() -> None:
    circles = np.array([[0.05, 0.0, 0.2], [2.0, 0.0, 0.5]])
    ranges, _, index = cast_rays(ORIGIN, np.array([0.0]), np.zeros((0, 4)), circles, 30.0)
    assert ranges[0] == pytest.approx(1.5) and index[0] == 1


def test_culled_single_origin_matches_brute_force_per_beam_origins() -> None:
    rng = np.random.default_rng(4)
    world = indoor_hall(rng)
    origin = free_point(world, rng, 0.5)
    angles = rng.uniform(-3 * np.pi, 3 * np.pi, 500)  # unsorted and unwrapped on purpose
    legs = np.concatenate([rng.uniform(0, 10, (30, 2)), np.full((30, 1), 0.06)], axis=1)
    culled = cast_rays(origin, angles, world.walls, world.circles, 20.0, legs)
    brute = cast_rays(np.tile(origin, (500, 1)), angles, world.walls, world.circles, 20.0, legs)
    np.testing.assert_allclose(culled[0], brute[0], rtol=1e-12)
    np.testing.assert_array_equal(culled[1], brute[1])
    assert np.any(culled[1] == HitKind.CIRCLE) and np.any(culled[1] == HitKind.WALL)


# --- scanner model -----------------------------------------------------------------------


def test_two_mounts_merge_into_a_full_360_degree_scan() -> None:
    spec = spec_360(beams=720)
    fov = np.radians(100.0)
    mounts = tuple(
        ScannerMount(
            name=name,
            x=x,
            yaw=yaw,
            angle_min=-fov,
            angle_max=fov,
            angle_increment=np.radians(0.25),
            range_max=29.0,
        )
        for name, x, yaw in (("front", 0.3, 0.0), ("rear", -0.3, np.pi))
    )
    world = round_room(5.0)
    noise = ScannerNoise(range_std=0.005, dropout=0.0, mixed_pixel_prob=0.0)
    ranges = scan(world, spec, noise, mounts=mounts)
    truth, _, _ = cast_rays(ORIGIN, spec.angles(), world.walls, NO_CIRCLES, 30.0)
    assert np.all(np.isfinite(ranges))
    np.testing.assert_allclose(ranges, truth, atol=0.03)


def test_merged_scan_has_parallax_shadows() -> None:
    """A post just ahead of the front scanner hides more of the wall than the centre would."""
    spec = spec_360(beams=720)
    front = ScannerMount(
        name="front", x=0.3, angle_min=-2.0, angle_max=2.0, angle_increment=0.004, range_max=29.0
    )
    rear = front.model_copy(update={"name": "rear", "x": -0.3, "yaw": np.pi})
    world = make_world(round_room(5.0).walls.tolist(), [(0.6, 0.0, 0.1)])
    ranges = scan(world, spec, mounts=(front, rear))
    truth, kind, _ = cast_rays(ORIGIN, spec.angles(), world.walls, world.circles, 30.0)
    # From the centre the post spans +-9.6 degrees; the front scanner's shadow reaches 18.
    band = (np.abs(spec.angles()) > np.radians(11.0)) & (np.abs(spec.angles()) < np.radians(17.0))
    assert np.all(kind[band] == HitKind.WALL)
    assert np.all(np.isnan(ranges[band]))
    np.testing.assert_allclose(
        ranges[np.abs(spec.angles()) < np.radians(5.0)],
        truth[np.abs(spec.angles()) < np.radians(5.0)],
        atol=0.05,
    )


def test_single_mount_at_the_origin_casts_the_spec_beams() -> None:
    spec = spec_360(beams=360)
    world = round_room(4.0)
    truth, _, _ = cast_rays(ORIGIN, spec.angles(), world.walls, NO_CIRCLES, 30.0)
    np.testing.assert_allclose(scan(world, spec), truth, rtol=1e-6)


@pytest.mark.parametrize(
    ("encoding", "check"), [("nan", np.isnan), ("inf", np.isposinf), ("zero", lambda r: r == 0.0)]
)
def test_no_return_encoding(encoding: str, check: Callable[[np.ndarray], np.ndarray]) -> None:
    spec = spec_360(beams=360)
    world = make_world([(3.0, -10.0, 3.0, 10.0)])
    ranges = scan(world, spec, QUIET.model_copy(update={"no_return": encoding}))
    angles = spec.angles()
    facing = np.cos(angles) > 0.35  # those beams hit the wall within range
    assert np.all(np.isfinite(ranges[facing]) & (ranges[facing] > 0))
    assert np.all(check(ranges[np.cos(angles) < 0]))
    assert ranges.dtype == np.float32


def test_base_and_surface_dropout() -> None:
    spec = spec_360(beams=360)
    room = round_room(4.0)
    all_dropped = scan(room, spec, QUIET.model_copy(update={"dropout": 1.0}))
    assert np.all(np.isnan(all_dropped))
    # A dark wall in front, a plain wall behind.
    plain = make_world([(3.0, -10.0, 3.0, 10.0), (-3.0, -10.0, -3.0, 10.0)])
    world = replace(plain, wall_dropout=np.array([1.0, 0.0]))
    ranges = scan(world, spec)
    front, back = np.cos(spec.angles()) > 0.5, np.cos(spec.angles()) < -0.5
    assert np.all(np.isnan(ranges[front])) and np.all(np.isfinite(ranges[back]))
    half = scan(replace(plain, wall_dropout=np.array([0.5, 0.0])), spec)
    assert 0.35 < np.isnan(half[front]).mean() < 0.65


def test_dynamic_dropout_applies_to_the_legs_it_belongs_to() -> None:
    spec = spec_360(beams=720)
    world = round_room(5.0)
    legs = np.array([[2.0, 0.0, 0.06], [-2.0, 0.0, 0.06]])
    ranges = scan(world, spec, dynamic=legs, dynamic_dropout=np.array([1.0, 0.0]))
    truth, kind, index = cast_rays(ORIGIN, spec.angles(), world.walls, NO_CIRCLES, 30.0, legs)
    on_leg = kind == HitKind.DYNAMIC
    assert np.all(np.isnan(ranges[on_leg & (index == 0)]))
    np.testing.assert_allclose(ranges[on_leg & (index == 1)], truth[on_leg & (index == 1)])
    assert np.all(ranges[on_leg & (index == 1)] < 2.0)


def test_out_of_range_beams_are_no_returns() -> None:
    spec = spec_360(beams=360, range_max=4.0)
    ranges = scan(round_room(5.0), spec)
    assert np.all(np.isnan(ranges))
    near = make_world([(0.03, -1.0, 0.03, 1.0)])
    assert np.isnan(scan(near, spec_360(beams=360))[180])  # 3 cm, below range_min


def test_constant_noise_statistics() -> None:
    spec = LidarSpec(
        beams=3000,
        angle_min=-0.5,
        angle_increment=1e-3 / 3.0,
        range_min=0.05,
        range_max=29.0,
        mounting_height=0.4,
        rate_hz=15.0,
    )
    world = make_world([(5.0, -20.0, 5.0, 20.0)])
    truth = 5.0 / np.cos(spec.angles())
    err = scan(world, spec, QUIET.model_copy(update={"range_std": 0.02})) - truth
    assert abs(err.mean()) < 0.002
    assert err.std() == pytest.approx(0.02, rel=0.1)


def test_relative_noise_grows_beyond_the_near_limit() -> None:
    spec = LidarSpec(
        beams=3000,
        angle_min=-0.5,
        angle_increment=1e-3 / 3.0,
        range_min=0.05,
        range_max=29.0,
        mounting_height=0.4,
        rate_hz=15.0,
    )
    noise = QUIET.model_copy(
        update={
            "range_std": 0.005,
            "rel_std_near": 0.01,
            "rel_std_far": 0.025,
            "rel_near_limit": 3.0,
        }
    )
    for distance, rel in ((2.0, 0.01), (8.0, 0.025)):
        world = make_world([(distance, -20.0, distance, 20.0)])
        truth = distance / np.cos(spec.angles())
        z = (scan(world, spec, noise) - truth) / np.sqrt(0.005**2 + (rel * truth) ** 2)
        assert z.std() == pytest.approx(1.0, rel=0.1)


def test_foliage_scatters_echoes_into_the_bush() -> None:
    spec = spec_360(beams=3600)
    world = make_world([], [(4.0, 0.0, 0.6)], circle_noise=0.1)
    truth, kind, _ = cast_rays(ORIGIN, spec.angles(), world.walls, world.circles, 30.0)
    ranges = scan(world, spec)
    on_bush = kind == HitKind.CIRCLE
    extra = ranges[on_bush] - truth[on_bush]
    assert np.all(extra >= -1e-6)
    assert extra.mean() == pytest.approx(0.1 * np.sqrt(2 / np.pi), rel=0.25)


def test_mixed_pixels_fall_between_foreground_and_background() -> None:
    spec = spec_360(beams=1440)
    posts = [(2.0, y, 0.1) for y in np.linspace(-3, 3, 7)]
    world = make_world(round_room(6.0).walls.tolist(), posts)
    truth, _, _ = cast_rays(ORIGIN, spec.angles(), world.walls, world.circles, 30.0)
    np.testing.assert_allclose(scan(world, spec), truth, rtol=1e-6)
    mixed = scan(world, spec, QUIET.model_copy(update={"mixed_pixel_prob": 1.0}))
    changed = np.flatnonzero(np.abs(mixed - truth) > 0.01)
    assert 7 <= len(changed) <= 28  # about one per depth edge, two edges per post
    near = np.minimum(truth[changed - 1], truth[(changed + 1) % len(truth)])
    far = np.maximum(truth[changed - 1], truth[(changed + 1) % len(truth)])
    lo, hi = np.minimum(near, truth[changed]), np.maximum(far, truth[changed])
    assert np.all((mixed[changed] > lo) & (mixed[changed] < hi))


def test_scan_starting_at_zero_places_bearings_from_zero() -> None:
    spec = spec_360(beams=360, angle_min=0.0)
    world = make_world([(-1.0, 2.0, 1.0, 2.0)])  # only on the +y side
    ranges = scan(world, spec)
    hit = np.flatnonzero(np.isfinite(ranges))
    assert hit.min() >= 63 and hit.max() <= 117 and 90 in hit
    assert ranges[90] == pytest.approx(2.0, abs=1e-6)
    # Facing +y, the wall is straight ahead: the first and the last beams see it.
    turned = scan(world, spec, pose=Pose2D(0.0, 0.0, np.pi / 2))
    assert turned[0] == pytest.approx(2.0, abs=1e-6)
    assert turned[350] == pytest.approx(2.0 / np.cos(np.radians(10.0)), abs=1e-6)
    assert np.isnan(turned[90]) and np.isnan(turned[180])


def test_simulated_scans_are_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(1)
    world = cafe(rng)
    spec = spec_360(beams=720)
    p = free_point(world, rng, 0.5)
    pose = Pose2D(float(p[0]), float(p[1]), 0.4)
    a = scan(world, spec, ScannerNoise(), pose=pose, seed=5)
    b = scan(world, spec, ScannerNoise(), pose=pose, seed=5)
    c = scan(world, spec, ScannerNoise(), pose=pose, seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_mount_rejects_inverted_field_of_view() -> None:
    with pytest.raises(ValidationError):
        ScannerMount(name="x", angle_min=1.0, angle_max=-1.0, angle_increment=0.01, range_max=10.0)
    mount = ScannerMount(
        name="x", angle_min=-1.0, angle_max=1.0, angle_increment=0.5, range_max=10.0
    )
    np.testing.assert_allclose(mount.angles(), [-1.0, -0.5, 0.0, 0.5, 1.0])


# --- worlds ------------------------------------------------------------------------------


@pytest.mark.parametrize("generate", GENERATORS)
def test_generators_are_deterministic_for_a_seed(
    generate: Callable[[np.random.Generator], World],
) -> None:
    a, b = generate(np.random.default_rng(7)), generate(np.random.default_rng(7))
    c = generate(np.random.default_rng(8))
    for name in ("walls", "wall_dropout", "circles", "tables", "walkable", "person_like"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.circles, c.circles) or not np.array_equal(a.walls, c.walls)


@pytest.mark.parametrize("generate", GENERATORS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_worlds_have_free_room_to_walk(
    generate: Callable[[np.random.Generator], World], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    world = generate(rng)
    assert len(world.walkable) > 0 and len(world.walls) > 0 and len(world.circles) > 0
    points = np.stack([free_point(world, rng, 0.4) for _ in range(30)])
    assert np.all(obstacle_distance(world, points) >= 0.4)
    inside = [
        np.any(
            (p[0] >= world.walkable[:, 0])
            & (p[0] <= world.walkable[:, 2])
            & (p[1] >= world.walkable[:, 1])
            & (p[1] <= world.walkable[:, 3])
        )
        for p in points
    ]
    assert all(inside)
    # Much of the walkable area is open: pedestrians and the robot must fit.
    rect = world.walkable[0]
    samples = rng.uniform(rect[:2], rect[2:], size=(2000, 2))
    assert np.mean(obstacle_distance(world, samples) >= 0.3) > 0.5


def test_worlds_hold_the_hard_cases() -> None:
    worlds = [g(np.random.default_rng(s)) for g in GENERATORS for s in range(4)]
    kinds = set(np.concatenate([w.circle_kind for w in worlds]).tolist())
    assert {
        ObstacleKind.TABLE_LEG,
        ObstacleKind.CHAIR_LEG,
        ObstacleKind.POLE,
        ObstacleKind.BUSH,
    } <= kinds
    assert any(np.any(w.wall_dropout > 0.5) for w in worlds)  # glass
    indoor = [w for w in worlds if not w.outdoor]
    assert all(len(w.person_like) > 0 for w in indoor)
    bushes = np.concatenate([w.circle_noise[w.circle_kind == ObstacleKind.BUSH] for w in worlds])
    assert np.all((bushes >= 0.05) & (bushes <= 0.15))
    legs = np.concatenate([w.circles[w.circle_kind == ObstacleKind.TABLE_LEG, 2] for w in worlds])
    assert np.all(legs <= 0.05)


def test_hall_tables_and_plaza_flags() -> None:
    hall = indoor_hall(np.random.default_rng(3))
    assert len(hall.tables) > 0
    np.testing.assert_allclose(hall.tables[:, 5], 0.75, atol=0.05)
    plaza = outdoor_plaza(np.random.default_rng(3))
    assert plaza.outdoor and not hall.outdoor
    size = plaza.walkable[0, 2:] - plaza.walkable[0, :2]
    assert np.all((size >= 30.0) & (size <= 50.0))


def test_segment_is_clear() -> None:
    world = make_world([(0.0, -1.0, 0.0, 1.0)], [(3.0, 3.0, 0.2)])
    world = replace(world, tables=np.array([[-4.0, 3.0, -3.0, 4.0, 0.7, 0.75]]))
    assert not segment_is_clear(world, np.array([-1.0, 0.0]), np.array([1.0, 0.0]), 0.1)
    assert segment_is_clear(world, np.array([1.0, -2.0]), np.array([1.0, 2.0]), 0.5)
    assert not segment_is_clear(world, np.array([1.0, -2.0]), np.array([1.0, 2.0]), 1.1)
    assert not segment_is_clear(world, np.array([2.0, 3.0]), np.array([4.0, 3.5]), 0.1)  # post
    assert not segment_is_clear(world, np.array([-5.0, 3.5]), np.array([-2.0, 3.5]), 0.1)  # table
    assert not segment_is_clear(
        world, np.array([-3.8, 3.5]), np.array([-3.2, 3.5]), 0.0
    )  # under it
    assert segment_is_clear(world, np.array([2.0, 2.0]), np.array([4.0, 2.0]), 0.3)
