"""AP0.5 against scans/s on one core and on two: every detector and precision, one run.

    .venv/bin/python -m bench.curve [--quick] [--plot docs/curve.png]
        [--drow3 DIR --dr-spaam DIR --student W=DIR ...] [--widths 8 16 32]

Models: given directories (already adapted), else the round's models
(``bench.curve_models``: DROW3, DR-SPAAM and the students after one round on jrdb-like
pseudo-labels, trained once and cached by what made them). Each model's int8 file is
written into a cached copy of its directory (``rangeteach models export-onnx --int8``'s
path: 32 simulated jrdb-like calibration scans of other places than any scored here).

Variants: DROW3 fast fp32 (the baseline of every ratio), bf16 where the CPU has native
bf16 (``common.machine``), under ONNX Runtime fp32 and int8; DR-SPAAM fp32 and bf16 (no
ONNX path); each student on its GEMM path (fp32), ONNX Runtime fp32 and int8.

AP0.5 (SPEC 7) of every variant on held-out jrdb-like places (seed 1000, none trained
on), through the facade as the edge runs it, so int8's AP cost is measured, not assumed.
Speed (``bench.timing``): the whole facade per 1091-beam scan, the variants taking turns
scan by scan in this one process, with 1 and then 2 threads (torch and ONNX Runtime
alike); wall-clock and CPU-time rates, and ratios to DROW3 fast fp32 in the same pass.
The plot shows wall-clock rates. For the AVX2-only restriction run it under
``ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 ATEN_CPU_CAPABILITY=avx2`` (ONNX
Runtime picks its kernels from the CPU itself and ignores these).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from matplotlib.lines import Line2D

from bench.curve_models import RoundSize, round_models
from bench.timing import WARMUP_SCANS, Variant, rates, run_interleaved
from common.data.frame import Frame, Scan
from common.figures import save_figure
from common.machine import cpu_features
from common.perception.calibration import quantize_directory
from common.perception.cli import CALIBRATION_SCANS, CALIBRATION_SEED, evaluate_streams
from common.perception.detector import Detector, Precision, load_model
from common.perception.int8 import INT8_FILE, Int8Recipe
from common.perception.onnx_backend import write_onnx
from common.perception.weights import MANIFEST_FILE, WEIGHTS_FILE, read_manifest
from common.sim.scenarios import jrdb_like
from common.sim.simulation import place_scans, simulate_frames

HELD_OUT_SEED = 1000
TIMING_SEED = 1
THREADS = (1, 2)
BASELINE = ("DROW3", "fp32")


@dataclass(frozen=True)
class Spec:
    """One point of the curve: a model's weights directory run at one precision."""

    model: str  # "DROW3", "DR-SPAAM", "student w16"
    precision: Precision
    directory: Path

    @property
    def label(self) -> str:
        return f"{self.model} {self.precision}"


@dataclass(frozen=True)
class Point:
    spec: Spec
    ap05: float  # percent
    wall: dict[int, float]  # threads -> scans/s of wall time
    cpu: dict[int, float]  # threads -> scans/s of CPU time


def width_dir(text: str) -> tuple[int, Path]:
    """``--student`` values: ``W=DIR``, the student's width and its weights directory."""
    width, sep, directory = text.partition("=")
    if not sep or not width.isdigit() or not directory:
        raise argparse.ArgumentTypeError(f"expected W=DIR (e.g. 16=models/student), got {text!r}")
    return int(width), Path(directory)


def variant_specs(
    drow3: Path, dr_spaam: Path, students: dict[int, Path], native_bf16: bool
) -> list[Spec]:
    """Every point of the curve, the baseline first; bf16 only where it is native."""
    bf16: tuple[Precision, ...] = ("bf16",) if native_bf16 else ()
    specs = [Spec("DROW3", p, drow3) for p in ("fp32", *bf16, "onnx", "onnx-int8")]
    specs += [Spec("DR-SPAAM", p, dr_spaam) for p in ("fp32", *bf16)]
    for width, directory in sorted(students.items()):
        specs += [Spec(f"student w{width}", p, directory) for p in ("fp32", "onnx", "onnx-int8")]
    return specs


