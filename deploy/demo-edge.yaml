# edge-agent for `make demo`: the simulated jrdb-like robot at three times real time, a new
# place and crowd every 10 s, so that a round's keyframes come from many places within a
# minute. Defaults: edge/config.py (EdgeConfig).
source:
  kind: sim
  preset: jrdb-like
  seed: 7
  speed: 3.0
  sequence_seconds: 10.0
keyframe_hz: 3.3
stats_interval_s: 20.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]   # the demo passes --connect to the trainer's port
