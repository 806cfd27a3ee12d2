"""int8: a model's ONNX file statically quantised with ONNX Runtime, for CPUs.

What is quantised is ``model.onnx`` (``common.perception.onnx_backend``), the network's
per-scan step, so cutouts, beam order and NMS stay in the facade as for every backend.
The recipe (``Int8Recipe``) is ONNX Runtime's static QDQ format: the convolutions' inputs
as uint8 with one scale per tensor, their weights as int8 with one scale per output
channel, both from MinMax ranges over a calibration set of scans; everything else
(the student's beam features, pooling, heads' sigmoid) stays float. Static, not dynamic:
dynamic quantisation leaves a convolution's activations float (ConvInteger, which ONNX
Runtime's CPU provider runs slower than the float Conv); QDQ around Conv becomes
QLinearConv, the VNNI/AVX2 int8 kernels. Quantising the element-wise ops too made
DROW3 slower here (more requantisations) and no closer to fp32.

Why ONNX Runtime rather than torch.ao: the edge already runs the ONNX file under ONNX
Runtime (``precision: onnx``), a QDQ file is also what TensorRT and OpenVINO take as an
explicitly quantised model, and torch.ao.quantization is deprecated in torch 2.x in
favour of the separate torchao package (not a dependency here).

Calibration inputs are whatever the facade feeds the network for some scans (the caller
makes them: ``common.perception.calibration.quantize_directory``), DROW3's cutouts subsampled
per scan (its cutouts are independent, and ONNX Runtime's calibrator keeps every
intermediate tensor of every input in memory: ~150 MB per 1091-beam scan).

``write_int8`` writes ``model.int8.onnx`` and ``int8.json`` (``Int8Info``: the sha256 of
the weights, of the fp32 ONNX file it came from and of itself, and the recipe);
``read_int8`` returns the file only when the hashes match, so a stale or damaged int8
file is an ``OnnxError``, never a silently different model. There is no in-memory
fallback as for ``precision: onnx``: quantising needs calibration scans the facade does
not have. The edge has them, and quantises a channel version with its own LiDAR's latest
scans (``edge.follower``, ``common.perception.calibration``).
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.atomicfile import replace_file
from common.perception.onnx_backend import (
    ONNX_INFO_FILE,
    OnnxError,
    OnnxInfo,
    onnx_session,
    read_onnx,
    read_verified,
)
from common.perception.weights import Manifest, Sha256

INT8_FILE = "model.int8.onnx"
INT8_INFO_FILE = "int8.json"
QUANTISED_OPS = ("Conv",)
REMEDY = "run rangeteach models export-onnx DIR --int8"


class Int8Recipe(BaseModel):
    """How the int8 file was made (recorded in ``int8.json``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    calibration: str = Field(description="where the calibration scans came from")
    scans: int = Field(gt=0, description="calibration scans")
    beams_per_scan: int | None = Field(
        None, gt=0, description="cutouts sampled per scan (DROW3); None: every beam"
    )
    seed: int = Field(0, ge=0, description="of the cutout sample")
    reduce_range: bool = Field(
        True,
        description="7-bit weights: ONNX Runtime's advice for uint8 x int8 on x86 CPUs "
        "without VNNI, whose AVX2 kernels can saturate (DROW3 on an AVX2 EPYC: 17.7 AP0.5 "
        "with 8-bit weights, 22.8 with 7-bit, fp32 22.2; the students unchanged)",
    )
    format: str = "QDQ"
    ops: tuple[str, ...] = QUANTISED_OPS
    activations: str = "uint8, per tensor, MinMax"
    weights: str = "int8, per channel"


class Int8Info(OnnxInfo):
    """``int8.json``: what the int8 file next to a model's weights is."""

    fp32_onnx_sha256: Sha256  # the model.onnx it was quantised from
    recipe: Int8Recipe


class CalibrationReader:
    """ONNX Runtime's ``CalibrationDataReader`` protocol over prepared inputs."""

    def __init__(self, name: str, inputs: Sequence[np.ndarray]) -> None:
        self._feeds: Iterator[np.ndarray] = iter(inputs)
        self._name = name

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._feeds, None)
        return None if x is None else {self._name: np.ascontiguousarray(x, dtype=np.float32)}


