"""The data: frames in memory and on disk, and the sensors that made them.

Frame types, sensors and their calibration, geometry, the MCAP layer, the dataset layout,
rotating run logs and scan-box pairing. Imports only the helpers at the top of ``common``.
"""
