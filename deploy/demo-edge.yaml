# edge-agent for `make demo`: the simulated jrdb-like robot at twice real time, so that the
# trainer gets a round's keyframes in about a minute. Defaults: edge/config.py (EdgeConfig).
source:
  kind: sim
  preset: jrdb-like
  seed: 7
  speed: 2.0
  sequence_seconds: 40.0
keyframe_hz: 5.0
stats_interval_s: 20.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]   # the demo passes --connect to the trainer's port
