"""Pedestrian simulation: gait, walls, avoidance, groups, clothing, determinism, speed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from pydantic import ValidationError

from common.sim.people import Activity, Crowd, CrowdConfig
from common.sim.world import World

SCAN_HEIGHT = 0.37
DT = 1.0 / 15.0

# People in trousers who walk straight on: no standing, groups or stops.
WALKERS = CrowdConfig(
    standing_fraction=0.0,
    group_fraction=0.0,
    stop_and_turn_fraction=0.0,
    speed_std=0.0,
    wide_clothing_fraction=0.0,
)


def room(width: float, depth: float, circles: Sequence[tuple[float, float, float]] = ()) -> World:
    """A closed rectangular room, walkable wall to wall, with optional round obstacles."""
    walls = np.array(
        [[0, 0, width, 0], [width, 0, width, depth], [width, depth, 0, depth], [0, depth, 0, 0]],
        dtype=float,
    )
    c = np.array(circles, dtype=float).reshape(-1, 3)
    n = len(c)
    return World(
        walls=walls,
        wall_dropout=np.zeros(4),
        circles=c,
        circle_kind=np.zeros(n, dtype=np.int64),
        circle_height=np.ones(n),
        circle_noise=np.zeros(n),
        circle_dropout=np.zeros(n),
        tables=np.zeros((0, 6)),
        walkable=np.array([[0.0, 0.0, width, depth]]),
        person_like=np.zeros((0, 3)),
    )


def set_walking(crowd: Crowd, start: list[complex], goal: list[complex]) -> None:
    """Put walkers at start, under way toward goal at their preferred speed."""
    crowd.position = np.array(start, dtype=complex)
    crowd.waypoint = np.array(goal, dtype=complex)
    crowd.heading = np.angle(crowd.waypoint - crowd.position)
    crowd.velocity = crowd.roles.preferred_speed * np.exp(1j * crowd.heading)


def legs(crowd: Crowd, person: int, height: float = SCAN_HEIGHT) -> np.ndarray:
    """The two leg circles (2, 3) of one person."""
    circles, owners, _ = crowd.leg_circles(height)
    mine = circles[owners == crowd.ids[person]]
    assert mine.shape == (2, 3)
    return mine


def along_and_across(crowd: Crowd, person: int) -> tuple[float, float]:
    """Left-minus-right leg offset in the person's frame: (forward, lateral)."""
    left, right = legs(crowd, person)
    d = complex(*(left[:2] - right[:2])) * np.exp(-1j * crowd.heading[person])
    return d.real, d.imag


def test_config_validates_ranges_and_rejects_unknown_keys() -> None:
    with pytest.raises(ValidationError):
        CrowdConfig(speed=(1.8, 0.5))
    with pytest.raises(ValidationError):
        CrowdConfig(speed_typical=2.5)
    with pytest.raises(ValidationError):
        CrowdConfig.model_validate({"speeds": (0.5, 1.8)})
    config = CrowdConfig.model_validate({"height": [1.6, 1.8]})
    assert config.height == (1.6, 1.8)


def test_spawn_places_everyone_apart_and_clear() -> None:
    world = room(9.0, 8.0, circles=[(2.0, 2.0, 0.3)])
    rng = np.random.default_rng(3)
    crowd = Crowd.spawn(world, CrowdConfig(), 30, rng, keep_clear=[(4.5, 4.0, 1.0)])
    ids, xy = crowd.centres()
    assert len(crowd) == 30 and np.array_equal(ids, np.arange(30))
    pairwise = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + 10.0 * np.eye(30)
    assert pairwise.min() >= 0.6 - 1e-9  # group spacing and personal space alike
    assert (np.linalg.norm(xy - [4.5, 4.0], axis=1) >= 1.0 + 0.3 - 1e-9).all()
    assert (np.linalg.norm(xy - [2.0, 2.0], axis=1) >= 0.3 + 0.22 - 1e-9).all()
    assert (xy > 0.2).all() and (xy[:, 0] < 8.8).all() and (xy[:, 1] < 7.8).all()


