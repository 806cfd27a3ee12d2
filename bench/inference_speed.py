"""Detector speed on 1091-beam 360-degree scans, one scan per call as on a robot (issue 3.7).

    .venv/bin/python -m bench.inference_speed [--scans 30] [--device cpu|cuda] [--compile]

Every variant runs the robot's whole pipeline (cutouts, network, NMS) on the same simulated
jrdb_like scans; the variants take turns scan by scan, so load from other processes hits
them alike. DR-SPAAM (window 17, panoramic) carries its memory from scan to scan.
- baseline: the release's approach: numpy cutouts, the plain network eager in float32,
  numpy NMS;
- eager bf16: the same under torch.autocast (the obvious first try);
- fast fp32 / fast bf16: torch cutouts, ``common.perception.models.fast``, the same NMS;
- compile bf16 (--compile): torch.compile (inductor, frozen weights) of the plain network
  under autocast.

scans/s is 1 / mean end-to-end latency; x base compares median latencies, which bursts of
load from other processes (p99) move less. GFLOP/s counts the network's multiply-adds (hooks
on every convolution of the plain network, plus DR-SPAAM's windowed attention) over the
network's median time; utilisation divides it by the best large square GEMM at the
variant's precision. Agreement is against the baseline on the same scans: the largest
difference in probability and offsets; det match, the share of the baseline's detections at
its operating point (score at its peak F1, or 0.5 when it finds nobody) that the variant
also finds within 0.1 m, and the other way round, whichever is smaller; and AP0.5 against
the simulator's visible people. Weights are random (BatchNorm statistics from simulated
scans) unless --drow3/--dr-spaam give release checkpoints: random weights make AP
meaningless, and their near-tied scores make det match look worse than it is.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from common.data.frame import Frame, GroundTruth
from common.machine import GEMM_SIZE, cpu_features, gemm_peaks, synchronize
from common.perception.cutout import PADDING, scans_to_cutout, scans_to_cutout_torch
from common.perception.detection import postprocess
from common.perception.detector import (
    Runner,
    eager_runner,
    inference_dtype,
    network_view,
    to_scan_frame,
)
from common.perception.evaluation import (
    ap_report,
    evaluate,
    filter_visible,
    stack_detections,
    stack_truth,
)
from common.perception.models import DROW3, DRSPAAM, Network, build_model, from_reference_checkpoint
from common.perception.models.checkpoints import CutoutNetwork
from common.perception.models.fast import compile_for_inference
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames

WARMUP_SCANS = 3
CALIBRATION_SCANS = 4
MATCH_RADIUS = 0.1  # m: a detection "agrees" when the other path has one this close
CONFIDENT = 0.5  # score above which a detection is compared
JRDB_DR_SPAAM = {"window_size": 17, "panoramic_scan": True}  # the release's 360-degree config


class ScanInput(NamedTuple):
    ranges: np.ndarray  # (N,) float32, no-returns padded, network beam order
    phi: np.ndarray  # (N,) float64 ascending, centred on 0
    offset: float  # rad, network frame -> scan frame
    truth: GroundTruth


class ScanResult(NamedTuple):
    seconds: tuple[float, float, float]  # cutouts, network, NMS
    prob: np.ndarray  # (N,)
    reg: np.ndarray  # (N, 2)
    xy: np.ndarray  # (D, 2) detections in the scan frame
    scores: np.ndarray  # (D,)


def numpy_cutouts(scan: ScanInput, device: torch.device) -> torch.Tensor:
    cutouts = scans_to_cutout(scan.ranges[None], scan.phi)[:, 0]  # (N, L)
    return torch.from_numpy(cutouts).to(device)


def torch_cutouts(scan: ScanInput, device: torch.device) -> torch.Tensor:
    ranges = torch.from_numpy(scan.ranges).to(device)
    phi = torch.from_numpy(scan.phi).to(device)  # float64: see common.perception.cutout
    return scans_to_cutout_torch(ranges[None], phi)[:, 0]


@dataclass
class Variant:
    """One way of running the pipeline; keeps DR-SPAAM's state between scans."""

    name: str
    precision: str  # the GEMM throughput its utilisation is measured against
    cutouts: Callable[[ScanInput, torch.device], torch.Tensor]
    runner: Runner
    device: torch.device
    state: torch.Tensor | None = None
    results: list[ScanResult] = field(default_factory=list)

    def run(self, scan: ScanInput) -> ScanResult:
        synchronize(self.device)
        t0 = time.perf_counter()
        cutouts = self.cutouts(scan, self.device)
        synchronize(self.device)
        t1 = time.perf_counter()
        with torch.inference_mode():
            prob_t, reg_t, self.state = self.runner(cutouts, self.state)
        synchronize(self.device)
        t2 = time.perf_counter()
        prob = prob_t.float().cpu().numpy()
        reg = reg_t.float().cpu().numpy()
        dets = postprocess(scan.ranges, scan.phi, prob, reg)
        t3 = time.perf_counter()
        xy = to_scan_frame(np.asarray(dets.xy), "ccw", scan.offset)
        return ScanResult((t1 - t0, t2 - t1, t3 - t2), prob, reg, xy, np.asarray(dets.scores))


