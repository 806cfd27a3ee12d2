# Overrides for `edge-agent --config deploy/edge.yaml`; every default lives in
# edge/config.py (EdgeConfig). Environment variables override this file
# (RANGETEACH_EDGE_ROBOT=r2, RANGETEACH_EDGE_SOURCE__SPEED=2), flags override both.
robot: robot0
channel: jrdb-like
source:
  kind: sim            # sim | replay (then: replay: [files...])
  preset: jrdb-like
  seed: 0
  speed: 1.0
  seconds: null        # the simulated robot runs until stopped
keyframe_hz: 2.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]            # the trainer listens on 7447; the edge connects to it
  connect: [tcp/127.0.0.1:7447]
cache_dir: var/edge/models
keep_versions: 3
trusted_keys: [var/keys/trainer.pub]   # the trainer's public signing key
initial_model: null                    # e.g. models/drow3-drow-like, used only if nothing is cached
precision: auto
log:
  directory: var/edge/logs
  max_bytes: 268435456
  max_seconds: 600
outbox_size: 256
ack_timeout_s: 5.0
