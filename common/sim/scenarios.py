"""Presets: a robot (rig, scanners, noise), the places it drives in, its crowd and detector.

``drow-like`` mimics the DROW dataset (one SICK S300 at 37 cm in hospital corridors, a
narrow forward camera); ``jrdb-like`` the JackRabbot dataset (two merged SICK scanners,
a stitched 360-degree panorama, halls, cafes and plazas); ``budget-robot`` a cheap
platform (noisy triangulation scanner starting at 0 rad, one 90-degree pinhole).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.data.sensors import CylindricalCamera, LidarSpec, PinholeCamera, Rig, mount_camera
from common.sim.camera import DetectorModel
from common.sim.lidar import ScannerMount, ScannerNoise
from common.sim.people import CrowdConfig
from common.sim.robot import RobotConfig
from common.sim.world import World, cafe, hospital_corridor, indoor_hall, outdoor_plaza

PresetName = Literal["drow-like", "jrdb-like", "budget-robot"]
PRESET_NAMES: tuple[PresetName, ...] = ("drow-like", "jrdb-like", "budget-robot")
Place = Literal["hospital_corridor", "indoor_hall", "cafe", "outdoor_plaza"]


class Faults(BaseModel):
    """Errors to inject: the camera is not where the calibration says, nor when.

    The boxes are rendered with the true extrinsics, T_camera_lidar_reported composed
    with the error; the dataset records only the reported calibration. The camera's
    stamps are its true capture times plus ``time_offset_s``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    calib_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    calib_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_offset_s: float = Field(default=0.0, ge=-1.0, le=1.0)


