"""Simulated image person detector: geometry of boxes, occlusion, recall, scores, errors."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import pytest
from pydantic import ValidationError

from common.data.frame import CameraBoxes
from common.data.geometry import Pose2D, Transform
from common.data.sensors import CylindricalCamera, PinholeCamera, mount_camera
from common.sim.camera import DetectorModel, detect_people, lidar_from_world
from common.sim.people import Bodies
from common.sim.world import World

LIDAR_HEIGHT = 0.45
ORIGIN = Pose2D(0.0, 0.0, 0.0)
PINHOLE = PinholeCamera(
    name="front",
    width=640,
    height=480,
    fx=320.0,
    fy=320.0,
    cx=320.0,
    cy=240.0,
    T_camera_lidar=mount_camera(0.0, 0.0, 0.6, optical=True),
)
PANORAMA = CylindricalCamera(
    name="pano",
    width=3760,
    height=480,
    f=485.78,
    cy=210.0,
    T_camera_lidar=mount_camera(0.0, 0.0, 0.5, yaw=np.pi / 120, optical=False),
)
# A detector without randomness in geometry or recall, for exact checks.
EXACT = DetectorModel(
    max_recall=1.0,
    jitter=0.0,
    score_noise=0.0,
    false_positives_per_frame=0.0,
    duplicate_probability=0.0,
    merge_probability=0.0,
    confuser_probability=0.0,
)

Rows = Sequence[Sequence[float]]
CameraT = TypeVar("CameraT", PinholeCamera, CylindricalCamera)


def exact(**changes: float) -> DetectorModel:
    return DetectorModel.model_validate(EXACT.model_dump() | changes)


def rebuilt(camera: CameraT, **changes: object) -> CameraT:
    """A validated copy (``model_copy`` would keep the cached projection of the original)."""
    return type(camera).model_validate(camera.model_dump() | changes)


def make_world(
    walls: Rows = (),
    circles: Rows = (),
    circle_height: Sequence[float] = (),
    tables: Rows = (),
    person_like: Rows = (),
) -> World:
    w = np.array(walls, dtype=float).reshape(-1, 4)
    c = np.array(circles, dtype=float).reshape(-1, 3)
    return World(
        walls=w,
        wall_dropout=np.zeros(len(w)),
        circles=c,
        circle_kind=np.zeros(len(c), dtype=int),
        circle_height=np.array(circle_height, dtype=float),
        circle_noise=np.zeros(len(c)),
        circle_dropout=np.zeros(len(c)),
        tables=np.array(tables, dtype=float).reshape(-1, 6),
        walkable=np.array([[-30.0, -30.0, 30.0, 30.0]]),
        person_like=np.array(person_like, dtype=float).reshape(-1, 3),
    )


def make_bodies(xy: Rows, height: float = 1.75, radius: float = 0.22) -> Bodies:
    centres = np.array(xy, dtype=float).reshape(-1, 2)
    n = len(centres)
    return Bodies(
        ids=np.arange(n, dtype=np.int64) + 100,
        xy=centres,
        height=np.full(n, height),
        radius=np.full(n, radius),
    )


def camera_pose(camera: PinholeCamera | CylindricalCamera, robot: Pose2D) -> Transform:
    return robot.transform(LIDAR_HEIGHT).compose(camera.transform.inverse())


def detect(
    camera: PinholeCamera | CylindricalCamera,
    world: World,
    bodies: Bodies,
    model: DetectorModel = EXACT,
    seed: int = 0,
    robot: Pose2D = ORIGIN,
) -> CameraBoxes:
    rng = np.random.default_rng(seed)
    return detect_people(camera, camera_pose(camera, robot), world, bodies, model, rng, 7)


def project_world(camera: PinholeCamera | CylindricalCamera, point: Sequence[float]) -> np.ndarray:
    T_lidar_world = lidar_from_world(camera, camera_pose(camera, ORIGIN))
    uv, seen = camera.project(T_lidar_world.apply(np.array([point], dtype=float)))
    assert seen[0]
    return uv[0]


def test_lidar_from_world_matches_the_robot_lidar_frame() -> None:
    robot = Pose2D(2.0, -1.0, 0.7)
    T_lidar_world = lidar_from_world(PINHOLE, camera_pose(PINHOLE, robot))
    expected = robot.transform(LIDAR_HEIGHT).inverse()
    np.testing.assert_allclose(T_lidar_world.matrix(), expected.matrix(), atol=1e-12)


def test_person_in_front_of_pinhole_stands_on_the_box_bottom() -> None:
    out = detect(PINHOLE, make_world(), make_bodies([[4.0, 0.0]]))
    assert out.truth is not None
    assert len(out.boxes) == 1 and out.truth.box_person_ids.tolist() == [100]
    x1, y1, x2, y2 = out.boxes[0]
    feet = project_world(PINHOLE, [4.0, 0.0, 0.0])
    assert (x1 + x2) / 2 == pytest.approx(feet[0], abs=0.5)
    assert y2 == pytest.approx(feet[1], abs=0.5)
    assert y2 - y1 == pytest.approx(320.0 * 1.75 / 4.0, rel=1e-3)  # f h / d
    assert x2 - x1 == pytest.approx(320.0 * 2 * 0.22 / 4.0, rel=1e-3)
    assert out.truth.visible_fraction.tolist() == [1.0]
    np.testing.assert_allclose(out.truth.person_boxes[0], out.boxes[0])
    assert out.scores[0] > 0.9
    assert out.stamp_ns == 7 and out.camera == "front"


def test_each_camera_of_a_rig_sees_its_own_side() -> None:
    rear = rebuilt(
        PINHOLE, name="rear", T_camera_lidar=mount_camera(-0.2, 0, 0.6, yaw=np.pi, optical=True)
    )
    robot = Pose2D(1.0, 2.0, 0.5)
    behind = robot.transform().apply(np.array([[-4.0, 0.0, 0.0]]))[0, :2].tolist()
    people = make_bodies([behind])
    front_view = detect(PINHOLE, make_world(), people, robot=robot)
    rear_view = detect(rear, make_world(), people, robot=robot)
    assert front_view.truth is not None and rear_view.truth is not None
    assert len(front_view.truth.person_ids) == 0
    assert rear_view.truth.person_ids.tolist() == [100] and rear_view.camera == "rear"
    x1, _, x2, y2 = rear_view.boxes[0]
    assert (x1 + x2) / 2 == pytest.approx(320.0, abs=0.5)
    assert y2 == pytest.approx(240.0 + 320.0 * 1.05 / 3.8, abs=1.0)  # feet 3.8 m ahead


def test_person_behind_a_wall_is_not_seen() -> None:
    wall = make_world(walls=[[2.0, -3.0, 2.0, 3.0]])
    out = detect(PINHOLE, wall, make_bodies([[4.0, 0.0]]))
    assert out.truth is not None
    assert len(out.boxes) == 0
    assert 100 not in out.truth.person_ids


def test_person_behind_a_nearer_person_is_hidden_fully_or_partly() -> None:
    people = make_bodies([[3.0, 0.0], [6.0, 0.0], [6.0, 0.45]])
    out = detect(PINHOLE, make_world(), people)
    assert out.truth is not None
    seen = dict(
        zip(out.truth.person_ids.tolist(), out.truth.visible_fraction.tolist(), strict=True)
    )
    assert seen[100] == 1.0
    assert 101 not in seen
    assert 0.0 < seen[102] < 1.0
    box = out.truth.person_boxes[out.truth.person_ids.tolist().index(102)]
    full = 320.0 * 2 * 0.22 / 6.0
    assert box[2] - box[0] < full  # only the part beside the front person


def test_counter_in_front_hides_the_legs() -> None:
    person = make_bodies([[4.0, 0.0]])
    clear = detect(PINHOLE, make_world(), person)
    counter = detect(PINHOLE, make_world(tables=[[3.2, -1.0, 3.7, 1.0, 0.0, 0.9]]), person)
    assert clear.truth is not None and counter.truth is not None
    assert counter.truth.visible_fraction[0] < 0.7
    clear_box, hidden_box = clear.truth.person_boxes[0], counter.truth.person_boxes[0]
    assert hidden_box[3] < clear_box[3] - 40  # the bottom rises above the counter
    assert hidden_box[1] == pytest.approx(clear_box[1])
    # The bottom lies where the ray over the counter's edge meets the person.
    edge = project_world(PINHOLE, [3.7, 0.0, 0.9])
    assert hidden_box[3] == pytest.approx(edge[1], abs=4.0)


def test_table_top_hides_a_band_but_not_the_feet() -> None:
    # Seen from 1.05 m, a top at 0.75 m from 1.5 to 3.9 m hides z = 0.2..0.73 m at 4 m,
    # while the rays to the feet pass under it.
    person = make_bodies([[4.0, 0.0]])
    table = detect(PINHOLE, make_world(tables=[[1.5, -1.0, 3.9, 1.0, 0.72, 0.75]]), person)
    assert table.truth is not None
    assert 0.6 < table.truth.visible_fraction[0] < 0.9
    assert table.truth.person_boxes[0][3] == pytest.approx(project_world(PINHOLE, [4, 0, 0])[1])


def test_pillars_and_low_obstacles_occlude_up_to_their_height() -> None:
    person = make_bodies([[4.0, 0.0]])
    pillar = detect(PINHOLE, make_world(circles=[[2.0, 0.0, 0.5]], circle_height=[3.0]), person)
    bin_ = detect(PINHOLE, make_world(circles=[[3.3, 0.0, 0.3]], circle_height=[0.8]), person)
    assert pillar.truth is not None and bin_.truth is not None
    assert len(pillar.truth.person_ids) == 0
    assert 0.4 < bin_.truth.visible_fraction[0] < 1.0


def rates(distance: float, seeds: int) -> tuple[float, np.ndarray]:
    model = DetectorModel(false_positives_per_frame=0.0, duplicate_probability=0.0)
    scores = []
    for seed in range(seeds):
        out = detect(PINHOLE, make_world(), make_bodies([[distance, 0.2]]), model, seed)
        scores.extend(out.scores.tolist())
    return len(scores) / seeds, np.array(scores)


def test_far_people_are_rarely_found_and_score_low_near_people_score_high() -> None:
    far_recall, far_scores = rates(25.0, 300)
    near_recall, near_scores = rates(3.0, 300)
    assert far_recall < 0.1
    assert np.all(far_scores < 0.75)
    assert near_recall > 0.88
    assert np.mean(near_scores > 0.9) > 0.9


def test_person_next_to_the_panorama_is_cut_at_the_bottom() -> None:
    out = detect(PANORAMA, make_world(), make_bodies([[0.6, 0.0]]))
    assert out.truth is not None
    assert out.truth.person_boxes[0][3] == PANORAMA.height
    assert 0.0 < out.truth.visible_fraction[0] < 0.5
    short = detect(PANORAMA, make_world(), make_bodies([[1.5, 0.0]], height=1.5))
    assert short.truth is not None and len(short.boxes) == 1
    assert short.boxes[0][3] == PANORAMA.height
    assert short.boxes[0][1] > 20.0  # the head is in the image
    assert short.truth.visible_fraction[0] > 0.8


def test_person_cut_by_the_pinhole_border_reaches_it() -> None:
    # At the edge of the 90-degree field of view, half the body is outside the image.
    out = detect(PINHOLE, make_world(), make_bodies([[3.0, 3.0]]))
    assert out.truth is not None
    assert out.truth.person_boxes[0][0] == 0.0
    assert 0.3 < out.truth.visible_fraction[0] < 0.8


def test_person_across_the_panorama_cut_keeps_the_wider_side() -> None:
    camera = rebuilt(PANORAMA, T_camera_lidar=mount_camera(0.0, 0.0, 0.5, optical=False))
    pixels_per_rad = camera.width / (2 * np.pi)
    for side in (1.0, -1.0):
        # Centre 15 px from the cut, on the low (side 1) or high (side -1) side of u.
        bearing = side * (np.pi - 15.0 / pixels_per_rad)
        out = detect(
            camera, make_world(), make_bodies([[3 * np.cos(bearing), 3 * np.sin(bearing)]])
        )
        assert out.truth is not None and len(out.boxes) == 1
        x1, _, x2, _ = out.truth.person_boxes[0]
        half_width = pixels_per_rad * np.arctan(0.22 / 3.0)
        if side > 0:
            assert x1 == 0.0 and x2 == pytest.approx(15.0 + half_width, abs=2.0)
        else:
            assert x2 == camera.width and x1 == pytest.approx(camera.width - 15 - half_width, abs=2)


def test_false_positives_come_at_the_expected_rate_some_with_high_scores() -> None:
    model = exact(false_positives_per_frame=2.0)
    world = make_world(walls=[[6.0, -20.0, 6.0, 20.0]])
    for camera in (PINHOLE, PANORAMA):
        counts, scores = [], []
        for seed in range(300):
            out = detect(camera, world, make_bodies([]), model, seed)
            assert out.truth is not None
            assert np.all(out.truth.box_person_ids == -1)
            counts.append(len(out.boxes))
            scores.extend(out.scores.tolist())
        assert np.mean(counts) == pytest.approx(2.0, abs=0.25)
        high = np.mean(np.array(scores) > 0.75)
        assert high == pytest.approx(model.fp_high_score_fraction, abs=0.06)


def test_person_like_objects_are_persistent_confident_false_positives() -> None:
    model = exact(confuser_probability=0.6)
    mannequin = make_world(person_like=[[4.0, 0.5, 1.8]])
    found = []
    for seed in range(200):
        out = detect(PINHOLE, mannequin, make_bodies([]), model, seed)
        assert out.truth is not None and np.all(out.truth.box_person_ids == -1)
        found.extend(out.scores.tolist())
    assert len(found) / 200 == pytest.approx(0.6, abs=0.1)
    assert np.all(np.array(found) > 0.75)
    walled = make_world(walls=[[2.0, -3.0, 2.0, 3.0]], person_like=[[4.0, 0.5, 1.8]])
    assert all(
        len(detect(PINHOLE, walled, make_bodies([]), model, s).boxes) == 0 for s in range(20)
    )


def test_duplicates_only_when_enabled() -> None:
    people = make_bodies([[4.0, -1.0], [5.0, 1.5]])
    twice = detect(PINHOLE, make_world(), people, exact(duplicate_probability=1.0))
    assert twice.truth is not None
    ids = twice.truth.box_person_ids.tolist()
    assert sorted(ids) == [100, 100, 101, 101]
    for pid in (100, 101):
        mine = twice.scores[twice.truth.box_person_ids == pid]
        assert mine.max() > mine.min()  # the copy scores lower
    never = DetectorModel(duplicate_probability=0.0, false_positives_per_frame=0.0)
    for seed in range(100):
        out = detect(PINHOLE, make_world(), people, never, seed)
        assert out.truth is not None
        ids = out.truth.box_person_ids.tolist()
        assert len(ids) == len(set(ids))


def test_group_merges_only_when_enabled() -> None:
    # The second person stands half behind the first, at about the same depth.
    pair = make_bodies([[4.0, 0.0], [4.3, 0.25]])
    merged = detect(PINHOLE, make_world(), pair, exact(merge_probability=1.0))
    assert merged.truth is not None
    assert merged.truth.box_person_ids.tolist() == [100]  # the nearer person
    union = merged.truth.person_boxes
    np.testing.assert_allclose(merged.boxes[0, :2], union[:, :2].min(axis=0))
    np.testing.assert_allclose(merged.boxes[0, 2:], union[:, 2:].max(axis=0))

    def ids(model: DetectorModel, seed: int) -> list[int]:
        out = detect(PINHOLE, make_world(), pair, model, seed)
        assert out.truth is not None
        return sorted(out.truth.box_person_ids.tolist())

    assert all(ids(exact(), seed) == [100, 101] for seed in range(50))
    sometimes = [ids(exact(merge_probability=0.5), seed) for seed in range(50)]
    assert [100] in sometimes and [100, 101] in sometimes
    apart = make_bodies([[4.0, -1.0], [4.0, 1.0]])
    assert len(detect(PINHOLE, make_world(), apart, exact(merge_probability=1.0)).boxes) == 2


def crowd(seed: int) -> tuple[World, Bodies]:
    rng = np.random.default_rng(seed)
    world = make_world(
        walls=[[-8.0, -6.0, 8.0, -6.0], [8.0, -6.0, 8.0, 6.0], [-3.0, 2.0, -1.0, 4.0]],
        circles=[[2.0, 1.0, 0.3], [-2.0, -2.0, 0.05]],
        circle_height=[2.5, 0.7],
        tables=[[3.0, -2.0, 3.8, -1.2, 0.72, 0.75]],
        person_like=[[5.0, 3.0, 1.7]],
    )
    xy = rng.uniform(-7.0, 7.0, (20, 2))
    xy = xy[np.linalg.norm(xy, axis=1) > 0.5]
    n = len(xy)
    bodies = Bodies(
        ids=np.arange(n, dtype=np.int64),
        xy=xy,
        height=rng.uniform(1.5, 1.95, n),
        radius=rng.uniform(0.18, 0.28, n),
    )
    return world, bodies


def test_same_seed_same_boxes() -> None:
    world, bodies = crowd(3)
    model = DetectorModel(false_positives_per_frame=2.0, duplicate_probability=0.2)
    a, b = detect(PANORAMA, world, bodies, model, 11), detect(PANORAMA, world, bodies, model, 11)
    c = detect(PANORAMA, world, bodies, model, 12)
    assert a.truth is not None and b.truth is not None
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.truth.box_person_ids, b.truth.box_person_ids)
    assert a.boxes.shape != c.boxes.shape or not np.array_equal(a.boxes, c.boxes)


def test_boxes_stay_inside_the_image_and_are_sorted_by_score() -> None:
    distorted = rebuilt(PINHOLE, dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    model = DetectorModel(false_positives_per_frame=3.0, duplicate_probability=0.3, jitter=0.1)
    for camera in (PINHOLE, distorted, PANORAMA):
        for seed in range(25):
            world, bodies = crowd(seed)
            robot = Pose2D(0.0, 0.0, seed * 0.7)
            out = detect(camera, world, bodies, model, seed, robot)
            assert out.truth is not None
            for boxes in (out.boxes, out.truth.person_boxes):
                assert boxes.dtype == np.float32
                assert np.all(boxes[:, 0] >= 0) and np.all(boxes[:, 2] <= camera.width)
                assert np.all(boxes[:, 1] >= 0) and np.all(boxes[:, 3] <= camera.height)
                assert np.all(boxes[:, 0] < boxes[:, 2]) and np.all(boxes[:, 1] < boxes[:, 3])
            assert np.all((out.scores >= 0) & (out.scores <= 1))
            assert np.all(np.diff(out.scores) <= 0)
            assert len(out.truth.box_person_ids) == len(out.boxes)
            assert set(out.truth.box_person_ids.tolist()) <= {-1, *out.truth.person_ids.tolist()}
            assert np.all((out.truth.visible_fraction > 0) & (out.truth.visible_fraction <= 1))


def test_detector_model_validates_its_ranges() -> None:
    with pytest.raises(ValidationError):
        DetectorModel(min_height_px=60.0, full_height_px=50.0)
    with pytest.raises(ValidationError):
        DetectorModel(min_visible=0.7, full_visible=0.6)
    with pytest.raises(ValidationError):
        DetectorModel.model_validate({"recall": 0.9})
    with pytest.raises(ValidationError):
        DetectorModel(max_recall=1.5)
    assert DetectorModel.model_validate({"jitter": 0.05}).jitter == 0.05
