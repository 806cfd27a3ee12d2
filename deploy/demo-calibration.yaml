# The demo robot's panorama, which no CameraInfo can describe (SPEC section 9): the edge's
# calibration for its `pano` camera. The LiDAR's mounting height comes from /tf_static.
cameras:
  - name: pano
    model: cylindrical
    width: 3760
    height: 480
    rate_hz: 15.0
    f: 485.78
    cy: 210.0
    T_camera_lidar:
      - [0.9996573249755573, -0.02617694830787315, 0.0, 0.0]
      - [0.02617694830787315, 0.9996573249755573, 0.0, 0.0]
      - [0.0, 0.0, 1.0, -0.5]
      - [0.0, 0.0, 0.0, 1.0]
