# edge-agent for `make demo`: the simulated jrdb-like robot is a process of its own
# (`rangeteach sim serve`, deploy/demo-sim-robot.yaml), and the edge meets it as it meets a
# real ROS 2 robot: its LaserScan and its panorama's Detection2DArray over rmw_zenoh, the
# panorama's calibration from deploy/demo-calibration.yaml (no CameraInfo describes a
# panorama), the LiDAR's height from /tf_static. The demo passes --keyframe-hz as its time
# budget allows (demo/budget.py) and --connect to the trainer, the operator and the robot.
# Defaults: edge/config.py.
source:
  kind: ros2
ros2:
  cameras:
    - name: pano
      detections_topic: pano/detections
  calibration: deploy/demo-calibration.yaml
keyframe_hz: 4.0
# The student (models/student-drow-like, the channel's model) takes 2-10 ms a 1091-beam
# scan on one core, tracks and outputs a few more: the edge detects on every scan of the
# robot's 15 Hz and still leaves the trainer more than a core, so it never rests.
# (DROW3 takes a second a scan on a CPU without bf16 units and rests half the time here:
# deploy/demo-edge-drow3.yaml.)
detector_duty: 1.0
stats_interval_s: 20.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]   # the demo passes --connect to the trainer's port
# Probation sized so that a published version is decided within the demo: the panorama
# camera has boxes with nearly every scan and 5-7 pseudo-labelled people in view, so it
# decides after 20-23 shadow scans, one beside each detection: a few seconds with the
# student; the demo waits for it as long as its plan allows (demo/budget.py, PROBATION_S).
probation:
  enabled: true
  every_k: 1               # every scan with boxes...
  cpu_share: 0.6           # ...as long as the shadow took at most 0.6 of the thread's time
  min_scans: 20
  min_people: 100
  min_blocks: 5            # the demo's places last 0.5 s of sensor time
  block_s: 0.5
  max_scans: 200
  radius: 0.5
  tolerance: 0.02
  margin: 0.05
  confidence: 0.9
  resamples: 200
  seed: 0
  watch_scans: 20
  collapse_score: 0.5
  collapse_rate_ratio: 0.2
  collapse_top_score_ratio: 0.3
