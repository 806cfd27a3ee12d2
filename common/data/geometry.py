"""Rigid transforms and planar helpers in REP-103 (x forward, y left, z up, metres, radians)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll), the ROS fixed-axis convention."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Transform:
    """A rigid transform T_a_b: maps points expressed in frame b into frame a."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    @staticmethod
    def identity() -> Transform:
        return Transform(np.eye(3), np.zeros(3))

    @staticmethod
    def from_xyz_rpy(
        x: float = 0.0,
        y: float = 0.0,
        z: float = 0.0,
        roll: float = 0.0,
        pitch: float = 0.0,
        yaw: float = 0.0,
    ) -> Transform:
        return Transform(rotation_rpy(roll, pitch, yaw), np.array([x, y, z], dtype=float))

    @staticmethod
    def from_matrix(matrix: npt.ArrayLike) -> Transform:
        m = np.asarray(matrix, dtype=float)
        if m.shape != (4, 4):
            raise ValueError(f"a transform matrix must be 4x4, got {m.shape}")
        return Transform(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> Transform:
        rt = self.rotation.T
        return Transform(rt, -rt @ self.translation)

    def compose(self, other: Transform) -> Transform:
        """self * other: T_a_b.compose(T_b_c) = T_a_c."""
        return Transform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def apply(self, points: FloatArray) -> np.ndarray:
        """Transform points (N, 3) from frame b into frame a."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.translation

    def yaw(self) -> float:
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))


@dataclass(frozen=True)
class Pose2D:
    """A planar pose of a body in the world frame."""

    x: float
    y: float
    yaw: float

    def transform(self, z: float = 0.0) -> Transform:
        """T_world_body with the body at height z."""
        return Transform.from_xyz_rpy(self.x, self.y, z, yaw=self.yaw)


def polar_to_xy(ranges: FloatArray, angles: FloatArray) -> np.ndarray:
    """Scan points (N,) x (N,) -> (N, 2) in the sensor frame."""
    r = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


def wrap_angle(angle: npt.ArrayLike) -> np.ndarray:
    """Wrap into [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def canonical_to_global(
    scan_r: npt.ArrayLike, scan_phi: npt.ArrayLike, dx: npt.ArrayLike, dy: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Canonical offsets (dx across the ray, dy along it) of scan points -> polar (r, phi).

    SPEC 4; arguments broadcast against each other, e.g. (N,) points with (N,) offsets.
    """
    along = np.asarray(scan_r, dtype=float) + np.asarray(dy, dtype=float)  # (...)
    # atan2(dx, along), not (along, dx): the canonical y axis is the ray itself.
    bearing = np.arctan2(np.asarray(dx, dtype=float), along)  # (...)
    return along / np.cos(bearing), bearing + np.asarray(scan_phi, dtype=float)


def global_to_canonical(
    scan_r: npt.ArrayLike, scan_phi: npt.ArrayLike, r_a: npt.ArrayLike, phi_a: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Polar targets (r_a, phi_a) -> canonical offsets (dx, dy) from scan points; broadcasts."""
    relative = np.asarray(phi_a, dtype=float) - np.asarray(scan_phi, dtype=float)  # (...)
    r = np.asarray(r_a, dtype=float)
    return r * np.sin(relative), r * np.cos(relative) - np.asarray(scan_r, dtype=float)
