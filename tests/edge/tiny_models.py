"""Tiny signed models for the edge tests: a fresh DROW3 in the project's weights format, and
edited copies of the shipped model (worse, no worse, collapsed) for probation."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.perception.models import DROW3
from common.perception.models.checkpoints import ArchConfig
from common.perception.onnx_backend import OPSET, export_onnx
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    ModelInfo,
    OnnxFile,
    ScanGeometry,
    load_weights,
    parse_manifest,
    weights_to_bytes,
)
from common.wire.signing import sign_manifest


@dataclass(frozen=True)
class TinyModel:
    manifest: bytes  # manifest.json as the trainer would serve it
    weights: bytes  # model.safetensors
    onnx: bytes | None = None  # model.onnx, where the bundle carries it

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.weights).hexdigest()

    def write(self, directory: Path) -> Path:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / MANIFEST_FILE).write_bytes(self.manifest)
        (directory / WEIGHTS_FILE).write_bytes(self.weights)
        return directory


def tiny_model(
    seed: int,
    key: Ed25519PrivateKey | None,
    *,
    geometry: ScanGeometry | None = None,
    poisoned: bool = False,
    onnx: bool = False,
) -> TinyModel:
    """A fresh DROW3 (seeded), signed with ``key`` unless it is None.

    ``poisoned``: its classifier head is NaN, well-formed weights that detect nothing sane.
    ``onnx``: with its ONNX file, named in the manifest as the trainer's registry does.
    """
    torch.manual_seed(seed)
    network = DROW3().eval()
    if poisoned:
        with torch.no_grad():
            for parameter in network.conv_cls.parameters():
                parameter.fill_(float("nan"))
    info = ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw", scan_geometry=geometry)
    payload = weights_to_bytes(network, info)
    manifest = parse_manifest(payload.manifest)
    exported = export_onnx(network) if onnx else None
    if exported is not None:
        record = OnnxFile(sha256=hashlib.sha256(exported).hexdigest(), opset=OPSET)
        manifest = manifest.model_copy(update={"onnx": record})
    if key is not None:
        manifest = sign_manifest(manifest, key)
    return TinyModel(manifest.model_dump_json(indent=2).encode(), payload.weights, exported)


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"


def edited(
    key: Ed25519PrivateKey | None, edit: Callable[[DROW3], None], model_dir: Path = SHIPPED
) -> TinyModel:
    """The DROW3 of ``model_dir`` with ``edit`` applied to it, signed with ``key``."""
    network, manifest = load_weights(model_dir)
    assert isinstance(network, DROW3)
    with torch.no_grad():
        edit(network)
    info = ModelInfo(**{name: getattr(manifest, name) for name in ModelInfo.model_fields})
    payload = weights_to_bytes(network, info)
    signed = parse_manifest(payload.manifest)
    if key is not None:
        signed = sign_manifest(signed, key)
    return TinyModel(signed.model_dump_json(indent=2).encode(), payload.weights)


def _bias(layer: torch.nn.Conv1d) -> torch.Tensor:
    assert layer.bias is not None
    return layer.bias


def nudged(by: float = 1e-6) -> Callable[[DROW3], None]:
    """Other bytes (so another sha256), the same detections to the last digit shown."""

    def edit(network: DROW3) -> None:
        _bias(network.conv_cls).add_(by)

    return edit


def displaced(network: DROW3) -> None:
    """Every detection about 1.4 m from where the person is: confident and wrong."""
    _bias(network.conv_reg).add_(1.0)


def collapsed(network: DROW3) -> None:
    """Scores of about 1e-13 on every scan: a version that has stopped seeing people."""
    network.conv_cls.weight.zero_()
    _bias(network.conv_cls).fill_(-30.0)


STUDENT = SHIPPED.parents[1] / "student-drow-like" / "model"


def student(key: Ed25519PrivateKey, geometry: ScanGeometry, *, nudge: float = 0.0) -> TinyModel:
    """The shipped student for ``geometry``, its weights nudged by ``nudge`` (other bytes: a
    version of its own), signed with ``key``: a few ms a scan on one core, where a DROW3
    takes about a hundred times that (tests that need many scans fast)."""
    network, manifest = load_weights(STUDENT)
    with torch.no_grad():
        next(network.parameters()).add_(nudge)
    fields = {name: getattr(manifest, name) for name in ModelInfo.model_fields}
    payload = weights_to_bytes(network, ModelInfo(**{**fields, "scan_geometry": geometry}))
    signed = sign_manifest(parse_manifest(payload.manifest), key)
    return TinyModel(signed.model_dump_json(indent=2).encode(), payload.weights)
