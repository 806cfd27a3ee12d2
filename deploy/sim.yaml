# Overrides for `rangeteach sim --config deploy/sim.yaml`; every default lives in
# common/sim/cli.py (SimConfig) and common/sim/scenarios.py (the presets).
preset: jrdb-like
sequences: 4
seconds: 60
seed: 7
out: out/sim
preset_overrides:
  people_max: 25
  faults:
    time_offset_s: 0.0
