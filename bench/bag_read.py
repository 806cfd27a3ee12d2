"""Read rate of ROS bags against rangeteach's own MCAP: frames per second, same frames.

    .venv/bin/python -m bench.bag_read --seconds 60 --repeats 3

One simulated jrdb-like sequence (1091 beams, panorama boxes, odometry) is written as
rangeteach's MCAP and converted (``common.data.ros.export``) to a rosbag2 MCAP and a ROS 1
bag; each is then read to frames through ``common.data.recording.read_recording`` (rig
included, as the trainer and ``eval`` read them), best of ``--repeats``, in this process.
The machine is noisy: compare the ratio to the MCAP, not the frames/s across runs.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

from common.data.recording import read_recording
from common.data.ros.export import BagStorage, export_bag
from common.data.ros.topics import TopicMapping
from common.machine import cpu_features
from common.sim.export import write_sequence
from common.sim.scenarios import jrdb_like
from common.sim.simulation import SequenceSimulator


def read_seconds(path: Path, topics: TopicMapping | None) -> tuple[float, int]:
    """Seconds to open ``path`` and read all its frames, and how many there were."""
    started = time.perf_counter()
    frames = sum(1 for _ in read_recording(path, topics))
    return time.perf_counter() - started, frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=60.0, help="of simulated sensor time")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    preset = jrdb_like()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dataset = root / "seq.mcap"
        write_sequence(
            dataset, preset, list(SequenceSimulator(preset, args.seed, 0).run(args.seconds)), {}
        )
        bags: dict[str, tuple[Path, TopicMapping | None]] = {"rangeteach MCAP": (dataset, None)}
        storages: dict[str, BagStorage] = {"rosbag2 MCAP": "mcap", "ROS 1 bag": "ros1"}
        for label, storage in storages.items():
            out = root / ("seq.bag" if storage == "ros1" else "seq-bag")
            summary = export_bag([dataset], out, storage)
            bags[label] = (out, TopicMapping(calibration=summary.calibration))
        best: dict[str, float] = {}
        first: dict[str, float] = {}  # the first read of each builds rosbags' decoders
        counts: dict[str, int] = {}
        for _ in range(args.repeats):
            for label, (path, topics) in bags.items():
                seconds, frames = read_seconds(path, topics)
                first.setdefault(label, seconds)
                best[label] = min(best.get(label, seconds), seconds)
                counts[label] = frames
    print(f"{cpu_features().model}, python {platform.python_version()}")
    print(f"jrdb-like, {preset.rig.lidar.beams} beams, {args.seconds:g} s, best of {args.repeats}")
    reference = counts["rangeteach MCAP"] / best["rangeteach MCAP"]
    for label, seconds in best.items():
        rate = counts[label] / seconds
        cold = counts[label] / first[label]
        print(
            f"{label:<16} {counts[label]:>6} frames {rate:>8.0f} frames/s  "
            f"{rate / reference:5.2f}x  (first read {cold:.0f} frames/s)"
        )


if __name__ == "__main__":
    main()
