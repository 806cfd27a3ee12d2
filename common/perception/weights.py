"""The project's weights format, the only one the edge accepts: safetensors + a JSON manifest.

A model is a directory with ``model.safetensors`` (the state_dict: float32 tensors and
int64 BatchNorm counters) and ``manifest.json`` (``Manifest``: what the network is and how
to feed it, plus the sha256 of the weights file). Nothing is ever unpickled. The same two
byte strings travel over the network (``weights_to_bytes`` / ``load_weights_bytes``).

A directory may also hold the network as ONNX (``model.onnx`` + ``onnx.json``,
``common.perception.onnx_backend``). A registry version's manifest names that file
(``Manifest.onnx``: its sha256 and opset), so the manifest's Ed25519 signature
(``common.wire.signing``; ``signature`` is checked there, not here) covers the ONNX file as
it covers the weights.
"""

from __future__ import annotations

import hashlib
import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

import torch
from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    FiniteFloat,
    JsonValue,
    ValidationError,
    model_validator,
)
from safetensors import SafetensorError
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save
from torch import nn

from common.atomicfile import replace_file
from common.data.sensors import LidarSpec
from common.perception.cutout import CutoutParams
from common.perception.models.checkpoints import (
    ArchConfig,
    DRSPAAMParams,
    Network,
    state_dict_mismatch,
)

FORMAT_VERSION: Literal[1] = 1
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"

BeamOrder = Literal["ccw", "cw"]
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
ANGLE_TOLERANCE = 1e-6  # rad, when comparing a scan's or a LiDAR's geometry with a model's


class WeightsError(ValueError):
    """Weights or a manifest that must not be used: corrupt, tampered with or mismatched."""


class ScanGeometry(BaseModel):
    """The LiDAR a model was trained on, in REP-103 angles as the sensor reports them."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    beams: int = Field(ge=2, le=1 << 16)
    angle_min: float = Field(ge=-2 * math.pi, le=2 * math.pi)
    angle_increment: float = Field(gt=0.0)
    fov: float = Field(gt=0.0, le=2 * math.pi + 1e-6)

    @model_validator(mode="after")
    def _fov_matches_beams(self) -> ScanGeometry:
        # Conventions differ on whether the fov ends at the last beam or one beam beyond.
        span = (self.beams - 1) * self.angle_increment
        slack = 1e-3 * self.angle_increment
        if not span - slack <= self.fov <= span + self.angle_increment + slack:
            raise ValueError(
                f"fov {self.fov:.6f} rad does not fit {self.beams} beams at "
                f"{self.angle_increment:.6f} rad (expected {span:.6f} to "
                f"{span + self.angle_increment:.6f})"
            )
        return self

    @classmethod
    def of_lidar(cls, lidar: LidarSpec) -> ScanGeometry:
        """The scans ``lidar`` gives; ValueError for one no model could be trained on."""
        return cls(
            beams=lidar.beams,
            angle_min=lidar.angle_min,
            angle_increment=lidar.angle_increment,
            fov=(lidar.beams - 1) * lidar.angle_increment,  # to the last beam, as angle_max
        )

    def fits(self, other: LidarSpec | ScanGeometry) -> bool:
        """Whether a LiDAR (or another geometry) gives the scans this one describes: the
        same beams at the same bearings (the fov is not compared: conventions differ, see
        the validator)."""
        return (
            self.beams == other.beams
            and abs(self.angle_min - other.angle_min) < ANGLE_TOLERANCE
            and abs(self.angle_increment - other.angle_increment) < ANGLE_TOLERANCE
        )

    def describe(self) -> str:
        return (
            f"{self.beams} beams from {self.angle_min:.6f} rad every {self.angle_increment:.6f} rad"
        )


class ModelInfo(BaseModel):
    """Everything a manifest says about a model that its author provides."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    arch: ArchConfig
    cutout: CutoutParams = CutoutParams()
    # DROW3 stacks the newest T scans; DR-SPAAM was trained on sequences of T and streams.
    num_scans: int = Field(default=1, ge=1, le=64)  # bounded: each is a scan kept in memory
    # SPEC section 1: the released networks saw beams clockwise (the DROW frame): "cw".
    beam_order: BeamOrder
    scan_geometry: ScanGeometry | None = None  # None: not tied to one sensor
    training: dict[str, JsonValue] = Field(default_factory=dict)  # data summary, free form
    metrics: dict[str, FiniteFloat] = Field(default_factory=dict)
    parent: str | None = Field(default=None, min_length=1, max_length=200)  # version or sha

    @model_validator(mode="after")
    def _cutout_fits_arch(self) -> ModelInfo:
        p = self.arch.root
        if isinstance(p, DRSPAAMParams) and p.num_pts != self.cutout.num_cutout_pts:
            raise ValueError(
                f"DR-SPAAM num_pts {p.num_pts} differs from num_cutout_pts "
                f"{self.cutout.num_cutout_pts}: the attention kernel is sized by the cutout"
            )
        return self


