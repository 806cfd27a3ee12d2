"""Cameras of a ROS 2 robot: intrinsics from CameraInfo, extrinsics from ``/tf_static``,
and a calibration YAML that wins over both.

``T_camera_lidar`` maps scan-frame points into the camera's frame: for a CameraInfo camera
that is its optical frame (``header.frame_id`` of the CameraInfo, x right, y down, z
forward, as REP-103 and OpenCV agree), found by chaining ``/tf_static`` transforms from the
scan's ``frame_id``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.spatial.transform import Rotation

from common.data.geometry import Transform
from common.data.ros.messages import CAMERA_INFO, TF_MESSAGE, RosTypes, header, stamp_ns
from common.data.sensors import Camera, CameraModel, FisheyeCamera, PinholeCamera, matrix_rows

# CameraInfo distortion models -> how many coefficients OpenCV takes for them.
PLUMB_BOB = "plumb_bob"
RATIONAL_POLYNOMIAL = "rational_polynomial"
EQUIDISTANT = "equidistant"
_OPENCV_LENGTHS = {PLUMB_BOB: (0, 4, 5), RATIONAL_POLYNOMIAL: (8,), EQUIDISTANT: (4,)}


class CalibrationError(ValueError):
    """A camera that cannot be calibrated from what the robot sent or the YAML says."""


# ---------------------------------------------------------------- CameraInfo


@dataclass(frozen=True)
class Intrinsics:
    """What a CameraInfo says about one camera, before the extrinsics are known."""

    stamp_ns: int
    frame_id: str  # the camera's optical frame
    width: int
    height: int
    distortion_model: str
    k: tuple[float, ...]  # (9,) row-major
    d: tuple[float, ...]
    p: tuple[float, ...]  # (12,) row-major


def intrinsics_from_camera_info(msg: Any) -> Intrinsics:
    """A CameraInfo's intrinsics; CalibrationError for one no camera model here can use."""
    intrinsics = Intrinsics(
        stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        width=int(msg.width),
        height=int(msg.height),
        distortion_model=str(msg.distortion_model),
        k=tuple(float(v) for v in _matrix_field(msg, "k")),
        d=tuple(float(v) for v in _matrix_field(msg, "d")),
        p=tuple(float(v) for v in _matrix_field(msg, "p")),
    )
    if intrinsics.width <= 0 or intrinsics.height <= 0:
        raise CalibrationError(f"CameraInfo of {intrinsics.frame_id!r} has no image size")
    if intrinsics.k[0] <= 0 or intrinsics.k[4] <= 0:
        raise CalibrationError(f"CameraInfo of {intrinsics.frame_id!r} is uncalibrated (K = 0)")
    if not np.all(np.isfinite(intrinsics.k + intrinsics.d + intrinsics.p)):
        raise CalibrationError(f"CameraInfo of {intrinsics.frame_id!r} has non-finite values")
    model = intrinsics.distortion_model
    if model not in _OPENCV_LENGTHS and not (model == "" and not intrinsics.d):
        raise CalibrationError(
            f"CameraInfo of {intrinsics.frame_id!r}: distortion model {model!r} is not one of "
            f"{sorted(_OPENCV_LENGTHS)}"
        )
    if model in _OPENCV_LENGTHS and len(intrinsics.d) not in _OPENCV_LENGTHS[model]:
        raise CalibrationError(
            f"CameraInfo of {intrinsics.frame_id!r}: {model} with {len(intrinsics.d)} coefficients"
        )
    return intrinsics


def _matrix_field(msg: Any, name: str) -> Any:
    # ROS 1's CameraInfo spells its matrices D, K, R, P; ROS 2's d, k, r, p.
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def camera_model(
    name: str,
    intrinsics: Intrinsics,
    T_camera_lidar: Transform,
    *,
    rectified: bool = False,
    rate_hz: float = 15.0,
) -> CameraModel:
    """The camera a CameraInfo describes, mounted at ``T_camera_lidar``.

    ``rectified``: the image detector ran on the rectified image, so boxes are in the
    projection matrix P's undistorted pixels, not in the raw image's.
    """
    common = {
        "name": name,
        "width": intrinsics.width,
        "height": intrinsics.height,
        "rate_hz": rate_hz,
        "T_camera_lidar": matrix_rows(T_camera_lidar),
    }
    k, p = intrinsics.k, intrinsics.p
    if rectified:
        return PinholeCamera(fx=p[0], fy=p[5], cx=p[2], cy=p[6], **common)
    if intrinsics.distortion_model == EQUIDISTANT:
        d = intrinsics.d
        return FisheyeCamera(
            fx=k[0], fy=k[4], cx=k[2], cy=k[5], dist=(d[0], d[1], d[2], d[3]), **common
        )
    return PinholeCamera(fx=k[0], fy=k[4], cx=k[2], cy=k[5], dist=intrinsics.d, **common)


