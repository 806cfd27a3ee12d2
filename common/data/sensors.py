"""Sensor models: the 2D LiDAR and the cameras of a robot, and projection of scan points.

Conventions (SPEC section 1): REP-103 everywhere; a scan is ``ranges[i]`` at
``angle_min + i * angle_increment``. ``T_camera_lidar`` maps points from the LiDAR frame
into the camera frame: the OpenCV optical frame (x right, y down, z forward) for a
pinhole camera, and a REP-103 body frame (x forward, y left, z up) for the cylindrical
panorama, as in the JackRabbot dataset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import Annotated, Any, Literal, Self

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.data.geometry import Transform, rotation_rpy

# Rotation from a REP-103 body frame (x fwd, y left, z up) to the optical frame
# (x right, y down, z fwd): optical = R @ body.
BODY_TO_OPTICAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

_FROZEN = ConfigDict(frozen=True, extra="forbid")

# Resolution of the search for where a distortion model folds back (PinholeCamera).
_FOLD_DIRECTIONS = 72
_FOLD_SAMPLES = 400
_FOLD_MAX_RADIUS = 4.0  # normalised, about 76 degrees off-axis


class LidarSpec(BaseModel):
    """Geometry and timing of one (possibly merged) 2D scan."""

    model_config = _FROZEN

    frame_id: str = "laser"
    beams: int = Field(gt=0)
    angle_min: float
    angle_increment: float = Field(gt=0.0, le=np.pi)
    range_min: float = Field(ge=0.0)
    range_max: float = Field(gt=0.0)
    mounting_height: float = Field(gt=0.0, le=3.0, description="scan plane above ground, m")
    rate_hz: float = Field(gt=0.0, le=200.0)

    @model_validator(mode="after")
    def _consistent(self) -> LidarSpec:
        if self.range_max <= self.range_min:
            raise ValueError(
                f"range_max ({self.range_max}) must exceed range_min ({self.range_min})"
            )
        if (self.beams - 1) * self.angle_increment > 2.0 * np.pi + 1e-6:
            raise ValueError(
                f"{self.beams} beams at {self.angle_increment} rad span more than 360 degrees"
            )
        return self

    @property
    def angle_max(self) -> float:
        """Bearing of the last beam (inclusive), as in sensor_msgs/LaserScan."""
        return self.angle_min + (self.beams - 1) * self.angle_increment

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def angles(self) -> np.ndarray:
        """Beam bearings (N,) float64, ascending, not wrapped."""
        return self.angle_min + np.arange(self.beams) * self.angle_increment


def _as_transform(rows: tuple[tuple[float, ...], ...]) -> Transform:
    return Transform.from_matrix(np.array(rows, dtype=float))


class _CameraBase(BaseModel):
    model_config = _FROZEN

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    rate_hz: float = Field(default=15.0, gt=0.0, le=200.0)
    T_camera_lidar: tuple[tuple[float, ...], ...] = Field(
        description="4x4 row-major transform from the LiDAR frame into the camera frame"
    )

    @field_validator("T_camera_lidar")
    @classmethod
    def _rigid(cls, rows: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        m = np.array(rows, dtype=float)
        if m.shape != (4, 4):
            raise ValueError(f"T_camera_lidar must be 4x4, got {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("T_camera_lidar has non-finite entries")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("T_camera_lidar's rotation is not a proper rotation matrix")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError("T_camera_lidar's last row must be 0 0 0 1")
        return rows

    def __eq__(self, other: object) -> bool:
        # Compare fields only: cached projections (numpy arrays) are not part of a camera.
        if not isinstance(other, _CameraBase):
            return NotImplemented
        return type(self) is type(other) and self.model_dump() == other.model_dump()

    __hash__ = BaseModel.__hash__

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Self:
        """A validated copy; pydantic's own would keep cached projections of the original."""
        return self.model_validate({**self.model_dump(), **(update or {})})

    @cached_property
    def transform(self) -> Transform:
        return _as_transform(self.T_camera_lidar)

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR-frame points (N, 3) -> pixels (N, 2) (u right, v down) and in-view mask (N,).

        A point is in view when it lies in front of the camera and projects inside the
        image; pixels of points out of view are still returned but mean nothing.
        """
        raise NotImplementedError


class PinholeCamera(_CameraBase):
    """A pinhole camera with OpenCV distortion (``cv2.projectPoints``)."""

    model: Literal["pinhole"] = "pinhole"
    fx: float = Field(gt=0.0)
    fy: float = Field(gt=0.0)
    cx: float
    cy: float
    dist: tuple[float, ...] = Field(
        default=(), description="OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]])"
    )

    @field_validator("dist")
    @classmethod
    def _dist_len(cls, d: tuple[float, ...]) -> tuple[float, ...]:
        if len(d) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"OpenCV takes 0, 4, 5, 8, 12 or 14 distortion values, got {len(d)}")
        return d

    @cached_property
    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @cached_property
    def _dist_array(self) -> np.ndarray:
        return np.array(self.dist if self.dist else (0.0, 0.0, 0.0, 0.0), dtype=float)

    @cached_property
    def fold_radius(self) -> np.ndarray:
        """Per direction (_FOLD_DIRECTIONS,) the normalised radius where distortion folds back.

        Distortion polynomials stop growing with the angle off-axis and fold far points
        back into the image; past the fold the model means nothing, so such points are
        out of view.
        """
        theta = np.linspace(-np.pi, np.pi, _FOLD_DIRECTIONS, endpoint=False)
        radii = np.linspace(0.0, _FOLD_MAX_RADIUS, _FOLD_SAMPLES)
        rr, tt = np.meshgrid(radii, theta)  # (D, S)
        rays = np.stack([rr * np.cos(tt), rr * np.sin(tt), np.ones_like(rr)], -1).reshape(-1, 3)
        uv, _ = cv2.projectPoints(
            rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.camera_matrix, self._dist_array
        )
        centre = np.array([self.cx, self.cy])
        dist_px = np.linalg.norm(uv.reshape(_FOLD_DIRECTIONS, _FOLD_SAMPLES, 2) - centre, axis=-1)
        growing = np.diff(dist_px, axis=1) > 0  # (D, S-1)
        first_fold = np.where(growing.all(1), _FOLD_SAMPLES - 1, np.argmin(growing, axis=1))
        return radii[first_fold]

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(points_lidar, dtype=float).reshape(-1, 3)
        cam = self.transform.apply(pts)  # (N, 3) optical frame
        z = cam[:, 2]
        in_front = z > 1e-3
        if len(pts) == 0:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        uv, _ = cv2.projectPoints(
            cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.camera_matrix, self._dist_array
        )
        uv = uv.reshape(-1, 2)
        safe_z = np.where(in_front, z, 1.0)
        xn, yn = cam[:, 0] / safe_z, cam[:, 1] / safe_z
        direction = np.round((np.arctan2(yn, xn) + np.pi) / (2 * np.pi) * _FOLD_DIRECTIONS)
        in_model = np.hypot(xn, yn) < self.fold_radius[direction.astype(int) % _FOLD_DIRECTIONS]
        in_image = (uv[:, 0] >= 0) & (uv[:, 0] < self.width)
        in_image &= (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return uv, in_front & in_model & in_image


class FisheyeCamera(_CameraBase):
    """A fisheye camera with the equidistant distortion (ROS ``equidistant``,
    ``cv2.fisheye``): theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).
    """

    model: Literal["fisheye"] = "fisheye"
    fx: float = Field(gt=0.0)
    fy: float = Field(gt=0.0)
    cx: float
    cy: float
    dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @cached_property
    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @cached_property
    def max_theta(self) -> float:
        """The angle off-axis (rad, below 90 degrees) up to which the distortion still grows.

        Past it the polynomial folds far points back into the image: out of view.
        """
        theta = np.linspace(0.0, np.pi / 2.0, _FOLD_SAMPLES, endpoint=False)
        k1, k2, k3, k4 = self.dist
        t2 = theta * theta
        distorted = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))  # (S,)
        growing = np.diff(distorted) > 0  # (S-1,)
        return float(theta[-1] if growing.all() else theta[int(np.argmin(growing))])

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(points_lidar, dtype=float).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        cam = self.transform.apply(pts)  # (N, 3) optical frame
        off_axis = np.arctan2(np.hypot(cam[:, 0], cam[:, 1]), cam[:, 2])  # (N,)
        uv, _ = cv2.fisheye.projectPoints(
            cam.reshape(-1, 1, 3),
            np.zeros(3),
            np.zeros(3),
            self.camera_matrix,
            np.array(self.dist, dtype=float),
        )
        uv = uv.reshape(-1, 2)
        in_image = (uv[:, 0] >= 0) & (uv[:, 0] < self.width)
        in_image &= (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return uv, (cam[:, 2] > 1e-3) & (off_axis < self.max_theta) & in_image


class CylindricalCamera(_CameraBase):
    """A stitched 360-degree cylindrical panorama (JackRabbot dataset, SPEC section 9).

    u = width (atan2(-y, x) / 2pi + 0.5): image centre straight ahead, u grows clockwise;
    v = f (-z) / sqrt(x^2 + y^2) + cy.
    """

    model: Literal["cylindrical"] = "cylindrical"
    f: float = Field(gt=0.0, description="vertical focal length, px")
    cy: float

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = self.transform.apply(np.asarray(points_lidar, dtype=float).reshape(-1, 3))
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        rho = np.hypot(x, y)
        safe = np.maximum(rho, 1e-9)
        u = self.width * (np.arctan2(-y, x) / (2.0 * np.pi) + 0.5)
        v = self.f * (-z) / safe + self.cy
        in_view = (rho > 1e-3) & (v >= 0.0) & (v < self.height)
        return np.stack([u, v], axis=-1), in_view


CameraModel = PinholeCamera | FisheyeCamera | CylindricalCamera
Camera = Annotated[CameraModel, Field(discriminator="model")]

# Scan-plane probe used to reject cameras that can never see a scan point.
_PROBE_RANGES = np.array([0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 30.0])
_PROBE_ANGLES = np.linspace(-np.pi, np.pi, 360, endpoint=False)


class Rig(BaseModel):
    """A robot's sensors: one (merged) scan and any number of cameras, all calibrated."""

    model_config = _FROZEN

    lidar: LidarSpec
    cameras: tuple[Camera, ...] = ()

    @model_validator(mode="after")
    def _cameras_usable(self) -> Rig:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        rr, aa = np.meshgrid(_PROBE_RANGES, _PROBE_ANGLES)
        probe = np.stack([rr.ravel() * np.cos(aa.ravel()), rr.ravel() * np.sin(aa.ravel())], 1)
        probe3 = np.concatenate([probe, np.zeros((len(probe), 1))], 1)
        for cam in self.cameras:
            _, seen = cam.project(probe3)
            if not seen.any():
                raise ValueError(
                    f"camera {cam.name!r} sees no point of the scan plane within 30 m: "
                    "check T_camera_lidar (facing away from the scan plane, or inverted?)"
                )
        return self

    def camera(self, name: str) -> CameraModel:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"no camera {name!r} in rig (have {[c.name for c in self.cameras]})")