def test_spawn_of_nobody_and_into_no_room() -> None:
    rng = np.random.default_rng(0)
    empty = Crowd.spawn(room(4.0, 4.0), CrowdConfig(), 0, rng)
    empty.step(DT, room(4.0, 4.0), rng, np.array([1.0, 1.0]))
    circles, owners, dropout = empty.leg_circles(SCAN_HEIGHT)
    assert circles.shape == (0, 3) and owners.shape == (0,) and dropout.shape == (0,)
    assert empty.centres()[1].shape == (0, 2)
    with pytest.raises(RuntimeError):
        Crowd.spawn(room(1.5, 1.5), CrowdConfig(), 10, rng)


def test_walking_legs_swing_in_anti_phase_within_stride_and_lateral_separation() -> None:
    world = room(40.0, 6.0)
    rng = np.random.default_rng(1)
    crowd = Crowd.spawn(world, WALKERS, 1, rng)
    set_walking(crowd, [2 + 3j], [39 + 3j])
    dt = 0.01
    along, across = [], []
    for _ in range(300):  # 3 s at 1.3 m/s
        crowd.step(dt, world, rng)
        a, c = along_and_across(crowd, 0)
        along.append(a)
        across.append(c)
        step_length = crowd.step_length()[0]
        down = 1.0 - SCAN_HEIGHT / crowd.looks.hip_height[0]
        bound = np.hypot(step_length * down, crowd.looks.leg_separation[0])
        left, right = legs(crowd, 0)
        assert np.linalg.norm(left[:2] - right[:2]) <= bound + 1e-9
    assert 0.6 <= step_length <= 0.8
    np.testing.assert_allclose(across, crowd.looks.leg_separation[0], atol=1e-9)
    # The legs pass each other once per step: 1.8-2.0 steps/s, over 3 s.
    swaps = np.count_nonzero(np.diff(np.sign(along)) != 0)
    assert 5 <= swaps <= 7
    assert max(along) > 0.9 * step_length * down and min(along) < -0.9 * step_length * down


def test_slower_walkers_take_shorter_and_fewer_steps() -> None:
    world = room(40.0, 6.0)

    def swaps_and_step(speed: float) -> tuple[int, float]:
        config = WALKERS.model_copy(update={"speed": (speed, speed), "speed_typical": speed})
        rng = np.random.default_rng(2)
        crowd = Crowd.spawn(world, config, 1, rng)
        set_walking(crowd, [2 + 3j], [39 + 3j])
        along = []
        for _ in range(400):
            crowd.step(0.01, world, rng)
            along.append(along_and_across(crowd, 0)[0])
        return int(np.count_nonzero(np.diff(np.sign(along)) != 0)), float(crowd.step_length()[0])

    slow_swaps, slow_step = swaps_and_step(0.6)
    fast_swaps, fast_step = swaps_and_step(1.3)
    assert slow_swaps < fast_swaps
    assert slow_step < fast_step


def test_standing_people_keep_their_feet_still() -> None:
    world = room(8.0, 8.0)
    rng = np.random.default_rng(4)
    config = CrowdConfig(standing_fraction=1.0, group_fraction=0.0, wide_clothing_fraction=0.0)
    crowd = Crowd.spawn(world, config, 5, rng)
    start_legs, _, _ = crowd.leg_circles(0.1)
    start_xy = crowd.centres()[1]
    for _ in range(150):
        crowd.step(DT, world, rng, np.array([4.0, 4.0]))
        now, _, _ = crowd.leg_circles(0.1)
        assert np.abs(now - start_legs).max() < 0.002
    assert np.abs(crowd.centres()[1] - start_xy).max() <= config.sway_amplitude + 1e-9
    separation = np.linalg.norm(start_legs[:5, :2] - start_legs[5:, :2], axis=1)
    assert (separation >= config.leg_separation[0] - 1e-9).all()


