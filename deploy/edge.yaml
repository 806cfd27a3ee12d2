# Overrides for `edge-agent --config deploy/edge.yaml`; every default lives in
# edge/config.py (EdgeConfig). Environment variables override this file
# (RANGETEACH_EDGE_ROBOT=r2, RANGETEACH_EDGE_SOURCE__SPEED=2), flags override both.
robot: robot0
channel: jrdb-like
source:
  kind: sim            # sim | replay (then: replay: [files...]) | rosbag | ros2 (deploy/edge-ros2.yaml)
  preset: jrdb-like
  seed: 0
  speed: 1.0
  seconds: null        # the simulated robot runs until stopped
keyframe_hz: 2.0
keyframe_history: null # earlier scans each keyframe carries; null: the running model's num_scans - 1
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]            # the trainer listens on 7447; the edge connects to it
  connect: [tcp/127.0.0.1:7447]
cache_dir: var/edge/models
keep_versions: 3
trusted_keys: [var/keys/trainer.pub]   # the trainer's public signing key
signing_key: null                      # this robot's key (edge-agent --generate-key DIR): signs keyframes and events
initial_model: null                    # e.g. models/drow3-drow-like, used only if nothing is cached
precision: auto                        # fp32, bf16, onnx, onnx-int8 (a directory quantised with models export-onnx --int8)
int8_calibration_scans: 32             # onnx-int8: a channel version is quantised here on this many of the LiDAR's latest scans
detector_duty: 1.0                     # the detector's busy share of its loop; 0.5 leaves half a core to the robot
log:
  directory: var/edge/logs
  max_bytes: 268435456
  max_seconds: 600
  retention:                   # finished segments, oldest first, never the one being written
    max_bytes: 8589934592      # 8 GiB
    max_age_s: 1209600         # 14 days
# Keyframes wait for the trainer's ack on disk, at most outbox_size of them (the oldest make
# room), and what a restart finds there is sent first; outbox_dir (unset: CACHE_DIR/outbox)
# moves them.
outbox_size: 256
ack_timeout_s: 5.0                      # the first resend; each next one waits twice as long,
resend_max_s: 60.0                      # up to this; a trainer that appears gets them all at once
# A version a round published first runs in shadow beside the running one, then is
# watched once it takes over; an operator's rollback or pin runs at once (README, "Probation
# on the robot"). These are the defaults, for a robot detecting 3-20 scans/s.
probation:
  enabled: true
  every_k: 3               # the shadow runs on 1 in 3 scans that came with camera boxes...
  cpu_share: 0.3           # ...while it has used at most 30 % of the detector thread's time
  min_scans: 100           # decide once after 100 shadow scans...
  min_people: 200          # ...with 200 pseudo-labelled people in the cameras' views
  min_blocks: 5            # ...over 5 stretches of 10 s (places: the bootstrap resamples them)
  block_s: 10.0
  max_scans: 2000          # fewer people than that in 2000 shadow scans: refused
  radius: 0.5              # AP0.5, as the trainer's gate
  tolerance: 0.02          # takes over if AP(new) - AP(running) >= -0.02...
  margin: 0.05             # ...and the 90 % interval's low end >= -0.05
  confidence: 0.9
  resamples: 200
  seed: 0
  watch_scans: 300         # then watched for 300 scans against the version it replaced:
  collapse_score: 0.5      # detections scoring >= 0.5 per scan...
  collapse_rate_ratio: 0.2     # ...below 0.2 x the replaced version's, or
  collapse_top_score_ratio: 0.3  # the mean top score below 0.3 x its: rolled back
# People tracks on every detected scan, after its detections are out (README, "Tracks"):
# on rt/robots/{robot}/tracks, as ROS 2 people_msgs/People + track markers when the ROS 2
# outputs are on, and on /tracks in the log. These are the defaults.
tracking:
  enabled: true
  tracker:
    min_score: 0.5           # detections scored below are not tracked
    measurement_std_m: 0.12  # a detection's position error, per axis
    acceleration_psd: 2.0    # m^2/s^3, white acceleration: how fast people turn
    birth_velocity_std: 1.5  # m/s, a new track's velocity spread
    gate_chi2: 9.21          # Mahalanobis gate (99 % of chi-square with 2 dof)...
    max_distance_m: 1.0      # ...and never farther than this
    confirm_hits: 3          # born after 3 hits...
    confirm_window: 5        # ...in its first 5 scans
    max_miss_s: 1.0          # deleted 1 s of sensor time after its last detection
    score_smoothing: 0.5
    max_tracks: 256
  static:                    # a static false positive: a track that stayed...
    still_radius_m: 0.3      # ...within 0.3 m of one spot...
    min_still_s: 8.0         # ...for 8 s...
    min_views: 15            # ...lay in 15 scans in a camera's view (with its boxes)...
    box_min_score: 0.5       # ...and no box scored >= 0.5...
    box_margin_px: 10.0      # ...widened by 10 px...
    box_height_ratio: 2.0    # ...and about as tall (x/÷ 2) as a person there ever held it
  suppress_static: false     # true: flagged tracks left out of ROS 2 and the log

# Prometheus metrics (rangeteach_edge_*) on http://HOST:PORT/metrics and a health check on
# /healthz (200 ok, or 503 with the reasons: a worker thread died, the source is exhausted,
# the detector loop stopped turning for stuck_after_s). Off by default (null: a library
# default must not take a port; several agents may share a host); here on loopback, since
# the endpoint is unauthenticated: a scraper on the robot, or a port opened on purpose
# (0.0.0.0:9464 on a closed network). README "Metrics, health and fleet status".
metrics:
  listen: "127.0.0.1:9464"
  stuck_after_s: 60.0