def with_int8(directory: Path, cache: Path, scans: Sequence[Scan]) -> Path:
    """A copy of ``directory``'s weights with its ONNX and int8 files, cached by the
    weights' sha256 and the int8 recipe (the given directory is left as it is)."""
    manifest = read_manifest(directory)
    where = f"simulated jrdb-like places, seed {CALIBRATION_SEED}"
    recipe = Int8Recipe(calibration=where, scans=len(scans))
    key = hashlib.sha256(f"{manifest.sha256} {recipe.model_dump_json()}".encode()).hexdigest()
    out = cache / f"int8-{key[:16]}"
    if (out / INT8_FILE).exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    for name in (MANIFEST_FILE, WEIGHTS_FILE):
        shutil.copyfile(directory / name, out / name)
    write_onnx(out)
    quantize_directory(out, scans, recipe)
    return out


def held_out(places: int, seconds: float, every: int) -> list[list[Frame]]:
    """Jrdb-like places no model trained on, each one sensor stream."""
    return [
        simulate_frames(jrdb_like(), HELD_OUT_SEED, seconds, sequence=i)[::every]
        for i in range(places)
    ]


def held_out_ap05(spec: Spec, streams: Sequence[Sequence[Frame]]) -> float:
    curves, _, _ = evaluate_streams(load_model(spec.directory, precision=spec.precision), streams)
    return 100.0 * curves["AP0.5"].ap


def timed(specs: Sequence[Spec], scans: Sequence[Scan], threads: int) -> list[Variant]:
    """Every spec timed on ``scans`` with ``threads`` threads, taking turns scan by scan."""
    torch.set_num_threads(threads)  # before loading: ONNX Runtime sessions take it then
    found = [
        Variant(s.label, Detector(load_model(s.directory, precision=s.precision))) for s in specs
    ]
    run_interleaved(found, scans)
    return found


def format_table(points: Sequence[Point]) -> list[str]:
    """Markdown rows: AP0.5, wall and CPU rates per thread count, x the baseline's wall rate."""
    base = next(p for p in points if (p.spec.model, p.spec.precision) == BASELINE)
    head = "| model | precision | AP0.5 |"
    rule = "|---|---|---|"
    for t in THREADS:
        head += f" scans/s {t} core{'s' if t > 1 else ''} (wall / CPU) | x DROW3 fp32 |"
        rule += "---|---|"
    rows = [head, rule]
    for p in points:
        row = f"| {p.spec.model} | {p.spec.precision} | {p.ap05:.1f} |"
        for t in THREADS:
            row += f" {p.wall[t]:.1f} / {p.cpu[t]:.1f} | {p.wall[t] / base.wall[t]:.1f} |"
        rows.append(row)
    return rows


MARKERS = {"DROW3": "s", "DR-SPAAM": "D"}
COLOURS = {"fp32": "tab:blue", "bf16": "tab:green", "onnx": "tab:orange", "onnx-int8": "tab:red"}


