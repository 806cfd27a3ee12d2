# edge-agent on a ROS 2 robot (rmw_zenoh): `edge-agent --config deploy/edge-ros2.yaml`.
# Every default lives in edge/config.py (EdgeConfig, Ros2Config); flags override this file
# (--ros-domain, --ros-namespace, --scan-topic, --camera NAME=DETECTIONS[:CAMERA_INFO], ...).
robot: robot0
channel: site-a
source:
  kind: ros2
  tolerance_s: 0.05          # a scan pairs with each camera's nearest boxes within 50 ms
ros2:
  domain_id: 0               # ROS_DOMAIN_ID
  namespace: ""              # relative topics below resolve inside it (/robot1/scan)
  distro: jazzy              # humble | jazzy: the key format the edge publishes with
  node: rangeteach_edge
  scan_topic: scan           # sensor_msgs/LaserScan
  cameras:
    - name: front
      detections_topic: front/detections      # vision_msgs/Detection2DArray
      camera_info_topic: front/camera_info    # sensor_msgs/CameraInfo (latched)
      rectified: false       # true: the image detector ran on the rectified image
  calibration: null          # e.g. deploy/calibration-example.yaml; wins over CameraInfo and TF
  tf_static_topic: /tf_static
  odometry_topic: null       # e.g. odom (nav_msgs/Odometry)
  person_classes: [person, pedestrian, "0"]
  mounting_height: null      # m; null: from /tf_static (ground_frame -> the scan's frame)
  ground_frame: base_footprint
  scan_rate_hz: 15.0         # the LiDAR's rate when LaserScan.scan_time is 0
  box_wait_s: 0.15           # a scan waits this long at most for its boxes
  startup_timeout_s: 30.0    # no LaserScan by then: edge-agent exits 1 (systemd restarts it)
  queue_size: 256            # messages heard but not yet decoded; beyond, the oldest is dropped
  outputs:
    enabled: auto            # auto: with source kind ros2
    poses_topic: people/poses            # geometry_msgs/PoseArray
    markers_topic: people/markers        # visualization_msgs/MarkerArray
    detections_topic: people/detections  # vision_msgs/Detection3DArray
    min_score: 0.5
    people_topic: people                 # people_msgs/People: the tracks (tracking.enabled)
    track_markers_topic: people/track_markers  # visualization_msgs/MarkerArray: ids, velocity arrows
zenoh:
  mode: peer
  connect: [tcp/localhost:7447, tcp/GPU_BOX:7447]   # the robot's router (rmw_zenohd), the trainer
  multicast_scouting: false
cache_dir: var/edge/models
trusted_keys: [var/keys/trainer.pub]
signing_key: null                      # this robot's key (edge-agent --generate-key DIR): signs keyframes and events
initial_model: models/drow3-drow-like/model
log:
  directory: var/edge/logs
