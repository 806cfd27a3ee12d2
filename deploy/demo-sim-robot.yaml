# The simulated robot of `make demo`, a process of its own (`rangeteach sim serve`): the
# jrdb-like robot publishing a ROS 2 robot's topics over rmw_zenoh, a new place and crowd
# every half second of sensor time, so that a round's two hundred keyframes come from a
# hundred places and its validation frames from fifteen or more (a place's frames are
# alike, and the gate's bootstrap resamples places). At real time, as a robot runs: the
# demo passes --speed 1 (demo/budget.py), --listen and --truth-robot. Defaults:
# common/sim_ros2/cli.py.
preset: jrdb-like
seed: 7
speed: 1.0
sequence_seconds: 0.5
distro: jazzy
domain_id: 0
zenoh:
  config_file: deploy/zenoh-peer-loopback.json5
