"""Timing detectors in one process, the variants taking turns scan by scan.

Every variant is a ``common.perception.detector.Detector`` fed the same scans; they take
turns scan by scan, so load from other processes hits them alike and ratios within a run
hold. Two clocks: wall time per scan (what a robot waits), and the process's CPU time
per scan (``time.process_time``), which on a shared machine excludes the time other
processes held the cores (with several threads it sums them).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from common.data.frame import Scan
from common.perception.detector import Detector, Precision, prepare_model
from common.perception.models import ArchConfig
from common.perception.weights import ModelInfo, parse_manifest, weights_to_bytes

WARMUP_SCANS = 3


@dataclass
class Variant:
    name: str
    detector: Detector
    wall: list[float] = field(default_factory=list)  # s per scan
    cpu: list[float] = field(default_factory=list)

    def run(self, scan: Scan, record: bool) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        self.detector(scan)
        t1, c1 = time.perf_counter(), time.process_time()
        if record:
            self.wall.append(t1 - t0)
            self.cpu.append(c1 - c0)


def random_model(arch: ArchConfig, precision: Precision) -> Detector:
    torch.manual_seed(0)
    network = arch.build().eval()
    info = ModelInfo(arch=arch, beam_order="cw")
    manifest = parse_manifest(weights_to_bytes(network, info).manifest)
    return Detector(prepare_model(network, manifest, precision=precision))


def run_interleaved(found: Sequence[Variant], scans: Sequence[Scan]) -> None:
    for i, scan in enumerate(scans):
        for variant in found:
            variant.run(scan, record=i >= WARMUP_SCANS)


def rates(variant: Variant) -> tuple[float, float]:
    """scans/s of wall time and of CPU time (1 / the mean time per scan)."""
    return 1.0 / float(np.mean(variant.wall)), 1.0 / float(np.mean(variant.cpu))