def test_nobody_enters_walls_or_obstacles_in_30_s() -> None:
    pillar = (3.0, 2.5, 0.3)
    world = room(6.0, 5.0, circles=[pillar])
    rng = np.random.default_rng(5)
    config = CrowdConfig()
    crowd = Crowd.spawn(world, config, 12, rng)
    clearance = config.wall_clearance - 1e-9
    for _ in range(450):
        crowd.step(DT, world, rng)
        xy = crowd.centres()[1]
        assert (xy >= clearance).all() and (xy <= [6.0 - clearance, 5.0 - clearance]).all()
        assert (np.linalg.norm(xy - pillar[:2], axis=1) >= pillar[2] + clearance).all()
        circles, _, _ = crowd.leg_circles(SCAN_HEIGHT)
        inner = circles[:, :2] - circles[:, 2:]
        outer = circles[:, :2] + circles[:, 2:]
        assert (inner >= -1e-9).all() and (outer <= [6.0 + 1e-9, 5.0 + 1e-9]).all()
    assert (crowd.activity != Activity.STANDING).any()


def test_people_walking_at_each_other_pass_with_room_to_spare() -> None:
    world = room(12.0, 4.0)
    for offset in (0.0, 0.1, 0.3):
        rng = np.random.default_rng(6)
        crowd = Crowd.spawn(world, WALKERS, 2, rng)
        set_walking(crowd, [1 + 2j, 11 + (2 + offset) * 1j], [11.5 + 2j, 0.5 + 2j])
        closest = np.inf
        for _ in range(120):
            crowd.step(DT, world, rng)
            closest = min(closest, abs(crowd.position[0] - crowd.position[1]))
        assert closest > 0.5
        assert crowd.position[0].real > crowd.position[1].real + 2.0  # they got past


def test_walkers_give_the_robot_a_wide_berth() -> None:
    world = room(12.0, 4.0)
    rng = np.random.default_rng(7)
    crowd = Crowd.spawn(world, WALKERS, 1, rng)
    set_walking(crowd, [1 + 2j], [11.5 + 2j])
    robot = np.array([6.0, 2.0])
    closest = np.inf
    for _ in range(150):
        crowd.step(DT, world, rng, robot)
        closest = min(closest, abs(crowd.position[0] - complex(*robot)))
    assert closest > crowd.config.robot_radius + crowd.config.contact_radius
    assert crowd.position[0].real > 8.0


def test_groups_walk_together_and_chat_in_place() -> None:
    world = room(14.0, 10.0)
    rng = np.random.default_rng(8)
    walking = CrowdConfig(group_fraction=1.0, group_size=(3, 3), standing_fraction=0.0)
    crowd = Crowd.spawn(world, walking, 3, rng)
    assert (crowd.roles.group == crowd.roles.group[0]).all()
    spread = []
    for _ in range(300):
        crowd.step(DT, world, rng)
        spread.append(np.abs(crowd.position - crowd.position.mean()).max())
    assert np.median(spread) < 1.5
    assert np.abs(crowd.velocity).mean() > 0.3

    chatting = walking.model_copy(update={"standing_fraction": 1.0})
    circle = Crowd.spawn(world, chatting, 3, rng)
    start = circle.centres()[1]
    centre = start.mean(0)
    facing = np.exp(1j * circle.heading)
    inward = complex(*centre) - circle.position
    assert (np.real(facing * np.conj(inward)) > 0.99 * np.abs(inward)).all()
    for _ in range(100):
        circle.step(DT, world, rng)
    assert np.abs(circle.centres()[1] - start).max() <= chatting.sway_amplitude + 1e-9


def test_stop_and_turn_walkers_pause_then_walk_on() -> None:
    world = room(10.0, 10.0)
    rng = np.random.default_rng(9)
    config = WALKERS.model_copy(update={"stop_and_turn_fraction": 1.0, "stop_rate_hz": 0.5})
    crowd = Crowd.spawn(world, config, 4, rng)
    paused_for = np.zeros(4)
    walked_again = np.zeros(4, dtype=bool)
    for _ in range(300):
        crowd.step(DT, world, rng)
        paused = crowd.activity == Activity.PAUSED
        walked_again |= (paused_for > 0.0) & ~paused
        paused_for = np.where(paused, paused_for + DT, 0.0)
        assert (paused_for <= config.pause_s[1] + DT).all()
        assert (np.abs(crowd.velocity[paused_for > 2.0]) < 0.05).all()
    assert walked_again.sum() >= 2


