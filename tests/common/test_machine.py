"""The precision ``auto`` picks: bf16 only where the CPU runs it natively."""

from __future__ import annotations

import os
import subprocess
import sys

import torch

from common.machine import cpu_features
from common.perception.detector import inference_dtype

AVX2_FLAGS = "fpu sse sse2 ssse3 sse4_1 sse4_2 avx f16c fma avx2 bmi2"
AVX512_FLAGS = f"{AVX2_FLAGS} avx512f avx512dq avx512bw avx512vl avx512_vnni"
AMX_FLAGS = f"{AVX512_FLAGS} avx512_bf16 amx_bf16 amx_tile amx_int8"
RESTRICT_TO_AVX2 = {
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    "ATEN_CPU_CAPABILITY": "avx2",
}


def cpuinfo(model: str, flags: str) -> str:
    block = f"processor\t: {{n}}\nmodel name\t: {model}\nflags\t\t: {flags}\n"
    return "\n".join(block.format(n=n) for n in range(2))


def test_auto_is_bf16_only_with_bf16_units_and_no_restriction() -> None:
    amx = cpuinfo("Intel(R) Xeon(R) Platinum 8481C", AMX_FLAGS)
    native = cpu_features(amx, environ={}, capability="AVX512")
    assert native.model == "Intel(R) Xeon(R) Platinum 8481C"
    assert native.native_bf16
    assert inference_dtype("auto", torch.device("cpu"), native) == torch.bfloat16
    emulated = [
        cpu_features(cpuinfo("AMD EPYC 7B13", AVX2_FLAGS), environ={}, capability="AVX2"),
        cpu_features(cpuinfo("Intel Xeon Skylake", AVX512_FLAGS), environ={}, capability="AVX512"),
        cpu_features(amx, environ=RESTRICT_TO_AVX2, capability="AVX2"),
        cpu_features(amx, environ={"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}, capability="AVX512"),
        cpu_features(amx, environ={"DNNL_MAX_CPU_ISA": "avx2"}, capability="AVX512"),
    ]
    for features in emulated:
        assert not features.native_bf16, features
        assert inference_dtype("auto", torch.device("cpu"), features) == torch.float32
    # An explicit request is honoured either way (the benchmark times both).
    assert inference_dtype("bf16", torch.device("cpu"), emulated[0]) == torch.bfloat16


def test_restricting_torch_to_avx2_is_seen_by_the_process() -> None:
    probe = (
        "from common.machine import cpu_features; f = cpu_features(); "
        "print(f.capability, f.onednn_max_isa, f.native_bf16)"
    )
    env = {**os.environ, **RESTRICT_TO_AVX2}
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["AVX2", "AVX2", "False"]
    env["ATEN_CPU_CAPABILITY"] = "default"
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split()[0] == "DEFAULT"


def test_describe_names_the_cpu_isa_and_threads() -> None:
    features = cpu_features(cpuinfo("AMD EPYC 7B13", AVX2_FLAGS), environ={}, capability="AVX2")
    line = features.describe(threads=2)
    assert line.startswith("AMD EPYC 7B13; torch ISA AVX2")
    assert "no native bf16" in line and "2 threads" in line
