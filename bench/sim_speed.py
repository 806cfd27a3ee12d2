"""Simulator throughput on one core: frames (scan + camera boxes + truth) per second.

    make bench-sim            # or: .venv/bin/python -m bench.sim_speed --seconds 20

The machine is noisy, so a fixed reference workload runs in the same process and the
report gives frames/s next to the reference's time; compare runs by the ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from common.machine import GEMM_SIZE, cpu_features, gemm_peaks
from common.sim.scenarios import PRESET_NAMES, PresetName, preset
from common.sim.simulation import ScanRecord, SequenceSimulator

TARGET_FPS = 200.0  # issue 2: jrdb-like frames per second on one core


def reference_seconds() -> float:
    """A fixed numpy workload (sorting 2 M floats, 5 times): the machine's speed today."""
    data = np.random.default_rng(0).random(2_000_000)
    started = time.perf_counter()
    for _ in range(5):
        np.sort(data)
    return time.perf_counter() - started


def frames_per_second(name: PresetName, seconds: float, seed: int, seq: int) -> tuple[float, int]:
    simulator = SequenceSimulator(preset(name), seed, seq)
    started = time.perf_counter()
    scans = sum(isinstance(r, ScanRecord) for r in simulator.run(seconds))
    return scans / (time.perf_counter() - started), scans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated time per run")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--sequences", type=int, default=3, help="sequences (places) per preset")
    args = parser.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    torch.set_num_threads(1)
    peaks = gemm_peaks(torch.device("cpu"))
    print(
        f"machine: {cpu_features().describe()}; GEMM peak (up to {GEMM_SIZE}^2) fp32 "
        f"{peaks['fp32']:.0f}, "
        f"bf16 {peaks['bf16']:.0f} GFLOP/s"
    )
    ref = reference_seconds()
    print(f"reference workload: {ref:.3f} s (one core)")
    print(f"{'preset':14s} {'seq':>3s} {'scans':>6s} {'frames/s':>9s} {'x target':>9s}")
    for name in PRESET_NAMES:
        for seq in range(args.sequences):
            fps, scans = frames_per_second(name, args.seconds, args.seed, seq)
            print(f"{name:14s} {seq:3d} {scans:6d} {fps:9.1f} {fps / TARGET_FPS:9.2f}")
    print(f"reference workload again: {reference_seconds():.3f} s")


if __name__ == "__main__":
    main()
