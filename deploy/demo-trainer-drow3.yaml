# trainer-service for the demo with DROW3 on the edge (`rangeteach demo --config
# deploy/demo-drow3.yaml`), the demo before the student. The demo measures the machine and sizes the rounds to
# its time budget (demo/budget.py): min_new_frames, window_frames, passes, max_steps and
# the validation frames arrive as RANGETEACH_TRAINER_ROUNDS__* environment overrides,
# logged with the resolved config. Defaults: trainer/service_config.py, trainer/rounds.py.
rounds:
  # Measured on held-out places (`python -m bench.round_recipe --lr L --loss K
  # [--no-mixup]`; DROW3 from the shipped model, rounds of 85 updates on 380 keyframes,
  # 2-core AMD EPYC, AVX2): BCE + mixup at lr 3e-4 decaying to 1e-5 gains +2.4 AP0.5 in
  # one round and +8.0 in two; lr 1e-4 +0.7, lr 1e-3 -0.7, BCE without mixup -2.1. The
  # paper's partially Huberised loss with mixup lost 1.5 (lr 1e-4) to 7.4 (lr 1e-3) in a
  # round of 47 updates: a new LiDAR's people are ones the shipped model scores low, and
  # that loss bounds exactly their gradient.
  lr: 3.0e-4
  lr_final: 1.0e-5          # decaying over the round's passes
  loss: bce
  mixup: true
  cutouts_per_scan: 16
  # The newest fifth of each window validates, thinned to the plan's frames; the second
  # (two places) before it trains nothing, so the gate judges places the candidate never
  # saw, and its bootstrap resamples places. demo/budget.py sizes windows for these values.
  gate:
    holdout_fraction: 0.2
    guard_s: 1.0
    block_s: 0.5
  # A round of 20-40 updates (what fits here) is refused as unsure about half the time;
  # the next round trains on from it (trainer/carry.py), and with that the demo's second
  # round published in most runs (README).
  carry_rounds: 2
stats_interval_s: 20.0
announce_interval_s: 1.0
progress_interval_s: 2.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5   # the demo passes --listen on a free port
# The simulated robot's ground truth, from `rangeteach sim serve --truth-robot` on its own
# key (never through the edge): the gate validates on it (trainer/sim_truth.py).
sim_truth: true
