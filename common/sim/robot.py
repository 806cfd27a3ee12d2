"""The robot base: drives between waypoints (or stands still) and reports wheel odometry."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.data.geometry import Pose2D, wrap_angle
from common.sim.world import World, free_point, segment_is_clear


class RobotConfig(BaseModel):
    """How the simulated robot moves."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stationary_fraction: float = Field(default=0.3, ge=0.0, le=1.0)
    speed_min: float = Field(default=0.3, ge=0.0)
    speed_max: float = Field(default=1.0, gt=0.0, le=3.0)
    max_turn_rate: float = Field(default=0.8, gt=0.0, description="rad/s")
    clearance: float = Field(default=0.6, gt=0.0, description="kept from walls and obstacles, m")
    stop_distance: float = Field(default=0.9, gt=0.0, description="waits for people this close")
    odom_speed_noise: float = Field(default=0.02, ge=0.0, description="relative, per step")
    odom_yaw_noise: float = Field(default=0.01, ge=0.0, description="relative, per step")


class Robot:
    """A differential-drive base; its pose is the pose of the merged LiDAR frame."""

    def __init__(self, world: World, config: RobotConfig, rng: np.random.Generator) -> None:
        self._config = config
        start = free_point(world, rng, config.clearance)
        self.pose = Pose2D(float(start[0]), float(start[1]), float(rng.uniform(-np.pi, np.pi)))
        self.odom = Pose2D(0.0, 0.0, 0.0)
        self.speed = 0.0
        self.turn_rate = 0.0
        stationary = rng.random() < config.stationary_fraction
        self._cruise = 0.0 if stationary else float(rng.uniform(config.speed_min, config.speed_max))
        self._goal = start

    def step(
        self, dt: float, world: World, rng: np.random.Generator, people_xy: np.ndarray
    ) -> None:
        """Drive toward the current waypoint for dt seconds; people_xy is (P, 2) world."""
        cfg = self._config
        xy = np.array([self.pose.x, self.pose.y])
        if self._cruise == 0.0:
            self.speed, self.turn_rate = 0.0, 0.0
            return
        if np.linalg.norm(self._goal - xy) < 0.5:
            self._goal = _next_goal(world, rng, xy, cfg.clearance)
        to_goal = self._goal - xy
        heading_error = float(wrap_angle(np.arctan2(to_goal[1], to_goal[0]) - self.pose.yaw))
        self.turn_rate = float(np.clip(2.0 * heading_error, -cfg.max_turn_rate, cfg.max_turn_rate))
        blocked = _person_ahead(xy, self.pose.yaw, people_xy, cfg.stop_distance)
        aligned = abs(heading_error) < 0.6
        target_speed = self._cruise if aligned and not blocked else 0.0
        self.speed += float(np.clip(target_speed - self.speed, -1.0 * dt, 0.5 * dt))
        yaw = self.pose.yaw + self.turn_rate * dt
        self.pose = Pose2D(
            self.pose.x + self.speed * dt * np.cos(yaw),
            self.pose.y + self.speed * dt * np.sin(yaw),
            float(wrap_angle(yaw)),
        )
        self._integrate_odometry(dt, rng)

    def _integrate_odometry(self, dt: float, rng: np.random.Generator) -> None:
        """Dead reckoning with multiplicative wheel noise, so the odometry frame drifts."""
        cfg = self._config
        v = self.speed * (1.0 + cfg.odom_speed_noise * rng.standard_normal())
        w = self.turn_rate * (1.0 + cfg.odom_yaw_noise * rng.standard_normal())
        yaw = self.odom.yaw + w * dt
        self.odom = Pose2D(
            self.odom.x + v * dt * np.cos(yaw),
            self.odom.y + v * dt * np.sin(yaw),
            float(wrap_angle(yaw)),
        )


def _next_goal(
    world: World, rng: np.random.Generator, xy: np.ndarray, clearance: float
) -> np.ndarray:
    """A free point reachable in a straight line; stay put if none turns up quickly."""
    for _ in range(20):
        goal = free_point(world, rng, clearance)
        if segment_is_clear(world, xy, goal, clearance):
            return goal
    return xy


def _person_ahead(xy: np.ndarray, yaw: float, people_xy: np.ndarray, distance: float) -> bool:
    if len(people_xy) == 0:
        return False
    rel = people_xy - xy  # (P, 2)
    ahead = rel @ np.array([np.cos(yaw), np.sin(yaw)])
    return bool(np.any((np.linalg.norm(rel, axis=1) < distance) & (ahead > 0)))
