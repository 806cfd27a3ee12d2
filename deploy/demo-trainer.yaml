# trainer-service for `make demo`: short rounds so that two fit in a few minutes on a
# 2-core CPU next to the edge. Defaults: trainer/service_config.py, trainer/rounds.py.
rounds:
  min_new_frames: 400
  max_steps: 200
  lr: 5.0e-4
  cutouts_per_scan: 16
  min_val_frames: 40
  max_val_frames: 120    # validating candidate and active takes ~10 s at this size
stats_interval_s: 20.0
announce_interval_s: 1.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5   # the demo passes --listen on a free port
