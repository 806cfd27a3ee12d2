# edge-agent for `make demo`: the simulated jrdb-like robot, a new place and crowd every
# second of sensor time, so that a round's few hundred keyframes come from seventy places
# or more and its validation frames from fifteen or more (a place's frames are alike). The demo passes --speed and
# --keyframe-hz as its time budget allows (demo/budget.py). Defaults: edge/config.py.
source:
  kind: sim
  preset: jrdb-like
  seed: 7
  speed: 3.0
  sequence_seconds: 1.0
keyframe_hz: 4.0
stats_interval_s: 20.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]   # the demo passes --connect to the trainer's port
