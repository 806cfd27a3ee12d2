"""People tracks from per-scan detections (``tracker``: Kalman filters in the odometry
frame, ``kalman``; ``motion``: robot motion compensation), the static false-positive flag
(``static``), and tracking metrics (``evaluation``; ``cli``: ``rangeteach eval-tracks``)."""