def camera_info(
    types: RosTypes, camera: PinholeCamera | FisheyeCamera, stamp: int, frame_id: str
) -> Any:
    """A CameraInfo of one of rangeteach's pinhole or fisheye cameras (raw image)."""
    k = (camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0)
    p = (camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0)
    d: tuple[float, ...]
    if isinstance(camera, FisheyeCamera):
        model, d = EQUIDISTANT, camera.dist
    elif len(camera.dist) in (0, 4, 5):
        model, d = PLUMB_BOB, (*camera.dist, *(0.0,) * (5 - len(camera.dist)))
    elif len(camera.dist) == 8:
        model, d = RATIONAL_POLYNOMIAL, camera.dist
    else:
        raise CalibrationError(
            f"camera {camera.name!r}: CameraInfo holds no {len(camera.dist)}-term model"
        )
    roi = types.cls("sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types.cls(CAMERA_INFO)(
        header=header(types, stamp, frame_id),
        height=camera.height,
        width=camera.width,
        distortion_model=model,
        d=np.array(d, dtype=np.float64),
        k=np.array(k, dtype=np.float64),
        r=np.eye(3).ravel(),
        p=np.array(p, dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


# ---------------------------------------------------------------- /tf_static


@dataclass
class TfTree:
    """The static transforms a robot published: each child frame with its parent."""

    parents: dict[str, tuple[str, Transform]] = field(
        default_factory=dict
    )  # child -> (parent, T_parent_child)

    def add_message(self, msg: Any) -> int:
        """Take every transform of a TFMessage; how many were new or changed."""
        changed = 0
        for stamped in msg.transforms:
            t, q = stamped.transform.translation, stamped.transform.rotation
            values = (t.x, t.y, t.z, q.x, q.y, q.z, q.w)
            if not np.all(np.isfinite(values)) or np.hypot.reduce([q.x, q.y, q.z, q.w]) < 1e-9:
                raise CalibrationError(f"tf {stamped.child_frame_id!r}: not a rigid transform")
            rotation = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            edge = (str(stamped.header.frame_id), Transform(rotation, np.array([t.x, t.y, t.z])))
            child = str(stamped.child_frame_id)
            old = self.parents.get(child)
            if (
                old is None
                or old[0] != edge[0]
                or not np.allclose(old[1].matrix(), edge[1].matrix())
            ):
                changed += 1
            self.parents[child] = edge
        return changed

    def lookup(self, target: str, source: str) -> Transform:
        """T_target_source (``source`` points into ``target``); CalibrationError if unlinked."""
        up_source, up_target = self._chain(source), self._chain(target)
        common = next((frame for frame in up_source if frame in up_target), None)
        if common is None:
            raise CalibrationError(
                f"/tf_static links no chain between {source!r} and {target!r} "
                f"(known frames: {sorted(self._frames())})"
            )
        T_common_source = up_source[common]
        T_common_target = up_target[common]
        return T_common_target.inverse().compose(T_common_source)

    def _chain(self, frame: str) -> dict[str, Transform]:
        """Every ancestor of ``frame`` (itself included) -> T_ancestor_frame."""
        chain = {frame: Transform.identity()}
        current, T = frame, Transform.identity()
        while current in self.parents and len(chain) <= len(self.parents):
            parent, T_parent_current = self.parents[current]
            T = T_parent_current.compose(T)
            if parent in chain:
                break  # a loop in a broken tree: stop climbing
            chain[parent] = T
            current = parent
        return chain

    def _frames(self) -> set[str]:
        return set(self.parents) | {parent for parent, _ in self.parents.values()}


def tf_message(
    types: RosTypes, stamp: int, transforms: Iterable[tuple[str, str, Transform]]
) -> Any:
    """A TFMessage of (parent, child, T_parent_child) transforms."""
    cls = types.cls
    stamped = []
    for parent, child, T in transforms:
        x, y, z, w = Rotation.from_matrix(T.rotation).as_quat()
        stamped.append(
            cls("geometry_msgs/msg/TransformStamped")(
                header=header(types, stamp, parent),
                child_frame_id=child,
                transform=cls("geometry_msgs/msg/Transform")(
                    translation=cls("geometry_msgs/msg/Vector3")(
                        x=float(T.translation[0]),
                        y=float(T.translation[1]),
                        z=float(T.translation[2]),
                    ),
                    rotation=cls("geometry_msgs/msg/Quaternion")(
                        x=float(x), y=float(y), z=float(z), w=float(w)
                    ),
                ),
            )
        )
    return cls(TF_MESSAGE)(transforms=stamped)


# ---------------------------------------------------------------- the calibration YAML


class CalibrationFile(BaseModel):
    """A robot's calibration YAML: whole cameras, or only the extrinsics of CameraInfo cameras.

    ``cameras`` are complete models (the ``Rig`` schema: pinhole, fisheye or the JRDB-style
    cylindrical panorama) and replace whatever CameraInfo and ``/tf_static`` say;
    ``extrinsics`` gives ``T_camera_lidar`` (4x4 rows) of a camera whose intrinsics still
    come from its CameraInfo.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    cameras: tuple[Camera, ...] = ()
    extrinsics: dict[str, tuple[tuple[float, ...], ...]] = Field(default_factory=dict)

    def camera(self, name: str) -> CameraModel | None:
        return next((c for c in self.cameras if c.name == name), None)

    def extrinsic(self, name: str) -> Transform | None:
        rows = self.extrinsics.get(name)
        return None if rows is None else Transform.from_matrix(np.array(rows, dtype=float))


def load_calibration(path: Path) -> CalibrationFile:
    """Read and validate a calibration YAML (CalibrationError names the file and the problem)."""
    try:
        raw = yaml.safe_load(path.read_text()) or {}
        calibration = CalibrationFile.model_validate(raw)
    except (OSError, yaml.YAMLError, ValidationError) as err:
        raise CalibrationError(f"calibration {path}: {err}") from err
    for name, rows in calibration.extrinsics.items():
        _check_rigid(name, rows)
    return calibration


def _check_rigid(name: str, rows: tuple[tuple[float, ...], ...]) -> None:
    # The camera models check their own T_camera_lidar; reuse that check for bare extrinsics.
    try:
        PinholeCamera(name="check", width=1, height=1, fx=1, fy=1, cx=0, cy=0, T_camera_lidar=rows)
    except ValidationError as err:
        raise CalibrationError(f"extrinsics of {name!r}: {err.errors()[0]['msg']}") from err
