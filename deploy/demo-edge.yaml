# edge-agent for `make demo`: the simulated jrdb-like robot, a new place and crowd every
# half second of sensor time, so that a round's two hundred keyframes come from a hundred
# places and its validation frames from fifteen or more (a place's frames are alike, and
# the gate's bootstrap resamples places). The demo passes --speed and --keyframe-hz as its
# time budget allows (demo/budget.py). Defaults: edge/config.py.
source:
  kind: sim
  preset: jrdb-like
  seed: 7
  speed: 3.0
  sequence_seconds: 0.5
keyframe_hz: 4.0
# On a robot the trainer has a GPU box of its own; here both share two cores, and a
# detector that never idles takes one of them whole. Busy half the time, it leaves the
# trainer most of a core (demo/budget.py counts on it) and still detects every scan it takes.
detector_duty: 0.5
stats_interval_s: 20.0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
  listen: [tcp/127.0.0.1:0]   # the demo passes --connect to the trainer's port
# Probation sized so that a published version is decided within the demo: the panorama
# camera has boxes with nearly every scan and 5-7 pseudo-labelled people in view, so it
# decides after 20-23 shadow scans, one beside each detection. Next to a training round on
# the 2-core AMD EPYC the detector takes 0.9-1.4 s a scan there, so a decision takes 1-2
# minutes; the demo waits for it as long as its plan allows (demo/budget.py, PROBATION_S).
probation:
  enabled: true
  every_k: 1               # every scan with boxes...
  cpu_share: 0.6           # ...as long as the shadow took at most 0.6 of the thread's time
  min_scans: 20
  min_people: 100
  min_blocks: 5            # the demo's places last 0.5 s of sensor time
  block_s: 0.5
  max_scans: 200
  radius: 0.5
  tolerance: 0.02
  margin: 0.05
  confidence: 0.9
  resamples: 200
  seed: 0
  watch_scans: 20
  collapse_score: 0.5
  collapse_rate_ratio: 0.2
  collapse_top_score_ratio: 0.3
