# trainer-service for `make demo`. The demo measures the machine and sizes the rounds to
# its time budget (demo/budget.py): min_new_frames, window_frames, passes, max_steps and
# the validation frames arrive as RANGETEACH_TRAINER_ROUNDS__* environment overrides,
# logged with the resolved config. Defaults: trainer/service_config.py, trainer/rounds.py.
rounds:
  # The channel is the shipped student (models/student-drow-like), which the edge runs on
  # every scan. Measured on held-out places (`python -m bench.round_recipe --init
  # models/student-drow-like/model --cutouts-per-scan 0 --lr L --steps S`, two rounds on
  # 380 keyframes each, 2-core AMD EPYC, AVX2): the metric-context student, from 23.1
  # AP0.5, lr 1e-3 over 144 updates 33.9 after one round and 33.4 after two; with
  # --freeze-batchnorm 31.6 / 34.9, no better, so here (ten new places a round) its batch
  # norms adapt. The beam-offset student before it, from 20.4: lr 1e-3 +6.3 / +12.3; lr
  # 3e-3 +6.4 / +11.8; lr 3e-4 over 85 updates +4.2 / +7.6; the loss on a balanced 16 beams
  # per scan (DROW3's CPU recipe) +6.5 / +5.2. A whole scan costs the student the same for
  # every beam, so all learn. DROW3's recipe: deploy/demo-trainer-drow3.yaml.
  lr: 1.0e-3
  lr_final: 1.0e-5          # decaying over the round's passes
  loss: bce
  mixup: true
  cutouts_per_scan: null    # every beam of every scan in the loss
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
