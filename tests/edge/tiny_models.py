"""Tiny signed models for the edge tests: a fresh DROW3 in the project's weights format."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.perception.models import DROW3
from common.perception.models.checkpoints import ArchConfig
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    ModelInfo,
    ScanGeometry,
    parse_manifest,
    weights_to_bytes,
)
from common.wire.signing import sign_manifest


@dataclass(frozen=True)
class TinyModel:
    manifest: bytes  # manifest.json as the trainer would serve it
    weights: bytes  # model.safetensors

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
) -> TinyModel:
    """A fresh DROW3 (seeded), signed with ``key`` unless it is None.

    ``poisoned``: its classifier head is NaN, well-formed weights that detect nothing sane.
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
    if key is not None:
        manifest = sign_manifest(manifest, key)
    return TinyModel(manifest.model_dump_json(indent=2).encode(), payload.weights)
