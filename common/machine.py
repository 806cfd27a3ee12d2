"""What this machine computes with: the CPU, the ISA torch runs, whether bf16 is native.

A speed figure means nothing without its machine, and bf16 is fast only where the CPU has
bf16 units (AVX512-BF16 or AMX-BF16): elsewhere oneDNN emulates it, several times slower
than fp32. Three environment variables can hold a process below what the hardware has
(``ATEN_CPU_CAPABILITY`` for torch's own kernels, ``ONEDNN_MAX_CPU_ISA`` (or its old name
``DNNL_MAX_CPU_ISA``) for oneDNN's, ``MKL_ENABLE_INSTRUCTIONS`` for MKL's), which is how a
run on an AMX server shows what a robot's AVX2 CPU does. ``CpuFeatures`` reads the first
two: a process limited by either runs bf16 emulated.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

CPUINFO = Path("/proc/cpuinfo")
BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
# oneDNN ISA limits below AVX512_CORE_BF16: with one of these, bf16 runs emulated.
NO_BF16_ONEDNN_ISAS = frozenset(
    {"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"}
)
# torch.backends.cpu.get_cpu_capability() values that cannot reach bf16 instructions.
NO_BF16_CAPABILITIES = frozenset({"DEFAULT", "AVX2"})
GEMM_SIZE = 4096
MIN_GEMM_SIZE = 512


@dataclass(frozen=True)
class CpuFeatures:
    """The CPU as this process may use it."""

    model: str  # "AMD EPYC 7B13", "Intel(R) Xeon(R) Platinum 8481C", ... or the architecture
    capability: str  # torch.backends.cpu.get_cpu_capability(): DEFAULT, AVX2, AVX512, ...
    bf16_units: bool  # the hardware has AVX512-BF16 or AMX-BF16
    onednn_max_isa: str | None  # the ONEDNN_MAX_CPU_ISA limit, when one is set

    @property
    def native_bf16(self) -> bool:
        """Whether bf16 runs on bf16 units here (else it is emulated: use fp32)."""
        if not self.bf16_units or self.capability.upper() in NO_BF16_CAPABILITIES:
            return False
        return (self.onednn_max_isa or "ALL").upper() not in NO_BF16_ONEDNN_ISAS

    def describe(self, threads: int | None = None) -> str:
        """One line for a report: model, ISA level, bf16, threads."""
        units = "native bf16" if self.native_bf16 else "no native bf16 (fp32 fast path)"
        limit = f", oneDNN limited to {self.onednn_max_isa}" if self.onednn_max_isa else ""
        threads = torch.get_num_threads() if threads is None else threads
        counted = f"{threads} thread" + ("" if threads == 1 else "s")
        return f"{self.model}; torch ISA {self.capability}{limit}; {units}; {counted}"


def cpu_features(
    cpuinfo: str | None = None,
    environ: Mapping[str, str] | None = None,
    capability: str | None = None,
) -> CpuFeatures:
    """This process's CPU. ``cpuinfo`` (the text of /proc/cpuinfo), ``environ`` and torch's
    ``capability`` can be given to ask what another machine would choose."""
    if cpuinfo is None:
        cpuinfo = CPUINFO.read_text() if CPUINFO.exists() else ""
    environ = os.environ if environ is None else environ
    fields = _first_processor(cpuinfo)
    return CpuFeatures(
        model=fields.get("model name") or platform.processor() or platform.machine(),
        capability=capability or torch.backends.cpu.get_cpu_capability(),
        bf16_units=bool(BF16_FLAGS & set(fields.get("flags", "").split())),
        onednn_max_isa=environ.get("ONEDNN_MAX_CPU_ISA") or environ.get("DNNL_MAX_CPU_ISA"),
    )


def _first_processor(cpuinfo: str) -> dict[str, str]:
    """``key: value`` lines of the first processor block of /proc/cpuinfo."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def gemm_gflops(
    dtype: torch.dtype, device: torch.device, reps: int = 5, budget_s: float = 8.0
) -> float:
    """Best throughput of a square matmul after a warm-up (GFLOP/s): the peak a network's
    utilisation is measured against. The size doubles from 512² up to 4096² while ``reps``
    calls fit ``budget_s``: emulated bf16 runs 80x slower than fp32 (1.2 vs 95 GFLOP/s on
    a 2-core AMD EPYC), and one 4096² call of it takes two minutes."""
    size = MIN_GEMM_SIZE
    while True:
        a = torch.randn(size, size, device=device).to(dtype)
        b = torch.randn(size, size, device=device).to(dtype)
        one_call = _seconds_of_matmul(a, b, device)  # a warm-up, and the cost of a call
        if size >= GEMM_SIZE or 8 * one_call * reps > budget_s:  # twice the size: 8x
            break
        size *= 2
    best = min(_seconds_of_matmul(a, b, device) for _ in range(reps))
    return 2.0 * size**3 / best / 1e9


def _seconds_of_matmul(a: torch.Tensor, b: torch.Tensor, device: torch.device) -> float:
    synchronize(device)
    started = time.perf_counter()
    torch.matmul(a, b)
    synchronize(device)
    return time.perf_counter() - started


def gemm_peaks(device: torch.device) -> dict[str, float]:
    """fp32 and bf16 GEMM GFLOP/s on ``device``, measured now."""
    return {"fp32": gemm_gflops(torch.float32, device), "bf16": gemm_gflops(torch.bfloat16, device)}


def synchronize(device: torch.device) -> None:
    """Wait for ``device``'s queued work (a no-op on the CPU), so that a timer sees it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
