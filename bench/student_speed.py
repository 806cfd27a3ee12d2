"""The student's speed against DROW3 fast fp32 on ONE core, the whole pipeline (issue 14).

    .venv/bin/python -m bench.student_speed [--scans 40] [--widths 8 16 32] [--student DIR]
        [--drow3 DIR]

A directory holding an int8 file (``rangeteach models export-onnx DIR --int8``) adds its
``onnx-int8`` row, so int8's speed is measured on the CPU at hand (VNNI or not).

Every variant is a ``common.perception.detector.Detector`` fed the same simulated
jrdb-like 1091-beam 360-degree scans (padding, beam order, cutouts where the network takes
them, the network, NMS: what the edge runs per scan); the variants take turns scan by scan
in this one process, so load from other processes hits them alike, and the ratios are
against DROW3 fast fp32 (``precision: fp32``, the AVX2 machines' ``auto``) timed in the
same run. Students run on their GEMM path (``precision: fp32``) and under ONNX Runtime
(``precision: onnx``). One torch thread and one ONNX Runtime thread throughout.

Two clocks: wall time per scan (what a robot waits), and the process's CPU time per scan
(``time.process_time``), which on a shared machine excludes the time other processes held
the core. scans/s is 1 / the mean; x DROW3 compares medians. Speed does not depend on the
weights: the students are random unless --student gives a trained one (its width joins
the list), DROW3 is the shipped ``models/drow3-drow-like/model`` (or random without it).

For the AVX2-only restriction run it under ``ONEDNN_MAX_CPU_ISA=AVX2
MKL_ENABLE_INSTRUCTIONS=AVX2 ATEN_CPU_CAPABILITY=avx2``; the first line says what torch runs.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from bench.timing import WARMUP_SCANS, Variant, random_model, run_interleaved
from common.machine import cpu_features
from common.perception.detector import Detector, load_model
from common.perception.int8 import INT8_FILE
from common.perception.models import ArchConfig
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames

SHIPPED_DROW3 = Path("models/drow3-drow-like/model")


def variants(args: argparse.Namespace) -> list[Variant]:
    drow3_dir = args.drow3 or SHIPPED_DROW3
    if drow3_dir.exists():
        drow3 = Detector(load_model(drow3_dir, precision="fp32"))
    else:
        drow3 = random_model(ArchConfig.of("drow3"), "fp32")
    found = [Variant("DROW3 fast fp32", drow3)]
    if (drow3_dir / INT8_FILE).exists():  # rangeteach models export-onnx DIR --int8
        quantised = Detector(load_model(drow3_dir, precision="onnx-int8"))
        found.append(Variant("DROW3 onnx-int8", quantised))
    for width in args.widths:
        arch = ArchConfig.of("student", width=width)
        for precision in ("fp32", "onnx"):
            found.append(Variant(f"student w{width} {precision}", random_model(arch, precision)))
    if args.student is not None:
        int8 = ("onnx-int8",) if (args.student / INT8_FILE).exists() else ()
        for precision in ("fp32", "onnx", *int8):
            model = load_model(args.student, precision=precision)  # type: ignore[arg-type]
            found.append(Variant(f"student {args.student} {precision}", Detector(model)))
    return found


def print_table(found: Sequence[Variant]) -> None:
    base_wall = float(np.median(found[0].wall))
    base_cpu = float(np.median(found[0].cpu))
    print(
        "| variant | scans/s (wall) | p50 ms | p99 ms | scans/s (CPU time) | x DROW3 (wall) "
        "| x DROW3 (CPU) |"
    )
    print("|---|---|---|---|---|---|---|")
    for v in found:
        wall, cpu = np.array(v.wall), np.array(v.cpu)
        print(
            f"| {v.name} | {1 / wall.mean():.1f} | {1e3 * np.median(wall):.2f} "
            f"| {1e3 * np.percentile(wall, 99):.2f} | {1 / cpu.mean():.1f} "
            f"| {base_wall / np.median(wall):.1f} | {base_cpu / np.median(cpu):.1f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40, help="timed scans per variant")
    parser.add_argument("--widths", type=int, nargs="*", default=[8, 16, 32])
    parser.add_argument("--student", type=Path, help="a trained student's weights directory")
    parser.add_argument("--drow3", type=Path, help=f"DROW3's weights directory ({SHIPPED_DROW3})")
    parser.add_argument("--seed", type=int, default=1, help="simulated sequence (seed 0: empty)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(cpu_features().describe(threads=1))
    rate = jrdb_like().rig.lidar.rate_hz
    frames = simulate_frames(jrdb_like(), args.seed, (args.scans + WARMUP_SCANS + 1) / rate)
    scans = [f.scan for f in frames][: args.scans + WARMUP_SCANS]
    found = variants(args)
    run_interleaved(found, scans)
    print(f"{len(scans) - WARMUP_SCANS} scans of {len(scans[0].ranges)} beams per variant")
    print_table(found)


if __name__ == "__main__":
    main()