def plot_curve(points: Sequence[Point], path: Path, title: str) -> None:
    """Colour says the precision (legend), marker the family; each model is named once per
    panel, beside its slowest point, so that its precisions' points need no labels."""
    fig, axes = plt.subplots(1, len(THREADS), figsize=(6 * len(THREADS), 4.5), sharey=True)
    for ax, t in zip(axes, THREADS, strict=True):
        for p in points:
            marker = MARKERS.get(p.spec.model, "o")
            ax.scatter(p.wall[t], p.ap05, marker=marker, color=COLOURS[p.spec.precision])
        for model in dict.fromkeys(p.spec.model for p in points):
            slowest = min((p for p in points if p.spec.model == model), key=lambda p: p.wall[t])
            ax.annotate(
                model,
                (slowest.wall[t], slowest.ap05),
                fontsize=7,
                xytext=(-4, 6),
                textcoords="offset points",
                ha="right",
            )
        ax.set_xscale("log")
        ax.set_xlim(left=0.4 * min(p.wall[t] for p in points))  # room for the leftmost name
        ax.set_xlabel(f"scans/s, {t} core{'s' if t > 1 else ''} (wall clock, whole facade)")
        ax.grid(True, which="both", alpha=0.3)
    precisions = dict.fromkeys(p.spec.precision for p in points)
    legend = [
        Line2D([], [], marker="o", linestyle="", color=COLOURS[precision], label=precision)
        for precision in precisions
    ]
    axes[0].legend(handles=legend, fontsize=7, loc="center left")
    axes[0].set_ylabel("AP0.5, held-out jrdb-like (%)")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny round and sets")
    parser.add_argument("--drow3", type=Path, help="an adapted DROW3 weights directory")
    parser.add_argument("--dr-spaam", type=Path, help="an adapted DR-SPAAM weights directory")
    parser.add_argument("--student", type=width_dir, action="append", default=[], metavar="W=DIR")
    parser.add_argument("--widths", type=int, nargs="+", help="students to train (8 16 32)")
    parser.add_argument("--scans", type=int, help="timed scans per variant (20; quick 4)")
    parser.add_argument("--plot", type=Path, default=Path("docs/curve.png"))
    parser.add_argument("--cache", type=Path, default=Path("out/bench-curve"))
    args = parser.parse_args()
    started, cpu_started = time.perf_counter(), time.process_time()
    torch.set_num_threads(max(THREADS))
    machine = cpu_features()
    print(f"machine: {machine.describe(threads=max(THREADS))}; load average {os.getloadavg()}")

    size = RoundSize.quick() if args.quick else RoundSize.full()
    widths = tuple(args.widths or ((8, 16) if args.quick else (8, 16, 32)))
    students = dict(args.student)
    if args.drow3 is None or args.dr_spaam is None or not students:
        drow3, dr_spaam, trained = round_models(size, widths, args.cache)
        students = students or trained
    drow3, dr_spaam = args.drow3 or drow3, args.dr_spaam or dr_spaam
    calibration = place_scans(jrdb_like(), CALIBRATION_SEED, CALIBRATION_SCANS)
    drow3 = with_int8(drow3, args.cache, calibration)
    students = {w: with_int8(d, args.cache, calibration) for w, d in students.items()}
    specs = variant_specs(drow3, dr_spaam, students, machine.native_bf16)
    print(f"set up in {time.perf_counter() - started:.0f} s", flush=True)

    streams = held_out(3, 1.0, 2) if args.quick else held_out(10, 1.4, 2)
    aps = {s: held_out_ap05(s, streams) for s in specs}
    frames = sum(len(s) for s in streams)
    print(f"AP0.5 on {frames} held-out frames of {len(streams)} places", flush=True)

    count = args.scans or (4 if args.quick else 20)
    rate = jrdb_like().rig.lidar.rate_hz
    timing = simulate_frames(jrdb_like(), TIMING_SEED, (count + WARMUP_SCANS + 1) / rate)
    scans = [f.scan for f in timing][: count + WARMUP_SCANS]
    runs = {t: timed(specs, scans, t) for t in THREADS}
    points = []
    for i, spec in enumerate(specs):
        per_thread = {t: rates(runs[t][i]) for t in THREADS}
        wall = {t: r[0] for t, r in per_thread.items()}
        cpu = {t: r[1] for t, r in per_thread.items()}
        points.append(Point(spec, aps[spec], wall, cpu))
    load = os.getloadavg()
    print(f"{count} timed scans of {len(scans[0].ranges)} beams per variant and thread count")
    print("\n".join(format_table(points)))
    print(
        f"wall clock {time.perf_counter() - started:.0f} s, CPU time "
        f"{time.process_time() - cpu_started:.0f} s; load average now {load}"
    )
    title = f"{machine.describe(threads=max(THREADS))}; load average {load[0]:.1f}"
    plot_curve(points, args.plot, title)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
