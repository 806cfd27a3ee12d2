"""Scan in, people out: cutouts, the networks, post-processing, the detector, evaluation.

Also the weights format the networks travel in. Imports ``common.data`` and the helpers at
the top of ``common``; never the wire or the simulator.
"""
