"""What the edge agent and the trainer share, in rooms: data, perception, wire, sim.

``data``: frames and the sensors that made them, in memory and on disk. ``perception``:
scan in, people out. ``wire``: what travels over Zenoh. ``sim``: the simulated robot.
``cli.py`` builds the ``rangeteach`` command; ``config``, ``atomicfile``, ``shutdown``,
``figures`` and ``names`` are small helpers any room may use. The layers between them are
import contracts (pyproject.toml; README, "Architecture").
"""
