"""Robot motion compensation: people are tracked in the odometry frame, not the LiDAR's.

A person standing still stays still in the odometry frame while the robot drives or turns;
in the LiDAR frame they would sweep past at the robot's speed and the constant-velocity
model would chase them. The LiDAR is taken to sit at the odometry's base in the plane (the
simulator's robots do); a LiDAR mounted off the base's centre shifts the frame by that
offset rotated with the robot, which shows as motion of everything while the robot turns.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.data.frame import Odometry


class Pose2D(NamedTuple):
    """The LiDAR's pose in the odometry frame."""

    x: float
    y: float
    yaw: float


IDENTITY = Pose2D(0.0, 0.0, 0.0)


def pose_of(odometry: Odometry | None) -> Pose2D:
    """The pose a frame's odometry gives; without odometry the LiDAR frame stands in for
    the odometry frame (a robot that never moves)."""
    if odometry is None:
        return IDENTITY
    return Pose2D(float(odometry.x), float(odometry.y), float(odometry.yaw))


def rotation(yaw: float) -> np.ndarray:
    """R (2, 2) turning scan-frame axes into odometry-frame axes."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_odom(xy: np.ndarray, pose: Pose2D) -> np.ndarray:
    """Scan-frame points (N, 2) -> odometry frame (N, 2)."""
    return np.reshape(xy, (-1, 2)) @ rotation(pose.yaw).T + np.array([pose.x, pose.y])


def to_scan(xy: np.ndarray, pose: Pose2D) -> np.ndarray:
    """Odometry-frame points (N, 2) -> the scan frame at ``pose`` (N, 2)."""
    return (np.reshape(xy, (-1, 2)) - np.array([pose.x, pose.y])) @ rotation(pose.yaw)


def vectors_to_scan(v: np.ndarray, pose: Pose2D) -> np.ndarray:
    """Odometry-frame vectors (N, 2) (ground velocities) in the scan frame's axes (N, 2)."""
    return np.reshape(v, (-1, 2)) @ rotation(pose.yaw)


def covariances_to_scan(p: np.ndarray, pose: Pose2D) -> np.ndarray:
    """State covariances (N, 4, 4) of [x, y, vx, vy] in the odometry frame -> scan axes."""
    r_t = rotation(pose.yaw).T
    block = np.zeros((4, 4))
    block[:2, :2] = block[2:, 2:] = r_t
    return block @ p @ block.T