class OnnxFile(BaseModel):
    """The ONNX file of the network beside the weights, as a manifest names it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sha256: Sha256
    opset: int = Field(ge=1)


class Manifest(ModelInfo):
    """``manifest.json``: a model's description and the sha256 of its weights file (and of
    its ONNX file, where it has one)."""

    format_version: Literal[1] = FORMAT_VERSION
    created_at: AwareDatetime
    sha256: Sha256
    # The Ed25519 signature of this manifest without the field (common.wire.signing).
    signature: str | None = None
    # Added after signatures: left out of the JSON when None, so that a manifest signed
    # before the field existed has the same signed bytes, and readers of before it still
    # read manifests without an ONNX file.
    onnx: OnnxFile | None = Field(default=None, exclude_if=lambda value: value is None)


class WeightsPayload(NamedTuple):
    """A model as the two byte strings of its files."""

    manifest: bytes  # manifest.json
    weights: bytes  # model.safetensors


def weights_to_bytes(
    model: nn.Module, info: ModelInfo, *, created_at: datetime | None = None
) -> WeightsPayload:
    """Serialise ``model`` (which must be the architecture ``info.arch`` says)."""
    state = _float32_state(model)
    expected = info.arch.build().state_dict()
    problem = state_dict_mismatch(info.arch, expected, state, check_dtypes=True)
    if problem:
        raise WeightsError(f"the model {problem}")
    weights = safetensors_save(state)
    manifest = Manifest(
        **dict(info),
        created_at=created_at or datetime.now(UTC),
        sha256=hashlib.sha256(weights).hexdigest(),
    )
    return WeightsPayload(manifest.model_dump_json(indent=2).encode(), weights)


def save_weights(
    directory: Path | str,
    model: nn.Module,
    info: ModelInfo,
    *,
    created_at: datetime | None = None,
    overwrite: bool = False,
) -> Manifest:
    """Write ``directory/{model.safetensors, manifest.json}``, each file atomically."""
    directory = Path(directory)
    payload = weights_to_bytes(model, info, created_at=created_at)
    manifest_path = directory / MANIFEST_FILE
    if manifest_path.exists() and not overwrite:
        raise FileExistsError(f"{directory} already holds a model (pass overwrite=True)")
    directory.mkdir(parents=True, exist_ok=True)
    # Weights first: a reader between the two renames finds new weights under the old
    # manifest, whose sha256 rejects them, never a manifest describing absent weights.
    replace_file(directory / WEIGHTS_FILE, payload.weights)
    replace_file(manifest_path, payload.manifest)
    return parse_manifest(payload.manifest)


def read_manifest(directory: Path | str) -> Manifest:
    """The manifest alone (cheap: the weights are not read)."""
    return parse_manifest((Path(directory) / MANIFEST_FILE).read_bytes())


def load_weights(
    directory: Path | str, *, expected_sha256: str | None = None
) -> tuple[Network, Manifest]:
    """A verified eval-mode network and its manifest; WeightsError if anything is off."""
    directory = Path(directory)
    return load_weights_bytes(
        (directory / MANIFEST_FILE).read_bytes(),
        (directory / WEIGHTS_FILE).read_bytes(),
        expected_sha256=expected_sha256,
    )


def load_weights_bytes(
    manifest_bytes: bytes, weights_bytes: bytes, *, expected_sha256: str | None = None
) -> tuple[Network, Manifest]:
    """``load_weights`` for the files' contents (e.g. as received over the network)."""
    manifest = parse_manifest(manifest_bytes)
    actual = hashlib.sha256(weights_bytes).hexdigest()
    if actual != manifest.sha256:
        raise WeightsError(
            f"weights sha256 {actual} differs from the manifest's {manifest.sha256}: "
            "corrupt or replaced file"
        )
    if expected_sha256 is not None and actual != expected_sha256.lower():
        raise WeightsError(f"weights sha256 {actual} is not the expected {expected_sha256}")
    return network_of(manifest, weights_bytes), manifest


def network_of(manifest: Manifest, weights_bytes: bytes) -> Network:
    """The network ``manifest`` describes with the weights of ``weights_bytes``, which the
    caller has checked against the manifest's sha256; WeightsError if they do not fit."""
    try:
        state = safetensors_load(weights_bytes)
    except SafetensorError as exc:
        raise WeightsError(f"unreadable safetensors data: {exc}") from exc
    return _network(manifest.arch, state)


def verify_onnx(manifest: Manifest, data: bytes) -> None:
    """Return if ``data`` is the ONNX file ``manifest`` names; WeightsError otherwise."""
    if manifest.onnx is None:
        raise WeightsError("an ONNX file the manifest does not name: its bytes are not signed")
    actual = hashlib.sha256(data).hexdigest()
    if actual != manifest.onnx.sha256:
        raise WeightsError(
            f"ONNX sha256 {actual} differs from the manifest's {manifest.onnx.sha256}: "
            "corrupt or replaced file"
        )


def parse_manifest(data: bytes) -> Manifest:
    try:
        raw = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"manifest is not JSON: {exc}") from exc
    if not isinstance(raw, dict):
        raise WeightsError("manifest must be a JSON object")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        raise WeightsError(
            f"manifest format_version {version!r} is not supported (this version reads "
            f"{FORMAT_VERSION})"
        )
    arch = raw.get("arch")
    if isinstance(arch, dict) and arch.get("arch") == "student" and "window" not in arch:
        # Written before the student sampled its context at metric offsets: the same
        # tensors, trained for other features, would load and detect nonsense.
        raise WeightsError(
            "a student from before metric context sampling (its arch has no 'window'): "
            "retrain it with this version"
        )
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        raise WeightsError(f"invalid manifest: {_describe(exc)}") from exc


def _network(arch: ArchConfig, state: dict[str, torch.Tensor]) -> Network:
    network = arch.build()
    problem = state_dict_mismatch(arch, network.state_dict(), state, check_dtypes=True)
    if problem:
        raise WeightsError(f"the weights {problem}")
    network.load_state_dict(state, strict=True)
    return network.eval()


def _float32_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state_dict as the format stores it: CPU, contiguous, floats as float32."""
    return {
        key: (t.float() if t.is_floating_point() else t).detach().cpu().contiguous()
        for key, t in model.state_dict().items()
    }


def _describe(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(part) for part in err['loc']) or 'manifest'}: {err['msg']}"
        for err in exc.errors()
    )
