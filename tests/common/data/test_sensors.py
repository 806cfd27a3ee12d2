"""Sensor models: projection against OpenCV, the panorama formula, and config validation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from common.data.geometry import Transform
from common.data.sensors import (
    CylindricalCamera,
    LidarSpec,
    PinholeCamera,
    Rig,
    mount_camera,
    project_scan,
)

LIDAR = LidarSpec(
    beams=1091,
    angle_min=-np.pi,
    angle_increment=2 * np.pi / 1091,
    range_min=0.05,
    range_max=30.0,
    mounting_height=0.45,
    rate_hz=15.0,
)


def pinhole(**overrides: object) -> PinholeCamera:
    args: dict[str, object] = {
        "name": "front",
        "width": 640,
        "height": 480,
        "fx": 320.0,
        "fy": 330.0,
        "cx": 318.0,
        "cy": 244.0,
        "dist": (-0.12, 0.03, 0.001, -0.002, 0.0),
        "T_camera_lidar": mount_camera(0.1, 0.05, 0.6, pitch=0.05, yaw=0.1, optical=True),
    }
    args.update(overrides)
    return PinholeCamera.model_validate(args)


def test_pinhole_matches_cv2_project_points() -> None:
    cam = pinhole()
    rng = np.random.default_rng(0)
    pts = np.stack(
        [rng.uniform(1, 10, 200), rng.uniform(-3, 3, 200), rng.uniform(-0.5, 1.5, 200)], 1
    )
    uv, _ = cam.project(pts)
    t = cam.transform
    rvec, _ = cv2.Rodrigues(t.rotation)
    expected, _ = cv2.projectPoints(
        pts.reshape(-1, 1, 3), rvec, t.translation, cam.camera_matrix, np.array(cam.dist)
    )
    np.testing.assert_allclose(uv, expected.reshape(-1, 2), atol=1e-6)


def test_pinhole_round_trip_through_undistort() -> None:
    cam = pinhole()
    pts = np.array([[4.0, 0.5, 0.2], [2.0, -1.0, -0.3], [6.0, 1.5, 0.0]])
    uv, seen = cam.project(pts)
    assert seen.all()
    rays = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.camera_matrix, np.array(cam.dist))
    cam_pts = cam.transform.apply(pts)
    np.testing.assert_allclose(rays.reshape(-1, 2), cam_pts[:, :2] / cam_pts[:, 2:], atol=1e-4)


def test_pinhole_visibility_front_and_bounds() -> None:
    cam = pinhole(dist=())
    pts = np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 20.0, 0.0], [0.5, 0.0, -3.0]])
    _, seen = cam.project(pts)
    assert seen.tolist() == [True, False, False, False]


def test_distortion_fold_back_is_not_in_view() -> None:
    # Strong barrel distortion maps points far off-axis back into the image.
    cam = pinhole(
        fx=500.0,
        fy=500.0,
        dist=(-0.3, 0.0, 0.0, 0.0, 0.0),
        T_camera_lidar=mount_camera(0.0, 0.0, 0.6, optical=True),
    )
    far_side = np.array([[1.0, 2.0, 0.6]])  # 63 degrees left, past the fold
    uv, seen = cam.project(far_side)
    assert 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height
    assert not seen[0]


def jrdb_panorama() -> CylindricalCamera:
    return CylindricalCamera(
        name="pano",
        width=3760,
        height=480,
        f=485.78,
        cy=210.0,
        T_camera_lidar=mount_camera(0.0, 0.0, 0.5, optical=False),
    )


def test_panorama_formula_of_the_jackrabbot_dataset() -> None:
    cam = jrdb_panorama()
    # Straight ahead at the laser's height: image centre, 0.5 m below the camera.
    uv, seen = cam.project(np.array([[4.0, 0.0, 0.0], [0.0, -4.0, 0.0], [0.0, 4.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [1880.0, 485.78 * 0.5 / 4.0 + 210.0])
    np.testing.assert_allclose(uv[1, 0], 1880.0 + 940.0)  # right of the robot: u grows clockwise
    np.testing.assert_allclose(uv[2, 0], 1880.0 - 940.0)
    assert seen.all()
    # Too close: the laser plane falls below the bottom row.
    _, seen_near = cam.project(np.array([[0.4, 0.0, 0.0]]))
    assert not seen_near[0]


def test_project_scan_several_cameras_and_no_returns() -> None:
    rig = Rig(lidar=LIDAR, cameras=(pinhole(), jrdb_panorama()))
    ranges = np.full(LIDAR.beams, 5.0)
    ranges[:10] = np.nan
    ranges[10:20] = 0.0
    uv, seen = project_scan(rig.cameras, ranges, LIDAR.angles())
    assert uv.shape == (2, LIDAR.beams, 2) and seen.shape == (2, LIDAR.beams)
    assert not seen[:, :20].any()
    assert seen[1, 20:].all()  # the panorama sees all around at 5 m
    front = np.abs(LIDAR.angles()) < np.radians(30)
    assert seen[0, front].all() and not seen[0, np.abs(LIDAR.angles()) > np.radians(60)].any()


def test_scan_starting_at_zero() -> None:
    spec = LidarSpec(
        beams=400,
        angle_min=0.0,
        angle_increment=2 * np.pi / 400,
        range_min=0.1,
        range_max=12.0,
        mounting_height=0.2,
        rate_hz=10.0,
    )
    a = spec.angles()
    assert a[0] == 0.0 and a[100] == pytest.approx(np.pi / 2)
    assert spec.angle_max == pytest.approx(2 * np.pi * 399 / 400)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("beams", 0, "greater than 0"),
        ("range_min", -1.0, "greater than or equal to 0"),
        ("range_max", 0.01, "must exceed range_min"),
        ("angle_increment", 0.0, "greater than 0"),
        ("beams", 5000, "span more than 360 degrees"),
    ],
)
def test_bad_lidar_rejected(field: str, value: object, message: str) -> None:
    args = LIDAR.model_dump()
    args[field] = value
    with pytest.raises(ValidationError, match=message):
        LidarSpec.model_validate(args)


def test_camera_facing_nowhere_rejected() -> None:
    up = pinhole(T_camera_lidar=mount_camera(0.0, 0.0, 0.6, pitch=-np.pi / 2, optical=True))
    with pytest.raises(ValidationError, match="sees no point of the scan plane"):
        Rig(lidar=LIDAR, cameras=(up,))


def test_non_rigid_extrinsics_rejected() -> None:
    m = Transform.identity().matrix() * 2.0
    m[3, 3] = 1.0
    with pytest.raises(ValidationError, match="not a proper rotation"):
        pinhole(T_camera_lidar=tuple(tuple(r) for r in m))


def test_duplicate_camera_names_rejected() -> None:
    with pytest.raises(ValidationError, match="unique"):
        Rig(lidar=LIDAR, cameras=(pinhole(), pinhole()))


def test_bad_distortion_length_rejected() -> None:
    with pytest.raises(ValidationError, match="distortion values"):
        pinhole(dist=(0.1, 0.2))


def test_copies_and_equality_ignore_cached_projections() -> None:
    cam = pinhole()
    point = np.array([[4.0, 0.0, 0.0]])
    before = cam.project(point)[0]
    moved = cam.model_copy(update={"T_camera_lidar": mount_camera(0.0, 1.0, 0.6, optical=True)})
    assert not np.allclose(moved.project(point)[0], before)
    assert cam == pinhole() and moved != cam
    with pytest.raises(ValidationError):
        cam.model_copy(update={"fx": -1.0})
