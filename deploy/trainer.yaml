# Overrides for `trainer-service --config deploy/trainer.yaml`; every default lives in
# trainer/service_config.py (TrainerServiceConfig) and trainer/rounds.py (RoundConfig).
# Environment variables override this file (RANGETEACH_TRAINER_DEVICE=cuda,
# RANGETEACH_TRAINER_ROUNDS__MAX_STEPS=200), flags override both.
name: trainer                          # unique in the fleet: its tokens, status key and TLS certificate
channels: [jrdb-like]                  # this trainer's own: a channel another live trainer serves is refused
channel_robots: {}                     # channel -> [robots]; a channel not listed takes all of its LiDAR
data_dir: var/trainer                  # registry/, spool/, logs/, rounds/
signing_key: var/keys/trainer.key      # create with: trainer-service --generate-key var/keys
trusted_keys: []                       # older trainer public keys (a key rotation's old one)
key_rotations: []                      # trainer-service --rotate-key OLD.key NEW.pub OUT files, oldest first
operator_keys: []                      # operators' .pub (rangeteach models new-key); none: no registry changes
robot_keys: {}                         # robot -> its .pub (edge-agent --generate-key): it signs keyframes and events
unsigned_robots: []                    # robots the TLS router vouches for (bare messages count); '*': any
truth_robots: []                       # simulated robots whose keyframes' ground truth is used
max_frame_bytes: 4194304               # a bigger keyframe is dropped
max_frames_per_s: 30                   # per robot on average (bursts of frame_burst); more are dropped, resent
frame_burst: 512
request_max_age_s: 60                  # a signed registry change is refused after this (either way)
announce_ttl_s: 300                    # edges ignore an announcement this long after it was signed
init_model: models/drow3-drow-like/model   # version 1 of a channel that has none
channel_init_model: {}                 # channel -> its own version 1, e.g. {site-a-student: models/student-drow-like/model}
channel_teacher: {}                    # student channel -> the channel it distils, e.g. {site-a-student: site-a}
device: auto                           # CUDA when present
retention:                             # applied every interval_s; oldest first, never a file being written
  spool: {max_bytes: 107374182400, max_age_s: 7776000}   # 100 GiB, 90 days (rounds train on the newest)
  logs: {max_bytes: 10737418240, max_age_s: 2592000}     # 10 GiB, 30 days
  keep_versions: 50                    # per channel, and always the active, pinned, staged and last known good
  interval_s: 600
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5   # listens on tcp/127.0.0.1:7447
rounds:
  min_new_frames: 600                  # a round after this many new keyframes ...
  max_interval_s: 600                  # ... or this long, given min_frames new ones
  min_frames: 100
  window_frames: 5000                  # newest keyframes trained on
  max_steps: null                      # null: one pass over the window (paper V-D)
  cutouts_per_scan: auto               # DROW3 on CPU: 16 per scan; CUDA: all
  loss: bce                            # huber: the paper's; it learned a new LiDAR slower here (README)
  mixup: true
  freeze_batchnorm: false              # true: batch norms keep the active version's statistics (a student on few places)
  propagate: false                     # true: tracks carry camera-confirmed people out of view (README)
  gate:                                # trainer/gate.py: what validates, what must hold
    holdout_fraction: 0.25             # each robot's newest quarter of the window validates
    guard_s: 30.0                      # and the 30 s of sensor time before it train nothing
    holdout_robots: []                 # robots that only validate (another site)
    min_frames: 20                     # a set with fewer frames or people is left out;
    min_people: 100                    # or blocks (below); with no set left there is no round
    min_blocks: 5
    block_s: 10.0                      # the bootstrap resamples 10-s stretches, not frames
    max_frames: 400                    # per set, thinned evenly over its places
    tolerance: 0.0                     # publish if AP0.5 difference >= -tolerance
    margin: 0.02                       # and the 90% interval's low end >= -margin
    confidence: 0.9
    resamples: 200                     # paired bootstrap over blocks
    # A channel's canary set validates every round too: recorded MCAP datasets with truth
    # or curated boxes, kept with `rangeteach canary add|list|remove --data-dir var/trainer
    # --channel jrdb-like FILE.mcap` in var/trainer/registry/{channel}/canary/.
  carry_rounds: 2                      # a candidate refused as unsure starts the next round (trainer/carry.py)
  distill:                             # a student channel's round (channel_teacher; trainer/distillation.py)
    label_weight: 0.5                  # a labelled beam's target: half the label, half the teacher
    reg_threshold: 0.5                 # the teacher's offsets teach where it is this sure and no label is
  processes: 1                         # >1: the training step as a torchrun DDP job (trainer/round_job.py); CUDA: one GPU each
  threads_per_process: null            # null: the CPU cores shared out between them
rollout:                               # staged rollout (trainer/rollout.py): off while both of the next two are empty
  canary_robots: []                    # robots that run a new version first ...
  canary_fraction: 0.0                 # ... and this share of the channel's robots (at least one, by a hash of the name)
  min_healthy_robot_minutes: 60.0      # canaries' time running it while alive that promotes it to every robot
  halt_failures: 1                     # canaries' refusals or rollbacks of it that halt it (they go back to the active one)
channel_rounds: {}                     # channel -> the rounds fields that differ, e.g. a student channel's
                                       # {site-a-student: {lr: 1.0e-4, mixup: false, freeze_batchnorm: true}}
channel_rollout: {}                    # channel -> its own rollout settings, in place of the above
announce_interval_s: 2.0
owner_query_timeout_s: 3.0             # at start, the wait for other trainers' rt/alive/channels/* tokens
progress_interval_s: 2.0               # RoundProgress on rt/models/{channel}/progress while training
ack_interval_s: 0.2
sim_truth: false                       # true only beside `rangeteach sim serve --truth-robot`: never on a real fleet
metrics:                               # Prometheus rangeteach_trainer_* on /metrics, and /healthz (README "Metrics, health and fleet status")
  listen: "127.0.0.1:9465"             # off by default (null); loopback here: unauthenticated. 9465: beside an edge's 9464
  stuck_after_s: 60.0                  # /healthz is 503 once the ingest has not turned for this long (a hung spool disk)
