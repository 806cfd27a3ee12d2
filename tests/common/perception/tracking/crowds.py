"""Simulated crowds with known ids for the tracking tests: the simulator's people (its
social-force crowd in one of its places), seen as a detector would, without ray casting."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from common.sim.people import Crowd
from common.sim.scenarios import build_world, preset

NS = 1_000_000_000
RATE_HZ = 15.0


@dataclass(frozen=True)
class CrowdScan:
    stamp_ns: int
    ids: np.ndarray  # (P,) truth
    xy: np.ndarray  # (P, 2) truth, world frame
    detections: np.ndarray  # (D, 2) world frame: noisy people not missed, then clutter
    scores: np.ndarray  # (D,)


def crowd_scans(
    seed: int,
    seconds: float,
    people: int = 25,
    *,
    noise_m: float = 0.05,
    miss_rate: float = 0.1,
    clutter: int = 2,
) -> Iterator[CrowdScan]:
    """A jrdb-like place's crowd at 15 Hz; each person detected with noise or missed, and
    ``clutter`` false positives per scan scattered around the crowd."""
    rng = np.random.default_rng(seed)
    jrdb = preset("jrdb-like")
    world = build_world(jrdb.places[0], rng)
    crowd = Crowd.spawn(world, jrdb.crowd, people, rng)
    robot = np.array([1e3, 1e3])  # far away: nobody avoids it
    for k in range(round(seconds * RATE_HZ)):
        if k:
            crowd.step(1.0 / RATE_HZ, world, rng, robot)
        ids, xy = crowd.centres()
        seen = rng.random(len(ids)) >= miss_rate
        centre, spread = xy.mean(axis=0), xy.std(axis=0) + 1.0
        false = centre + rng.uniform(-2, 2, (clutter, 2)) * spread
        detections = np.concatenate([xy[seen] + rng.normal(0, noise_m, (seen.sum(), 2)), false])
        scores = np.concatenate([rng.uniform(0.6, 1.0, seen.sum()), rng.uniform(0.5, 0.8, clutter)])
        yield CrowdScan(round(k * NS / RATE_HZ), ids, xy, detections, scores)
