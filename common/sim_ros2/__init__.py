"""The simulated robot on a ROS 2 graph: its drivers' topics over rmw_zenoh (``robot.py``)."""