def sample_beams(x: np.ndarray, beams: int | None, rng: np.random.Generator) -> np.ndarray:
    """``beams`` rows of cutouts (N, L) drawn without replacement (all when None or N is
    smaller): the calibration sample of one scan."""
    if beams is None or len(x) <= beams:
        return x
    return x[np.sort(rng.choice(len(x), beams, replace=False))]


def quantize_onnx(fp32: bytes, inputs: Sequence[np.ndarray], recipe: Int8Recipe) -> bytes:
    """The int8 QDQ model (bytes) of the fp32 ONNX model ``fp32``, calibrated on ``inputs``
    (each what the network takes for one scan: the polar scan (2, N) or cutouts (N, L))."""
    if not inputs:
        raise OnnxError("int8 calibration needs at least one scan")
    try:
        from onnxruntime.quantization import (  # the optional `onnx` extra
            CalibrationMethod,
            QuantFormat,
            QuantType,
            quantize_static,
        )
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as exc:
        raise OnnxError("int8 needs onnxruntime: pip install 'rangeteach[onnx]'") from exc
    name = onnx_session(fp32, threads=1).get_inputs()[0].name
    rng = np.random.default_rng(recipe.seed)
    feeds = [x if name == "polar" else sample_beams(x, recipe.beams_per_scan, rng) for x in inputs]
    with tempfile.TemporaryDirectory(prefix="rangeteach-int8-") as tmp:
        source, prepared, out = (Path(tmp) / n for n in ("fp32.onnx", "pre.onnx", "int8.onnx"))
        source.write_bytes(fp32)
        # ONNX Runtime's recommended first step: shapes inferred, BatchNorm and other
        # foldable ops folded, so the quantiser sees the graph the CPU provider runs.
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            str(out),
            CalibrationReader(name, feeds),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(recipe.ops),
            per_channel=True,
            reduce_range=recipe.reduce_range,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )
        return out.read_bytes()


def write_int8(
    directory: Path | str, manifest: Manifest, inputs: Sequence[np.ndarray], recipe: Int8Recipe
) -> Int8Info:
    """Quantise ``directory``'s verified ``model.onnx`` into ``model.int8.onnx`` +
    ``int8.json``; ``manifest`` is the directory's (verified) weights manifest."""
    directory = Path(directory)
    fp32 = read_onnx(directory, manifest)
    fp32_info = OnnxInfo.model_validate_json((directory / ONNX_INFO_FILE).read_bytes())
    data = quantize_onnx(fp32, inputs, recipe)
    info = Int8Info(
        weights_sha256=manifest.sha256,
        onnx_sha256=hashlib.sha256(data).hexdigest(),
        opset=fp32_info.opset,
        input=fp32_info.input,
        fp32_onnx_sha256=hashlib.sha256(fp32).hexdigest(),
        recipe=recipe,
    )
    replace_file(directory / INT8_FILE, data)
    replace_file(directory / INT8_INFO_FILE, info.model_dump_json(indent=2).encode())
    return info


def read_int8(directory: Path | str, manifest: Manifest) -> bytes:
    """``directory``'s int8 file, checked against its ``int8.json`` and the weights."""
    directory = Path(directory)
    data, _ = read_verified(
        directory / INT8_FILE, directory / INT8_INFO_FILE, manifest, Int8Info, remedy=REMEDY
    )
    return data


def quantised_ops(model: bytes) -> dict[str, int]:
    """How many nodes of each quantisation op type the ONNX model has (none: a float model)."""
    import onnx  # the optional `onnx` extra

    counts: dict[str, int] = {}
    for node in onnx.load_from_string(model).graph.node:
        if node.op_type in ("QuantizeLinear", "DequantizeLinear", "QLinearConv"):
            counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts
