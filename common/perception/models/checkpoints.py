"""Architectures by name, and the paper's release checkpoints (SPEC section 3).

A release checkpoint is a torch pickle of ``{epoch, step, model_state, optimizer_state}``.
It is read with ``torch.load(weights_only=True)``: tensors and plain containers only, so
a checkpoint from anywhere cannot run code. The project's own format is in
``common.perception.weights``; this module only reads the release's.
"""

from __future__ import annotations

import hashlib
import io
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import torch
from pydantic import BaseModel, ConfigDict, Field, RootModel, field_validator

from common.perception.models.dr_spaam import DRSPAAM
from common.perception.models.drow3 import DROW3
from common.perception.models.student import MAX_STAGES, Student

ArchName = Literal["drow3", "dr_spaam", "student"]
ARCH_NAMES: tuple[ArchName, ...] = get_args(ArchName)
RELEASE_ARCH_NAMES: tuple[ArchName, ...] = ("drow3", "dr_spaam")  # the paper released these
Network = DROW3 | DRSPAAM | Student
CutoutNetwork = DROW3 | DRSPAAM  # the release's networks, fed a cutout per beam
# What a network takes per scan: DROW3 and DR-SPAAM a cutout per beam, the student the
# scan itself in polar form (ranges and bearings).
NetworkInput = Literal["cutouts", "polar"]

# Keys only DR-SPAAM (the student) has: they tell the architectures apart in a state_dict.
DR_SPAAM_MARKER = "gate.conv.0.weight"
STUDENT_MARKER = "stem.0.0.weight"


class CheckpointError(ValueError):
    """A release checkpoint that cannot be used as it is."""


MAX_CUTOUT_POINTS = 512


class DROW3Params(BaseModel):
    """DROW3's constructor arguments, with the release's names and defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    arch: Literal["drow3"] = "drow3"
    dropout: float = Field(default=0.5, ge=0.0, lt=1.0)


class DRSPAAMParams(BaseModel):
    """DR-SPAAM's constructor arguments (release defaults; JRDB: window 17, panoramic)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    arch: Literal["dr_spaam"] = "dr_spaam"
    dropout: float = Field(default=0.5, ge=0.0, lt=1.0)
    # Upper bounds: a manifest names the network to build, so none may ask for gigabytes.
    num_pts: int = Field(default=56, ge=8, le=MAX_CUTOUT_POINTS)
    alpha: float = Field(default=0.5, ge=0.0, le=1.0)
    embedding_length: int = Field(default=128, ge=1, le=1024)
    window_size: int = Field(default=7, ge=1, le=64)
    panoramic_scan: bool = False

    @field_validator("num_pts")
    @classmethod
    def _pools_evenly(cls, value: int) -> int:
        # The attention kernel is ceil(num_pts / 4) wide but two max-pools leave
        # floor(num_pts / 4) values: they agree only for multiples of 4.
        if value % 4:
            raise ValueError(f"num_pts must be a multiple of 4, got {value}")
        return value


