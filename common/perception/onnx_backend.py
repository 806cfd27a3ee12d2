"""A network's per-scan step as ONNX, and running it under ONNX Runtime.

What is exported is the network alone, as the facade calls it for one scan: DROW3 takes
the scan's cutouts ``cutouts`` (beams, L), the student the scan in polar form ``polar``
(2, beams: ranges, bearings), both return ``cls_prob`` (beams,) (the sigmoid included) and
``reg`` (beams, 2). The beam count is a dynamic axis named ``beams`` (the cutouts' first,
the polar scan's second), so one file serves any LiDAR the model is fed;
cutouts, beam order and NMS stay in ``common.perception.detector`` as for the other
backends. DR-SPAAM is not exported: its step carries a memory whose shape the facade
resets with the scan layout, which an ONNX graph would have to take as a second input.
Nor is a DROW3 whose manifest says ``num_scans`` T > 1: it takes T scans' cutouts at once,
and a file of that graph would have to say which T it was traced for; the facade runs it
on the other paths (``check_onnx_path``).

Opset ``OPSET`` (17: onnxruntime 1.16 and later, TensorRT 8.6 and OpenVINO 2023 read it).
The export uses torch's TorchScript-based exporter (``dynamo=False``): the torch.export
one needs the onnxscript package and gives the same graph for these plain convolutions.

``rangeteach models export-onnx DIR`` writes ``DIR/model.onnx`` and ``DIR/onnx.json``
(``OnnxInfo``: the sha256 of the weights it was exported from and of the ONNX file). A
directory's ONNX file is used only when both match, so stale or damaged files are an
``OnnxError``, never a silently different model; where the manifest names an ONNX file
(``Manifest.onnx``, signed: a registry version's), the file must be that one too. The
trainer's registry exports each version it stores and its bundle carries the file, which
an edge writes beside the weights (``onnx_files``). ``precision: onnx`` without the file
exports the verified weights in memory at load time (under a second for the student).
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, ValidationError
from torch import nn

from common.atomicfile import replace_file
from common.perception.models import DROW3, DRSPAAM, Network, Student
from common.perception.weights import Manifest, Sha256, load_weights, verify_onnx

OPSET = 17
ONNX_FILE = "model.onnx"
ONNX_INFO_FILE = "onnx.json"
BEAMS_AXIS = "beams"
OUTPUT_NAMES = ("cls_prob", "reg")
# The example's beam count in the trace: unlike any other dimension (56 cutout points,
# 3 head channels), so that no dimension of the graph is mistaken for the dynamic one.
EXAMPLE_BEAMS = 101
SPINNING = "session.intra_op.allow_spinning"  # an onnxruntime session option

OnnxStep = Callable[
    [torch.Tensor, torch.Tensor | None], tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]
]


class OnnxError(ValueError):
    """An ONNX file or network that cannot be used: missing, corrupt, stale or unexportable."""


class OnnxInfo(BaseModel):
    """``onnx.json``: what the ONNX file next to a model's weights is."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format_version: Literal[1] = 1
    weights_sha256: Sha256  # model.safetensors it was exported from
    onnx_sha256: Sha256
    opset: int
    input: Literal["cutouts", "polar"]
    outputs: tuple[str, ...] = OUTPUT_NAMES
    dynamic_axis: str = BEAMS_AXIS


class ScanStep(nn.Module):
    """The network on one scan as the facade feeds it: (beams, L) cutouts or the polar
    scan (2, beams) -> cls_prob (beams,), reg (beams, 2)."""

    def __init__(self, network: Network) -> None:
        super().__init__()
        self.network = network

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(self.network, Student):
            out = self.network(x.unsqueeze(0))  # polar (1, 2, N)
        else:
            out = self.network(x[None, :, None, :])  # cutouts (1, N, 1, L)
        return out.cls_logits[0, :, 0].sigmoid(), out.reg[0]


def input_name(network: Network) -> Literal["cutouts", "polar"]:
    return "polar" if isinstance(network, Student) else "cutouts"


def check_onnx_path(network: Network, num_scans: int) -> None:
    """OnnxError where the ONNX file, the network on one scan's input, is not the model its
    manifest describes (``num_scans``): DR-SPAAM, and DROW3 over T > 1 scans."""
    if isinstance(network, DRSPAAM):
        raise OnnxError(
            "DR-SPAAM has no ONNX path: its step carries a memory across scans; "
            "run it with precision auto/fp32/bf16"
        )
    if isinstance(network, DROW3) and num_scans > 1:
        raise OnnxError(
            f"DROW3 over num_scans {num_scans} has no ONNX path: the ONNX file takes one "
            "scan's cutouts; run it with precision eager (or auto/fp32/bf16)"
        )


def export_onnx(network: Network, cutout_points: int = 56, *, num_scans: int = 1) -> bytes:
    """The ONNX model (bytes) of ``network``'s per-scan step, beams dynamic; OnnxError where
    that is not the model of ``num_scans`` scans (``check_onnx_path``)."""
    check_onnx_path(network, num_scans)
    name = input_name(network)
    step = ScanStep(network).eval()
    buffer = io.BytesIO()
    axes = {key: {0: BEAMS_AXIS} for key in OUTPUT_NAMES}
    if name == "polar":
        bearings = torch.linspace(-math.pi, math.pi, EXAMPLE_BEAMS)
        example = torch.stack([torch.rand(EXAMPLE_BEAMS) * 10.0, bearings])  # (2, beams)
        axes[name] = {1: BEAMS_AXIS}
    else:
        example = torch.rand(EXAMPLE_BEAMS, cutout_points) * 10.0  # (beams, L)
        axes[name] = {0: BEAMS_AXIS}
    with warnings.catch_warnings():
        # The TorchScript exporter announces its deprecation on every call (see above), and
        # that it cannot constant-fold strided slices (the features' are not constants).
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)
        torch.onnx.export(
            step,
            (example,),
            buffer,  # type: ignore[arg-type]  # the TorchScript exporter takes a file object
            dynamo=False,
            opset_version=OPSET,
            input_names=[name],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=axes,
        )
    return buffer.getvalue()


