"""The paper's experiments on the simulator: Tables I-IV and V-D of Jia et al. 2021.

A leaf: it uses ``trainer`` and ``common``; nothing imports it, not even the services.
"""
