"""Per-scan cost of the people tracker on a crowd of 30 (issue 15: <= 1 ms).

    .venv/bin/python -m bench.tracking_speed [--people 30] [--scans 3000]

30 people walk at 0.5-1.5 m/s, turning slowly, around a robot that drives and turns (so
every scan needs the motion compensation); each is detected with 5 cm noise and missed 1 in
10 scans, with 3 false positives per scan. Timed per scan, the stages taking turns scan by
scan so load from other processes hits them alike:
- ``tracker``: ``Tracker.step`` (predict, gate, Hungarian, update, births, deaths);
- ``+ static flag``: the edge's ``StaticFlagger.step`` on the same tracks, with a front
  camera's boxes on every scan (projection into the camera, box tests);
- ``+ message``: building and encoding the ``TracksMsg`` (what ``edge.tracking`` adds).
Each stage is timed twice: wall clock (what a scan waits; other processes' load shows in
its tail) and this thread's CPU time (``time.thread_time``: the work itself, which a busy
shared machine does not inflate). Wall-clock figures live here, never in tests.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.data.frame import CameraBoxes, Frame, Scan
from common.machine import cpu_features
from common.perception.tracking.motion import Pose2D, to_scan
from common.perception.tracking.static import StaticFlagger
from common.perception.tracking.tracker import Tracker
from common.sim.scenarios import budget_robot
from common.wire.messages import TracksMsg

NS = 1_000_000_000
RATE_HZ = 15.0


def crowd(people: int, scans: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, Pose2D]]:
    """Per scan: detections (D, 2) in the scan frame, scores (D,), the LiDAR's pose."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-8, 8, (people, 2))  # odometry frame
    heading = rng.uniform(-np.pi, np.pi, people)
    speed = rng.uniform(0.5, 1.5, people)
    dt = 1.0 / RATE_HZ
    out = []
    for k in range(scans):
        heading += rng.normal(0, 0.05, people)
        xy += dt * speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        xy = np.where(np.abs(xy) > 10, -np.sign(xy) * 10, xy)  # wrap around the room
        pose = Pose2D(0.3 * np.sin(0.05 * k), 0.2 * k * dt, 0.3 * k * dt)
        seen = rng.random(people) > 0.1
        points = np.concatenate(
            [xy[seen] + rng.normal(0, 0.05, (seen.sum(), 2)), rng.uniform(-10, 10, (3, 2))]
        )
        scores = np.concatenate([rng.uniform(0.6, 1.0, seen.sum()), rng.uniform(0.5, 0.7, 3)])
        out.append((to_scan(points, pose), scores, pose))
    return out


def summary(name: str, seconds: list[float]) -> str:
    ms = 1e3 * np.asarray(seconds)
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return f"| {name} | {p50:.3f} | {p90:.3f} | {p99:.3f} | {ms.mean():.3f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--people", type=int, default=30)
    parser.add_argument("--scans", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rig = budget_robot().rig
    camera = rig.cameras[0].name
    boxes = np.array([[100, 50, 160, 400], [300, 80, 350, 380]], dtype=np.float32)
    scans = crowd(args.people, args.scans, args.seed)
    tracker, flagger = Tracker(), StaticFlagger()
    stages = ("tracker", "+ static flag", "+ message")
    wall: dict[str, list[float]] = {name: [] for name in stages}
    cpu: dict[str, list[float]] = {name: [] for name in stages}
    tracked = []
    for k, (xy, scores, pose) in enumerate(scans):
        stamp = round(k * NS / RATE_HZ)
        scan = Scan(stamp, "laser", -1.0, 0.01, 0.1, 20.0, np.ones(10, dtype=np.float32))
        frame = Frame(scan, (CameraBoxes(stamp, camera, boxes, np.full(2, 0.9, np.float32)),))
        t0, c0 = time.perf_counter(), time.thread_time()
        tracks = tracker.step(stamp, xy, scores, pose)
        t1, c1 = time.perf_counter(), time.thread_time()
        static = flagger.step(tracks, frame, rig)
        t2, c2 = time.perf_counter(), time.thread_time()
        xy_scan, velocity, covariance = tracks.in_scan_frame()
        TracksMsg(
            "r1",
            stamp,
            "laser",
            1,
            (pose.x, pose.y, pose.yaw),
            tracks.ids,
            tuple(tracks.state_names()),
            tracks.scores,
            static,
            xy_scan,
            velocity,
            covariance,
        ).encode()
        t3, c3 = time.perf_counter(), time.thread_time()
        for name, t, c in zip(stages, (t1, t2, t3), (c1, c2, c3), strict=True):
            wall[name].append(t - t0)
            cpu[name].append(c - c0)
        tracked.append(int(tracks.reported.sum()))
    warm = slice(100, None)  # the first scans fill the crowd's tracks
    print(f"CPU: {cpu_features().describe()}")
    print(
        f"{args.people} people, {args.scans} scans, confirmed or lost tracks per scan: "
        f"median {int(np.median(tracked[warm]))}, max {max(tracked)}"
    )
    print("| stage | clock | p50 ms | p90 ms | p99 ms | mean ms |\n|---|---|---|---|---|---|")
    for name in stages:
        print(summary(f"{name} | wall", wall[name][warm]))
        print(summary(f"{name} | CPU", cpu[name][warm]))


if __name__ == "__main__":
    main()