def test_same_seed_same_crowd() -> None:
    world = room(10.0, 8.0, circles=[(5.0, 4.0, 0.2)])

    def run(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        crowd = Crowd.spawn(world, CrowdConfig(), 15, rng)
        for _ in range(100):
            crowd.step(DT, world, rng, np.array([1.0, 1.0]))
        return crowd.leg_circles(SCAN_HEIGHT)[0]

    assert np.array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


def test_thirty_people_among_obstacles_stay_in_the_room_for_a_minute() -> None:
    # Its speed is bench.sim_speed's to measure, not a test's.
    circles = [(float(x), float(y), 0.02) for x in range(2, 14, 2) for y in range(2, 10, 3)]
    world = room(16.0, 11.0, circles=circles)
    rng = np.random.default_rng(10)
    crowd = Crowd.spawn(world, CrowdConfig(), 30, rng)
    robot = np.array([8.0, 5.5])
    for _ in range(450):
        crowd.step(DT, world, rng, robot)
        legs = crowd.leg_circles(SCAN_HEIGHT)
    assert all(np.isfinite(part).all() for part in legs)
    x, y = crowd.position.real, crowd.position.imag
    assert ((x > 0) & (x < 16.0) & (y > 0) & (y < 11.0)).all()


def test_legs_are_thin_at_the_ankle_thicker_at_the_calf_thickest_at_the_thigh() -> None:
    world = room(10.0, 10.0)
    rng = np.random.default_rng(12)
    config = CrowdConfig(wide_clothing_fraction=0.0)
    crowd = Crowd.spawn(world, config, 20, rng)
    ankle, calf, thigh = (crowd.leg_circles(h)[0][:, 2] for h in (0.1, SCAN_HEIGHT, 0.7))
    assert (ankle < calf).all() and (calf < thigh).all()
    tight = crowd.looks.looseness[np.tile(np.arange(20), 2)] < 0.005
    assert (np.abs(ankle[tight] - 0.035) < 0.01).all()
    assert ((calf[tight] > 0.045) & (calf[tight] < 0.07)).all()


def test_wide_clothing_is_one_blob_above_the_hem() -> None:
    world = room(10.0, 10.0)
    rng = np.random.default_rng(13)
    config = CrowdConfig(wide_clothing_fraction=1.0, hem_height=(0.1, 0.3))
    crowd = Crowd.spawn(world, config, 6, rng)
    circles, owners, _ = crowd.leg_circles(SCAN_HEIGHT)
    assert np.array_equal(np.sort(owners), crowd.ids)
    assert ((circles[:, 2] >= 0.15) & (circles[:, 2] <= 0.3)).all()
    below_hem, owners_below, _ = crowd.leg_circles(0.05)
    assert len(below_hem) == 12 and (below_hem[:, 2] < 0.075).all()
    assert np.array_equal(np.bincount(owners_below), np.full(6, 2))


def test_centre_is_between_the_hips_not_the_feet() -> None:
    world = room(40.0, 6.0)
    rng = np.random.default_rng(14)
    crowd = Crowd.spawn(world, WALKERS, 1, rng)
    set_walking(crowd, [2 + 3j], [39 + 3j])
    widest = 0.0
    for _ in range(30):
        crowd.step(DT, world, rng)
        left, right = legs(crowd, 0, height=0.05)
        widest = max(widest, float(np.linalg.norm(left[:2] - right[:2])))
        np.testing.assert_allclose((left[:2] + right[:2]) / 2, crowd.centres()[1][0], atol=1e-9)
    assert widest > 0.5  # the feet were a full step apart, the centre stayed between them
    bodies = crowd.bodies()
    np.testing.assert_array_equal(bodies.xy, crowd.centres()[1])
    assert 1.5 <= bodies.height[0] <= 1.95


def test_dark_clothing_drops_more_returns() -> None:
    world = room(10.0, 10.0)
    rng = np.random.default_rng(15)
    dark = CrowdConfig(dark_clothing_fraction=1.0, wide_clothing_fraction=0.0)
    _, owners, dropout = Crowd.spawn(world, dark, 5, rng).leg_circles(SCAN_HEIGHT)
    assert ((dropout >= 0.2) & (dropout <= 0.6)).all()
    for person in np.unique(owners):
        assert np.unique(dropout[owners == person]).size == 1
