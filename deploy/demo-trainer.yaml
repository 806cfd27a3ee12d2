# trainer-service for `make demo`: two short rounds that fit in a few minutes on a 2-core
# CPU next to the edge. Defaults: trainer/service_config.py, trainer/rounds.py.
rounds:
  min_new_frames: 800
  window_frames: 1600       # round 2 fine-tunes round 1's version on everything so far
  passes: 2
  max_steps: 250
  lr: 1.0e-3                # decaying to lr_final over the passes: short rounds need the
  lr_final: 1.0e-5          # release's fine-tuning step, not the endless stream's 5e-5
  cutouts_per_scan: 16
  min_val_frames: 40
  max_val_frames: 120       # validating candidate and active takes ~10 s at this size
stats_interval_s: 20.0
announce_interval_s: 1.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5   # the demo passes --listen on a free port
