"""ROS 2 messages without ROS: CDR types, and conversions to and from rangeteach's frames.

``messages``: the message definitions of a ROS 2 distribution (rosbags' stores plus
vision_msgs) and CDR bytes; ``scans``: LaserScan, Detection2DArray and Odometry to and from
``common.data.frame``; ``calibration``: cameras from CameraInfo, ``/tf_static`` and a
calibration YAML; ``detections``: detections as PoseArray, MarkerArray and
Detection3DArray.
"""
