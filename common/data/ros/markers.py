"""One ``visualization_msgs/Marker`` of either distribution, every field filled.

Jazzy's Marker grew texture and mesh-file fields that Humble's lacks; a message class
wants all its fields, so the builder fills those this distro's Marker has.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from common.data.ros.messages import RosTypes

ARROW, CYLINDER, TEXT_VIEW_FACING = 0, 3, 9  # visualization_msgs/Marker types
ADD, DELETEALL = 0, 3  # visualization_msgs/Marker actions
Rgba = tuple[float, float, float, float]


def marker(
    types: RosTypes,
    hdr: Any,
    *,
    namespace: str,
    marker_id: int,
    kind: int,
    action: int,
    pose: Any,
    scale: tuple[float, float, float],
    color: Rgba,
    points: Sequence[tuple[float, float, float]] = (),
    text: str = "",
) -> Any:
    """A Marker in ``hdr``'s frame and stamp, with no lifetime (until the next DELETEALL)."""
    cls = types.cls
    point = cls("geometry_msgs/msg/Point")
    r, g, b, a = color
    fields: dict[str, Any] = {
        "header": hdr,
        "ns": namespace,
        "id": marker_id,
        "type": kind,
        "action": action,
        "pose": pose,
        "scale": cls("geometry_msgs/msg/Vector3")(x=scale[0], y=scale[1], z=scale[2]),
        "color": cls("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a),
        "lifetime": cls("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
        "frame_locked": False,
        "points": [point(x=float(x), y=float(y), z=float(z)) for x, y, z in points],
        "colors": [],
        "text": text,
        "mesh_resource": "",
        "mesh_use_embedded_materials": False,
    }
    newer_fields: dict[str, Callable[[], Any]] = {
        "texture_resource": str,
        "texture": lambda: cls("sensor_msgs/msg/CompressedImage")(
            header=hdr, format="", data=np.zeros(0, dtype=np.uint8)
        ),
        "uv_coordinates": list,
        "mesh_file": lambda: cls("visualization_msgs/msg/MeshFile")(
            filename="", data=np.zeros(0, dtype=np.uint8)
        ),
    }
    marker_cls = cls("visualization_msgs/msg/Marker")
    wanted = set(marker_cls.__dataclass_fields__)
    fields.update({name: make() for name, make in newer_fields.items() if name in wanted})
    return marker_cls(**fields)
