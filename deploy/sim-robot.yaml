# `rangeteach sim serve --config deploy/sim-robot.yaml`: the simulated robot as a ROS 2
# robot over rmw_zenoh. Every default lives in common/sim_ros2/cli.py (SimServeConfig);
# RANGETEACH_SIM_ROBOT_* variables and flags override this file.
preset: jrdb-like         # its panorama has no CameraInfo: the edge needs a calibration YAML
preset_overrides: {}
seed: 0
speed: 1.0                # x real time; the stamps are the simulator's clock
seconds: null             # null: until stopped
sequence_seconds: 60.0    # a new place and crowd every minute of sensor time
distro: jazzy             # humble | jazzy: the key format
domain_id: 0              # ROS_DOMAIN_ID
namespace: ""
publish_tf: true
truth_robot: null         # e.g. robot0: ground truth on rt/sim/robot0/truth for the trainer
zenoh:
  mode: peer
  listen: [tcp/127.0.0.1:7447]   # where the robot's router would be; the edge connects here
  multicast_scouting: false      # as rmw_zenoh's sessions: it meets only whom it is told to