def autocast_runner(runner: Runner, device: torch.device) -> Runner:
    def run(
        cutouts: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return runner(cutouts, state)

    return run


def compiled_runner(model: CutoutNetwork, device: torch.device) -> Runner:
    """torch.compile (inductor, weights frozen) of the plain network under bf16 autocast."""
    import torch._inductor.config as inductor_config

    inductor_config.freezing = True
    compiled = copy.deepcopy(model)
    compiled.forward = torch.compile(compiled.forward)  # type: ignore[method-assign]
    if isinstance(compiled, DRSPAAM):
        compiled.step = torch.compile(compiled.step)  # type: ignore[method-assign]
    return autocast_runner(eager_runner(compiled), device)


def fast_runner(model: CutoutNetwork, dtype: torch.dtype) -> Runner:
    fast = compile_for_inference(model, dtype)

    def run(
        cutouts: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        return fast.step(cutouts, state)

    return run


def count_macs(model: CutoutNetwork, cutouts: torch.Tensor) -> int:
    """Multiply-adds of one scan's step, counted on the plain network.

    DR-SPAAM is counted with a memory (every scan after the first); its attention counts
    the window's neighbours only, the work the method needs (the reference's dense masked
    matmul does N / window times more).
    """
    macs = 0

    def hook(module: nn.Module, _: object, out: torch.Tensor) -> None:
        nonlocal macs
        assert isinstance(module, nn.Conv1d)
        macs += out.numel() * module.in_channels * module.kernel_size[0] // module.groups

    convs = [m for m in model.modules() if isinstance(m, nn.Conv1d)]
    handles = [m.register_forward_hook(hook) for m in convs]
    with torch.inference_mode():
        if isinstance(model, DRSPAAM):
            memory = model.step(cutouts[None], None).memory
            macs = 0
            model.step(cutouts[None], memory)
            n, (c, p) = cutouts.shape[0], memory.shape[-2:]
            window = min(model.gate.window_size, n)
            macs += n * window * (model.gate.embedding_length + c * p)
        else:
            model(cutouts[None, :, None])
    for handle in handles:
        handle.remove()
    return macs


def calibrate_batchnorm(model: CutoutNetwork, cutouts: Sequence[torch.Tensor]) -> None:
    """BatchNorm statistics from simulated cutouts (cumulative), the weights stay random."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm1d)]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    x = torch.stack(list(cutouts), dim=1)  # (N, T, L)
    model.train()
    with torch.no_grad():
        if isinstance(model, DRSPAAM):
            model(x[None])  # T scans: the gate sees features and memory
        else:
            for t in range(x.shape[1]):
                model(x[None, :, t : t + 1])
    model.eval()


def release_network(network: Network) -> CutoutNetwork:
    """The network as DROW3 or DR-SPAAM, which this bench (cutouts, MAC hooks) is about."""
    if not isinstance(network, DROW3 | DRSPAAM):
        raise TypeError(f"expected DROW3 or DR-SPAAM, got {type(network).__name__}")
    return network


def build_models(args: argparse.Namespace, cutouts: Sequence[torch.Tensor]) -> list[CutoutNetwork]:
    torch.manual_seed(args.seed)
    models: list[CutoutNetwork] = []
    for name, path in (("drow3", args.drow3), ("dr_spaam", args.dr_spaam)):
        kwargs = JRDB_DR_SPAAM if name == "dr_spaam" else {}
        if path is not None:
            models.append(release_network(from_reference_checkpoint(path, name, **kwargs)))
            continue
        model = release_network(build_model(name, dropout=0.0, **kwargs))
        calibrate_batchnorm(model, cutouts)
        models.append(model)
    return models


def load_scans(seconds: float, seed: int) -> list[ScanInput]:
    frames: list[Frame] = simulate_frames(jrdb_like(), seed, seconds)
    scans = []
    for frame in frames:
        assert frame.truth is not None
        ranges, phi, offset = network_view(frame.scan, "ccw", PADDING)
        scans.append(ScanInput(ranges, phi, offset, frame.truth))
    return scans


def variants_for(model: CutoutNetwork, device: torch.device, with_compile: bool) -> list[Variant]:
    model = model.to(device).eval()
    variants = [
        Variant("baseline fp32", "fp32", numpy_cutouts, eager_runner(model), device),
        Variant(
            "eager bf16",
            "bf16",
            numpy_cutouts,
            autocast_runner(eager_runner(model), device),
            device,
        ),
        Variant("fast fp32", "fp32", torch_cutouts, fast_runner(model, torch.float32), device),
        Variant("fast bf16", "bf16", torch_cutouts, fast_runner(model, torch.bfloat16), device),
    ]
    if with_compile:  # compiles on the first warm-up scan
        runner = compiled_runner(model, device)
        variants.append(Variant("compile bf16", "bf16", torch_cutouts, runner, device))
    return variants


def run_interleaved(
    variants: Sequence[Variant], warmup: Sequence[ScanInput], timed: Sequence[ScanInput]
) -> None:
    """Warm-up scans, then every timed scan through every variant in turn.

    The timed scans continue the warm-up's sequence, so DR-SPAAM always has a memory.
    """
    for variant in variants:
        started = time.perf_counter()
        for scan in warmup:
            variant.run(scan)
        elapsed = time.perf_counter() - started
        print(f"  warm-up {variant.name}: {elapsed:.1f} s for {len(warmup)} scans")
    for scan in timed:
        for variant in variants:
            variant.results.append(variant.run(scan))


def found_fraction(
    ref: Sequence[ScanResult], other: Sequence[ScanResult], threshold: float
) -> float:
    """Share of ref's detections scoring >= threshold that `other` has within MATCH_RADIUS."""
    found = total = 0
    for a, b in zip(ref, other, strict=True):
        confident = a.xy[a.scores >= threshold]  # (C, 2)
        total += len(confident)
        if len(confident) and len(b.xy):
            dist = np.linalg.norm(confident[:, None] - b.xy[None], axis=2)  # (C, D)
            found += int((dist.min(axis=1) <= MATCH_RADIUS).sum())
    return found / total if total else float("nan")


def operating_threshold(results: Sequence[ScanResult], scans: Sequence[ScanInput]) -> float:
    """The score threshold at the peak F1 of AP0.5's curve; CONFIDENT if nobody is found."""
    dets_xy, dets_cls, dets_frame = stack_detections([(r.xy, r.scores) for r in results])
    gts_xy, gts_frame = filter_visible(*stack_truth([s.truth for s in scans]))
    curve = evaluate(dets_xy, dets_cls, dets_frame, gts_xy, gts_frame, 0.5)
    p, r = curve.precisions, curve.recalls
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.nan_to_num(2 * p * r / (p + r))  # (D,)
    return float(curve.thresholds[f1.argmax()]) if f1.size and f1.max() > 0 else CONFIDENT


def ap50(results: Sequence[ScanResult], scans: Sequence[ScanInput]) -> float:
    report = ap_report([(r.xy, r.scores) for r in results], [s.truth for s in scans], (0.5,))
    return report["AP0.5"]


def print_table(
    title: str,
    variants: Sequence[Variant],
    scans: Sequence[ScanInput],
    macs: int,
    gemm: dict[str, float],
) -> None:
    base = variants[0]
    base_p50 = np.median([sum(r.seconds) for r in base.results])
    base_ap = ap50(base.results, scans)
    threshold = operating_threshold(base.results, scans)
    print(
        f"\n{title}: {macs / len(scans[0].ranges) / 1e6:.2f} M MAC per cutout, "
        f"{2 * macs / 1e9:.1f} GFLOP per scan, {len(scans)} scans; det match at score "
        f">= {threshold:.3f} (baseline's peak F1)"
    )
    print(
        f"{'variant':14s} {'scans/s':>7s} {'p50 ms':>7s} {'p99 ms':>7s} {'net p50':>7s} "
        f"{'GFLOP/s':>7s} {'util':>5s} {'x base':>6s} {'max|dp|':>8s} {'max|dreg|':>9s} "
        f"{'det match':>9s} {'AP0.5':>6s} {'dAP pt':>6s}"
    )
    for v in variants:
        total = np.array([sum(r.seconds) for r in v.results])  # (S,)
        net = np.array([r.seconds[1] for r in v.results])
        gflops = 2 * macs / np.median(net) / 1e9
        dp = max(
            float(np.abs(a.prob - b.prob).max())
            for a, b in zip(base.results, v.results, strict=True)
        )
        dreg = max(
            float(np.abs(a.reg - b.reg).max()) for a, b in zip(base.results, v.results, strict=True)
        )
        ap = ap50(v.results, scans)
        match = min(
            found_fraction(base.results, v.results, threshold),
            found_fraction(v.results, base.results, threshold),
        )
        print(
            f"{v.name:14s} {1 / total.mean():7.2f} {1e3 * np.median(total):7.1f} "
            f"{1e3 * np.percentile(total, 99):7.1f} {1e3 * np.median(net):7.1f} "
            f"{gflops:7.0f} {gflops / gemm[v.precision]:5.2f} {base_p50 / np.median(total):6.2f} "
            f"{dp:8.2e} {dreg:9.2e} {match:9.3f} "
            f"{100 * ap:6.2f} {100 * (ap - base_ap):+6.2f}"
        )
    for v in (base, variants[-1]):
        cut, post = (np.median([r.seconds[k] for r in v.results]) for k in (0, 2))
        print(f"({v.name}: cutouts {1e3 * cut:.1f} ms, NMS {1e3 * post:.1f} ms per scan, median)")


def bench_device(args: argparse.Namespace, device: torch.device, scans: list[ScanInput]) -> None:
    """GEMM throughput before and after the models (the better one is the reference)."""
    load_before, before = os.getloadavg()[0], gemm_peaks(device)
    calibration = [numpy_cutouts(s, torch.device("cpu")) for s in scans[:CALIBRATION_SCANS]]
    timed = scans[WARMUP_SCANS:]
    runs = []
    for model in build_models(args, calibration):
        name = "DR-SPAAM" if isinstance(model, DRSPAAM) else "DROW3"
        print(f"{name} on {device}:")
        macs = count_macs(model, numpy_cutouts(scans[0], torch.device("cpu")))
        variants = variants_for(model, device, args.compile)
        run_interleaved(variants, scans[:WARMUP_SCANS], timed)
        runs.append((f"{name} on {device}", variants, macs))
    after = gemm_peaks(device)
    gemm = {k: max(before[k], after[k]) for k in before}
    machine = cpu_features().describe() if device.type == "cpu" else torch.cuda.get_device_name()
    auto = inference_dtype("auto", device)
    machine += f"; precision auto runs {'bf16' if auto == torch.bfloat16 else 'fp32'}"
    print(
        f"\n== {device}: {machine}; GEMM peak (up to {GEMM_SIZE}^2) before / after: "
        f"fp32 {before['fp32']:.0f} / {after['fp32']:.0f} GFLOP/s, "
        f"bf16 {before['bf16']:.0f} / {after['bf16']:.0f} GFLOP/s; "
        f"load average before / after {load_before:.2f} / {os.getloadavg()[0]:.2f}"
    )
    for title, variants, macs in runs:
        print_table(title, variants, timed, macs, gemm)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=30, help="timed scans per variant")
    parser.add_argument(
        "--device",
        choices=["cpu", "cuda"],
        action="append",
        help="default: cpu, and cuda when present",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1, help="simulated sequence (seed 0: empty)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--drow3", help="release checkpoint for DROW3 (default random)")
    parser.add_argument("--dr-spaam", help="release checkpoint for DR-SPAAM (window 17)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    devices = args.device or ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rate = jrdb_like().rig.lidar.rate_hz
    scans = load_scans((args.scans + WARMUP_SCANS + 1) / rate, args.seed)
    for name in devices:
        if name == "cuda" and not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device")
        bench_device(args, torch.device(name), scans[: args.scans + WARMUP_SCANS])


if __name__ == "__main__":
    main()
