"""The edge's settings for the simulated ROS 2 robot (``common.sim_ros2``) of the tests."""

from __future__ import annotations

import zenoh

from common.data.sensors import FisheyeCamera, PinholeCamera
from common.sim.scenarios import Preset
from common.sim_ros2.robot import camera_info_topic, detections_topic
from common.wire import bus
from common.wire.bus import ZenohSettings
from common.wire.rmw_zenoh import with_timestamping
from edge.config import Ros2Camera


def ros2_cameras(preset: Preset, *, with_info: bool = True) -> tuple[Ros2Camera, ...]:
    """The edge's camera settings that match the simulated robot's topics."""
    return tuple(
        Ros2Camera(
            name=c.name,
            detections_topic=detections_topic(c.name),
            camera_info_topic=camera_info_topic(c.name)
            if with_info and isinstance(c, PinholeCamera | FisheyeCamera)
            else None,
        )
        for c in preset.rig.cameras
    )


def robot_session(settings: ZenohSettings) -> zenoh.Session:
    """A session like a ROS 2 robot's: rmw_zenoh's config enables timestamping, which
    latched publishers need."""
    return zenoh.open(with_timestamping(bus.zenoh_config(settings)))
