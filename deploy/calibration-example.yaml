# A robot's calibration for `ros2.calibration` (edge) and the bag readers: it wins over
# CameraInfo and /tf_static. `cameras` are whole camera models (the Rig schema of
# common/data/sensors.py: pinhole, fisheye or cylindrical); `extrinsics` only the
# T_camera_lidar (4x4 rows, scan frame -> camera frame) of a camera whose intrinsics come
# from its CameraInfo.
cameras:
  # JRDB's stitched panorama (SPEC section 9, the jrdb-like preset's `pano`): no
  # CameraInfo can describe it.
  - name: stitched
    model: cylindrical
    width: 3760
    height: 480
    rate_hz: 15.0
    f: 485.78
    cy: 210.0
    T_camera_lidar:     # laser z = -0.5 m below the panorama's centre, turned by pi/120
      - [0.9996573, -0.0261769, 0.0, 0.0]
      - [0.0261769, 0.9996573, 0.0, 0.0]
      - [0.0, 0.0, 1.0, -0.5]
      - [0.0, 0.0, 0.0, 1.0]
extrinsics:
  # A pinhole camera 0.45 m above the scan, looking forward: laser (x fwd, y left, z up)
  # into the optical frame (x right, y down, z forward).
  front:
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 0.45]
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