class StudentParams(BaseModel):
    """The student's arguments (``common.perception.models.student``); width is the family's
    knob: channels at full resolution, the multiply-adds grow about as its square."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    arch: Literal["student"] = "student"
    width: int = Field(default=16, ge=4, le=256)
    context: int = Field(default=8, ge=1, le=64, description="points sampled each side of the ray")
    stages: int = Field(default=4, ge=1, le=MAX_STAGES, description="stride-2 levels")
    depth_clip: float = Field(default=1.0, gt=0.0, description="m, relative depths clip here")
    window: float = Field(
        default=1.0, gt=0.0, le=10.0, description="m across the ray the context points span"
    )


ArchParams = DROW3Params | DRSPAAMParams | StudentParams


class ArchConfig(RootModel[Annotated[ArchParams, Field(discriminator="arch")]]):
    """An architecture and its arguments, e.g. ``{"arch": "dr_spaam", "window_size": 17}``.

    Unknown arguments are rejected; missing ones take the release's defaults.
    """

    model_config = ConfigDict(frozen=True)

    @classmethod
    def of(cls, arch: str, **kwargs: Any) -> ArchConfig:
        return cls.model_validate({"arch": arch, **kwargs})

    @property
    def name(self) -> ArchName:
        return self.root.arch

    @property
    def kwargs(self) -> dict[str, Any]:
        """The constructor arguments, defaults filled in."""
        return self.root.model_dump(exclude={"arch"})

    @property
    def network_input(self) -> NetworkInput:
        return "polar" if isinstance(self.root, StudentParams) else "cutouts"

    def build(self) -> Network:
        """A freshly initialised network (training mode, as torch builds it)."""
        p = self.root
        if isinstance(p, DROW3Params):
            return DROW3(dropout=p.dropout)
        if isinstance(p, StudentParams):
            return Student(
                width=p.width,
                context=p.context,
                stages=p.stages,
                depth_clip=p.depth_clip,
                window=p.window,
            )
        return DRSPAAM(
            dropout=p.dropout,
            num_pts=p.num_pts,
            alpha=p.alpha,
            embedding_length=p.embedding_length,
            window_size=p.window_size,
            panoramic_scan=p.panoramic_scan,
        )


def build_model(arch: str, **kwargs: Any) -> Network:
    """``build_model("dr_spaam", window_size=17, panoramic_scan=True)``."""
    return ArchConfig.of(arch, **kwargs).build()


@dataclass(frozen=True)
class ReferenceCheckpoint:
    """What a release checkpoint holds that this project uses (the optimiser is dropped)."""

    model_state: dict[str, torch.Tensor]
    epoch: int | None
    step: int | None
    sha256: str  # of the file's bytes


def read_reference_checkpoint(path: Path | str) -> ReferenceCheckpoint:
    """Read a release checkpoint safely onto the CPU; CheckpointError if it is not one."""
    data = Path(path).read_bytes()
    try:
        content = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as exc:  # torch reports malformed files with whatever its parser hits
        raise CheckpointError(f"{path}: {_load_failure(exc)}") from exc
    if not isinstance(content, Mapping):
        raise CheckpointError(
            f"{path}: expected a dict with 'model_state', got {type(content).__name__}"
        )
    if "model_state" not in content:
        raise CheckpointError(
            f"{path}: no 'model_state' in it (keys: {_brief(sorted(map(str, content)))})"
        )
    return ReferenceCheckpoint(
        model_state=_as_state_dict(content["model_state"], path),
        epoch=_optional_int(content.get("epoch")),
        step=_optional_int(content.get("step")),
        sha256=hashlib.sha256(data).hexdigest(),
    )


def load_state(config: ArchConfig, state: Mapping[str, torch.Tensor], source: str) -> Network:
    """A network of ``config`` with ``state`` loaded strictly, in eval mode."""
    network = config.build()
    problem = state_dict_mismatch(config, network.state_dict(), state)
    if problem:
        raise CheckpointError(f"{source} {problem}")
    network.load_state_dict(state, strict=True)
    return network.eval()


def from_reference_checkpoint(path: Path | str, arch: str, **arch_kwargs: Any) -> Network:
    """A release checkpoint as an eval-mode network.

    ``arch_kwargs`` are the release config's ``model.kwargs`` (its names and defaults),
    e.g. ``from_reference_checkpoint(p, "dr_spaam", window_size=17, panoramic_scan=True)``.
    """
    config = ArchConfig.of(arch, **arch_kwargs)
    checkpoint = read_reference_checkpoint(path)
    return load_state(config, checkpoint.model_state, str(path))


def state_dict_mismatch(
    config: ArchConfig,
    expected: Mapping[str, torch.Tensor],
    given: Mapping[str, torch.Tensor],
    *,
    check_dtypes: bool = False,
) -> str | None:
    """Why ``given`` does not load into a ``config`` network whose state is ``expected``.

    Missing and unexpected keys and shape (and optionally dtype) mismatches, each briefly;
    None when it loads.
    """
    common = sorted(expected.keys() & given.keys())
    missing = sorted(expected.keys() - given.keys())
    unexpected = sorted(given.keys() - expected.keys())
    shapes = [
        f"{key} {tuple(given[key].shape)} instead of {tuple(expected[key].shape)}"
        for key in common
        if given[key].shape != expected[key].shape
    ]
    dtypes = [
        f"{key} {given[key].dtype} instead of {expected[key].dtype}"
        for key in common
        if check_dtypes and given[key].dtype != expected[key].dtype
    ]
    problems = [
        f"{len(items)} {what} ({_brief(items)})"
        for what, items in (
            ("missing keys", missing),
            ("unexpected keys", unexpected),
            ("shape mismatches", shapes),
            ("dtype mismatches", dtypes),
        )
        if items
    ]
    if not problems:
        return None
    guess = guess_arch(given)
    hint = f" (it looks like a {guess} network)" if guess != config.name else ""
    return f"does not fit {config.name} {config.kwargs}: {'; '.join(problems)}{hint}"


def guess_arch(state: Mapping[str, object]) -> ArchName:
    if STUDENT_MARKER in state:
        return "student"
    return "dr_spaam" if DR_SPAAM_MARKER in state else "drow3"


def _brief(items: Iterable[str], limit: int = 3) -> str:
    items = list(items)
    shown = ", ".join(items[:limit])
    return shown if len(items) <= limit else f"{shown} and {len(items) - limit} more"


def _load_failure(exc: Exception) -> str:
    """Why torch.load refused a file, without its advice to turn weights_only off."""
    message = str(exc)
    forbidden = re.search(r"Unsupported global: GLOBAL (\S+)", message)
    if forbidden:
        return (
            f"refused to unpickle {forbidden.group(1)}: a checkpoint may hold only tensors "
            "and plain containers (read with weights_only)"
        )
    detail = message.split("WeightsUnpickler error:")[-1].strip().split("\n")[0][:160]
    return f"not a PyTorch checkpoint ({type(exc).__name__}{': ' if detail else ''}{detail})"


def _as_state_dict(value: object, path: Path | str) -> dict[str, torch.Tensor]:
    if not isinstance(value, Mapping):
        raise CheckpointError(f"{path}: model_state is a {type(value).__name__}, not a dict")
    bad = [str(k) for k, v in value.items() if not (isinstance(k, str) and torch.is_tensor(v))]
    if bad:
        raise CheckpointError(f"{path}: model_state entries that are not tensors: {_brief(bad)}")
    return dict(value)


def _optional_int(value: object) -> int | None:
    """epoch and step are informative only: anything but an int counts as absent."""
    return value if isinstance(value, int) and not isinstance(value, bool) else None