class Preset(BaseModel):
    """Everything that defines a simulated robot in its environment."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    rig: Rig
    scanners: tuple[ScannerMount, ...] = Field(min_length=1)
    noise: ScannerNoise
    places: tuple[Place, ...] = Field(min_length=1)
    people_min: int = Field(ge=0)
    people_max: int = Field(ge=0, le=60)
    crowd: CrowdConfig = CrowdConfig()
    detector: DetectorModel = DetectorModel()
    robot: RobotConfig = RobotConfig()
    faults: Faults = Faults()
    camera_lead_s: tuple[float, float] = Field(
        default=(0.0, 0.03),
        description="range of how long each camera exposes before the scan, drawn per sequence",
    )

    @model_validator(mode="after")
    def _ranges(self) -> Preset:
        if self.people_max < self.people_min:
            raise ValueError(f"people_max ({self.people_max}) < people_min ({self.people_min})")
        lo, hi = self.camera_lead_s
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"camera_lead_s must be 0 <= low <= high <= 1 s, got {lo}, {hi}")
        return self


def build_world(place: Place, rng: np.random.Generator) -> World:
    match place:
        case "hospital_corridor":
            return hospital_corridor(rng)
        case "indoor_hall":
            return indoor_hall(rng)
        case "cafe":
            return cafe(rng)
        case "outdoor_plaza":
            return outdoor_plaza(rng)


def _single_scanner(spec: LidarSpec) -> tuple[ScannerMount, ...]:
    return (
        ScannerMount(
            name="main",
            angle_min=spec.angle_min,
            angle_max=spec.angle_max,
            angle_increment=spec.angle_increment,
            range_max=spec.range_max,
        ),
    )


def drow_like() -> Preset:
    lidar = LidarSpec(
        frame_id="laser",
        beams=450,
        angle_min=np.radians(-112.25),
        angle_increment=np.radians(0.5),
        range_min=0.05,
        range_max=29.5,
        mounting_height=0.37,
        rate_hz=15.0,
    )
    # A narrow (about 60 degrees) forward camera, pitched slightly down.
    camera = PinholeCamera(
        name="front",
        width=640,
        height=480,
        fx=554.0,
        fy=554.0,
        cx=321.5,
        cy=238.0,
        dist=(-0.08, 0.02, 0.0005, -0.0003, 0.0),
        rate_hz=15.0,
        T_camera_lidar=mount_camera(0.08, 0.0, 0.58, pitch=np.radians(6.0), optical=True),
    )
    return Preset(
        name="drow-like",
        rig=Rig(lidar=lidar, cameras=(camera,)),
        scanners=_single_scanner(lidar),
        noise=ScannerNoise(range_std=0.015, dropout=0.002, mixed_pixel_prob=0.3, no_return="inf"),
        places=("hospital_corridor",),
        people_min=0,
        people_max=12,
        robot=RobotConfig(stationary_fraction=0.2, speed_min=0.2, speed_max=0.7),
    )


def jrdb_like() -> Preset:
    beams = 1091
    increment = 2.0 * np.pi / beams
    lidar = LidarSpec(
        frame_id="laser",
        beams=beams,
        angle_min=-np.pi,
        angle_increment=increment,
        range_min=0.05,
        range_max=29.5,
        mounting_height=0.45,
        rate_hz=15.0,
    )
    # SPEC 9: the scan lies 0.5 m below the panorama's centre, rotated pi/120 about z.
    panorama = CylindricalCamera(
        name="pano",
        width=3760,
        height=480,
        f=485.78,
        cy=0.4375 * 480,
        rate_hz=15.0,
        T_camera_lidar=mount_camera(0.0, 0.0, 0.5, yaw=-np.pi / 120, optical=False),
    )
    half_fov = np.radians(97.0)
    scanners = tuple(
        ScannerMount(
            name=name,
            x=x,
            yaw=yaw,
            angle_min=-half_fov,
            angle_max=half_fov,
            angle_increment=increment,
            range_max=29.5,
        )
        for name, x, yaw in (("front", 0.28, 0.0), ("rear", -0.28, np.pi))
    )
    return Preset(
        name="jrdb-like",
        rig=Rig(lidar=lidar, cameras=(panorama,)),
        scanners=scanners,
        noise=ScannerNoise(range_std=0.012, dropout=0.003, mixed_pixel_prob=0.3, no_return="nan"),
        places=("indoor_hall", "cafe", "outdoor_plaza"),
        people_min=0,
        people_max=25,
        robot=RobotConfig(stationary_fraction=0.4, speed_min=0.3, speed_max=1.0),
        # The real stitched camera is calibrated well, not perfectly.
        faults=Faults(calib_rpy_deg=(0.0, 0.2, 0.3), calib_xyz_m=(0.01, 0.0, 0.0)),
    )


def budget_robot() -> Preset:
    lidar = LidarSpec(
        frame_id="laser",
        beams=400,
        angle_min=0.0,
        angle_increment=2.0 * np.pi / 400,
        range_min=0.15,
        range_max=12.0,
        mounting_height=0.20,
        rate_hz=10.0,
    )
    # A cheap 90-degree webcam with a visible barrel distortion.
    camera = PinholeCamera(
        name="front",
        width=640,
        height=480,
        fx=320.0,
        fy=320.0,
        cx=324.0,
        cy=236.0,
        dist=(-0.22, 0.05, 0.001, 0.001, 0.0),
        rate_hz=15.0,
        T_camera_lidar=mount_camera(0.05, 0.0, 0.45, pitch=np.radians(-4.0), optical=True),
    )
    return Preset(
        name="budget-robot",
        rig=Rig(lidar=lidar, cameras=(camera,)),
        scanners=_single_scanner(lidar),
        noise=ScannerNoise(
            range_std=0.005,
            rel_std_near=0.01,
            rel_std_far=0.025,
            rel_near_limit=3.0,
            dropout=0.03,
            mixed_pixel_prob=0.5,
            no_return="zero",
        ),
        places=("hospital_corridor", "indoor_hall", "cafe"),
        people_min=0,
        people_max=15,
        robot=RobotConfig(stationary_fraction=0.2, speed_min=0.2, speed_max=0.6),
        # USB webcams stamp frames late and nobody calibrated this one carefully.
        faults=Faults(
            calib_rpy_deg=(0.3, 0.5, 0.8), calib_xyz_m=(0.01, 0.01, 0.0), time_offset_s=0.04
        ),
    )


def preset(name: PresetName) -> Preset:
    match name:
        case "drow-like":
            return drow_like()
        case "jrdb-like":
            return jrdb_like()
        case "budget-robot":
            return budget_robot()
