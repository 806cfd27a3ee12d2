"""``rangeteach models``: detector weights in the project's format.

The registry actions (``list``, ``show``, ``rollback``, ``pin``, ``unpin``) query a
trainer's model registry over Zenoh (``common.models.registry_cli``).

``import-reference`` converts a checkpoint released with the paper's code (a torch pickle,
read with ``weights_only``: it cannot run code) into a weights directory
(``model.safetensors`` + ``manifest.json``), the only format the edge accepts.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Literal, get_args

from common.perception.cutout import CutoutParams
from common.perception.models.checkpoints import (
    ARCH_NAMES,
    ArchConfig,
    DRSPAAMParams,
    load_state,
    read_reference_checkpoint,
)
from common.perception.weights import BeamOrder, Manifest, ModelInfo, ScanGeometry, save_weights
from common.wire.registry_client import register_actions as register_registry_actions

ReleaseDataset = Literal["drow", "jrdb"]


def release_geometry(dataset: ReleaseDataset) -> ScanGeometry:
    """The scans the release trained on, with the angles its data handles assign."""
    if dataset == "drow":
        # SICK S300: 450 beams 0.5 degrees apart, centred on straight ahead.
        inc = math.radians(0.5)
        return ScanGeometry(beams=450, angle_min=-224.5 * inc, angle_increment=inc, fov=450 * inc)
    # JRDB's merged scan: linspace(-pi, pi, 1091), so the first and last beams meet.
    return ScanGeometry(
        beams=1091, angle_min=-math.pi, angle_increment=2 * math.pi / 1090, fov=2 * math.pi
    )


def release_cutout(arch: ArchConfig) -> CutoutParams:
    """The release configs' cutouts (DR-SPAAM's points follow its attention kernel)."""
    p = arch.root
    return (
        CutoutParams(num_cutout_pts=p.num_pts) if isinstance(p, DRSPAAMParams) else CutoutParams()
    )


def release_num_scans(arch: ArchConfig) -> int:
    """DROW3 sees 1 scan; DR-SPAAM was trained on sequences of 10."""
    return 10 if isinstance(arch.root, DRSPAAMParams) else 1


def import_reference(
    checkpoint: Path,
    out: Path,
    arch: ArchConfig,
    *,
    beam_order: BeamOrder = "cw",
    num_scans: int | None = None,
    trained_on: ReleaseDataset | None = None,
    overwrite: bool = False,
) -> Manifest:
    """Convert one release checkpoint; the manifest records where it came from."""
    source = read_reference_checkpoint(checkpoint)
    network = load_state(arch, source.model_state, str(checkpoint))
    training: dict[str, Any] = {
        "imported_from": {
            "file": checkpoint.name,
            "sha256": source.sha256,
            "epoch": source.epoch,
            "step": source.step,
        }
    }
    if trained_on is not None:
        training["dataset"] = trained_on
    info = ModelInfo(
        arch=arch,
        cutout=release_cutout(arch),
        num_scans=release_num_scans(arch) if num_scans is None else num_scans,
        beam_order=beam_order,
        scan_geometry=None if trained_on is None else release_geometry(trained_on),
        training=training,
    )
    return save_weights(out, network, info, overwrite=overwrite)


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "models", help="manage detector weights", description=__doc__
    )
    actions = parser.add_subparsers(dest="models_command", required=True, metavar="ACTION")
    imp: argparse.ArgumentParser = actions.add_parser(
        "import-reference",
        help="convert a checkpoint released with the paper's code",
        description="Convert a release checkpoint (DROW3 or DR-SPAAM) to a weights directory.",
    )
    imp.add_argument("checkpoint", type=Path, metavar="CKPT", help="release .pth file")
    imp.add_argument("--arch", choices=ARCH_NAMES, required=True)
    imp.add_argument("--out", type=Path, required=True, help="weights directory to write")
    arch = imp.add_argument_group("architecture (the release config's model.kwargs)")
    arch.add_argument("--dropout", type=float)
    arch.add_argument("--num-pts", type=int, help="DR-SPAAM")
    arch.add_argument("--alpha", type=float, help="DR-SPAAM")
    arch.add_argument("--embedding-length", type=int, help="DR-SPAAM")
    arch.add_argument("--window-size", type=int, help="DR-SPAAM (JRDB config: 17)")
    arch.add_argument(
        "--panoramic-scan", action=argparse.BooleanOptionalAction, help="DR-SPAAM (JRDB config)"
    )
    imp.add_argument(
        "--beam-order",
        choices=get_args(BeamOrder),
        default="cw",
        help="beam order it was trained with (default cw: the release's DROW frame)",
    )
    imp.add_argument("--num-scans", type=int, help="scans per input (default 1, DR-SPAAM 10)")
    imp.add_argument(
        "--trained-on", choices=get_args(ReleaseDataset), help="record that dataset's LiDAR"
    )
    imp.add_argument("--overwrite", action="store_true", help="replace a model in --out")
    imp.set_defaults(run=_run_import)
    register_registry_actions(actions)


def _arch_from_args(args: argparse.Namespace) -> ArchConfig:
    names = ("dropout", "num_pts", "alpha", "embedding_length", "window_size", "panoramic_scan")
    given = {name: getattr(args, name) for name in names if getattr(args, name) is not None}
    return ArchConfig.of(args.arch, **given)


def _run_import(args: argparse.Namespace) -> int:
    manifest = import_reference(
        args.checkpoint,
        args.out,
        _arch_from_args(args),
        beam_order=args.beam_order,
        num_scans=args.num_scans,
        trained_on=args.trained_on,
        overwrite=args.overwrite,
    )
    summary = {"out": str(args.out), "arch": manifest.arch.model_dump(), "sha256": manifest.sha256}
    print(json.dumps(summary, indent=2))
    return 0
