# trainer-service for `make demo`. The demo measures the machine and sizes the rounds to
# its time budget (demo/budget.py): min_new_frames, window_frames, passes, max_steps and
# the validation frames arrive as RANGETEACH_TRAINER_ROUNDS__* environment overrides,
# logged with the resolved config. Defaults: trainer/service_config.py, trainer/rounds.py.
rounds:
  lr: 1.0e-3                # decaying to lr_final over the passes: short rounds need the
  lr_final: 1.0e-5          # release's fine-tuning step, not the endless stream's 5e-5
  cutouts_per_scan: 16
  # BCE, not the paper's partially Huberised loss: a new LiDAR's people are ones the
  # shipped model scores low, and the Huberised loss bounds exactly their gradient (one
  # 93-update round: BCE + mixup 21.5 -> 24.0 held-out AP0.5, Huberised + mixup -> 14.3).
  loss: bce
  mixup: true
stats_interval_s: 20.0
announce_interval_s: 1.0
progress_interval_s: 2.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5   # the demo passes --listen on a free port