def scan_points_3d(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Scan (N,), (N,) -> points (N, 3) in the LiDAR frame (the scan plane is z = 0)."""
    r = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float)
    return np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=-1)


def project_scan(
    cameras: tuple[CameraModel, ...] | list[CameraModel],
    ranges: np.ndarray,
    angles: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Project scan points into every camera.

    Returns pixels (C, N, 2) and in-view masks (C, N) bool; non-finite ranges are never
    in view.
    """
    r = np.asarray(ranges, dtype=float)
    finite = np.isfinite(r) & (r > 0)
    pts = scan_points_3d(np.where(finite, r, 1.0), angles)
    uvs, masks = [], []
    for cam in cameras:
        uv, seen = cam.project(pts)
        uvs.append(uv)
        masks.append(seen & finite)
    n = len(r)
    if not uvs:
        return np.zeros((0, n, 2)), np.zeros((0, n), dtype=bool)
    return np.stack(uvs), np.stack(masks)


def in_camera_views(cameras: Sequence[CameraModel], xy: np.ndarray) -> np.ndarray:
    """Which scan-plane points (N, 2) any of the cameras sees -> (N,) bool."""
    points = np.concatenate([np.reshape(xy, (-1, 2)), np.zeros((len(xy), 1))], axis=1)
    seen = np.zeros(len(points), dtype=bool)
    for cam in cameras:
        seen |= cam.project(points)[1]
    return seen


def mount_camera(
    x: float,
    y: float,
    z: float,
    *,
    roll: float = 0.0,
    pitch: float = 0.0,
    yaw: float = 0.0,
    optical: bool,
) -> tuple[tuple[float, ...], ...]:
    """T_camera_lidar for a camera whose body (REP-103) sits at (x, y, z, rpy) in the LiDAR frame.

    ``optical`` gives the OpenCV optical frame (pinhole cameras); otherwise the camera
    frame is the REP-103 body frame itself (the cylindrical panorama).
    """
    T_lidar_body = Transform(rotation_rpy(roll, pitch, yaw), np.array([x, y, z], dtype=float))
    T_body_lidar = T_lidar_body.inverse()
    if optical:
        T_body_lidar = Transform(BODY_TO_OPTICAL, np.zeros(3)).compose(T_body_lidar)
    return matrix_rows(T_body_lidar)


def matrix_rows(transform: Transform) -> tuple[tuple[float, ...], ...]:
    """A transform as the nested tuples the camera models store."""
    return tuple(tuple(float(v) for v in row) for row in transform.matrix())
