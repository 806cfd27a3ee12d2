"""The simulated robot: world, people, LiDAR, camera + image detector, scenarios.

A deterministic world that produces what a robot records (scans, camera boxes,
odometry) plus what a real robot never has (ground truth), with the failure cases of
the paper: occlusion, people merging with the background, sparse far points, leg-like
furniture, calibration and synchronisation errors.
"""