def write_onnx(directory: Path | str) -> OnnxInfo:
    """Export the verified weights in ``directory`` to ``model.onnx`` + ``onnx.json``."""
    directory = Path(directory)
    network, manifest = load_weights(directory)
    data = export_onnx(network, manifest.cutout.num_cutout_pts, num_scans=manifest.num_scans)
    info = OnnxInfo(
        weights_sha256=manifest.sha256,
        onnx_sha256=hashlib.sha256(data).hexdigest(),
        opset=OPSET,
        input=input_name(network),
    )
    replace_file(directory / ONNX_FILE, data)
    replace_file(directory / ONNX_INFO_FILE, info.model_dump_json(indent=2).encode())
    return info


def has_onnx(directory: Path | str) -> bool:
    return (Path(directory) / ONNX_FILE).exists()


def read_onnx(directory: Path | str, manifest: Manifest) -> bytes:
    """``directory``'s ONNX file, checked against its ``onnx.json`` and the weights."""
    directory = Path(directory)
    data, info = read_verified(
        directory / ONNX_FILE,
        directory / ONNX_INFO_FILE,
        manifest,
        OnnxInfo,
        remedy="run rangeteach models export-onnx",
    )
    if manifest.onnx is not None and info.onnx_sha256 != manifest.onnx.sha256:
        raise OnnxError(
            f"{directory / ONNX_FILE} is not the ONNX file the manifest names (sha256): replaced"
        )
    return data


InfoT = TypeVar("InfoT", bound=OnnxInfo)


def read_verified(
    path: Path, info_path: Path, manifest: Manifest, info_type: type[InfoT], *, remedy: str
) -> tuple[bytes, InfoT]:
    """An ONNX file made from ``manifest``'s weights and its info, both checked: a missing,
    stale or damaged file is an ``OnnxError`` (``remedy`` says how to make it)."""
    if not path.exists():
        raise OnnxError(f"no {path.name} in {path.parent}: {remedy}")
    if not info_path.exists():
        raise OnnxError(f"{path} has no {info_path.name} beside it: {remedy}")
    try:
        info = info_type.model_validate_json(info_path.read_bytes())
    except ValidationError as exc:
        raise OnnxError(f"{info_path} is not valid: {exc.error_count()} errors") from exc
    if info.weights_sha256 != manifest.sha256:
        raise OnnxError(f"{path} was made from other weights: {remedy}")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != info.onnx_sha256:
        raise OnnxError(f"{path} differs from what was written (sha256): corrupt or replaced")
    return data, info


def onnx_files(manifest: Manifest, data: bytes) -> dict[str, bytes]:
    """``model.onnx`` and its ``onnx.json`` by file name, for the ONNX file ``manifest``
    names (``data``); WeightsError if ``data`` is not that file."""
    verify_onnx(manifest, data)
    assert manifest.onnx is not None  # verify_onnx refuses a manifest that names none
    info = OnnxInfo(
        weights_sha256=manifest.sha256,
        onnx_sha256=manifest.onnx.sha256,
        opset=manifest.onnx.opset,
        input=manifest.arch.network_input,
    )
    return {ONNX_FILE: data, ONNX_INFO_FILE: info.model_dump_json(indent=2).encode()}


def exporter_available() -> bool:
    """Whether torch can export here: its exporter needs the ``onnx`` package (the extra)."""
    return importlib.util.find_spec("onnx") is not None


def onnx_session(model: bytes, threads: int | None = None) -> Any:
    """An onnxruntime CPU session of ``model``; OnnxError if it is not a usable model."""
    try:
        import onnxruntime as ort  # the optional `onnx` extra: imported only when used
    except ImportError as exc:
        raise OnnxError("precision onnx needs onnxruntime: pip install 'rangeteach[onnx]'") from exc
    options = ort.SessionOptions()
    # As many threads as torch was given, so both backends obey the one knob.
    options.intra_op_num_threads = threads or torch.get_num_threads()
    options.inter_op_num_threads = 1
    # Idle pool threads sleep instead of spinning: spinning ones took the cores from torch's
    # threads and from each other (two threads, AVX2 EPYC, the width-16 student: GEMM path
    # 126 scans/s beside a spinning session, 263 beside a sleeping one; the session itself
    # 208 and 325), as they would from everything else a robot runs.
    options.add_session_config_entry(SPINNING, "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own classes for bad protobufs/graphs
        raise OnnxError(f"not a usable ONNX model: {str(exc).splitlines()[0][:200]}") from exc


def onnx_step(model: bytes, threads: int | None = None) -> OnnxStep:
    """A facade runner (``common.perception.detector.Runner``) over an ONNX model."""
    session = onnx_session(model, threads)
    inputs = [i.name for i in session.get_inputs()]
    if len(inputs) != 1 or inputs[0] not in ("cutouts", "polar"):
        raise OnnxError(f"expected one input 'cutouts' or 'polar', the model has {inputs}")
    name = inputs[0]

    def run(
        x: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        feed = {name: np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)}
        prob, reg = session.run(list(OUTPUT_NAMES), feed)
        return torch.from_numpy(prob), torch.from_numpy(reg), None

    return run
