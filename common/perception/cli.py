"""The perception room's commands: ``rangeteach eval`` and ``rangeteach models import-reference``.

``eval`` scores a model on recorded datasets (``evaluate_files`` and ``summary`` serve the
demo and the experiments too). ``import-reference`` converts a checkpoint released with the
paper's code (a torch pickle, read with ``weights_only``: it cannot run code) into a weights
directory (``model.safetensors`` + ``manifest.json``), the only format the edge accepts.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from functools import partial
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from common.data.frame import Frame, GroundTruth, Scan
from common.data.recording import read_recording
from common.data.ros.topics import TopicMapping, add_topic_arguments, mapping_from_args
from common.perception.calibration import quantize_directory
from common.perception.cutout import CutoutParams
from common.perception.detector import (
    Detector,
    LoadedModel,
    Precision,
    load_model,
)
from common.perception.evaluation import (
    REPORT_RADII,
    EvalResult,
    evaluate,
    evaluate_by_distance,
    filter_visible,
    stack_detections,
    stack_truth,
)
from common.perception.int8 import INT8_FILE, INT8_INFO_FILE, Int8Recipe
from common.perception.models.checkpoints import (
    RELEASE_ARCH_NAMES,
    ArchConfig,
    DRSPAAMParams,
    load_state,
    read_reference_checkpoint,
)
from common.perception.onnx_backend import BEAMS_AXIS, ONNX_FILE, ONNX_INFO_FILE, OPSET, write_onnx
from common.perception.weights import (
    BeamOrder,
    Manifest,
    ModelInfo,
    ScanGeometry,
    save_weights,
)

EVAL_DESCRIPTION = """\
``rangeteach eval``: a model's AP0.3, AP0.5, peak F1 and EER on recorded datasets.

Every file is one sensor stream: it gets a fresh detector (what a multi-scan model keeps
of earlier scans never crosses files; a keyframe is seen after its history). People count
as ground truth when the LiDAR sees them (SPEC 7).
"""

log = logging.getLogger("rangeteach.eval")


def detect_frames(
    model: LoadedModel, frames: Iterable[Frame]
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[GroundTruth]]:
    """Run one stream through a fresh detector; keep frames that carry ground truth."""
    detector = Detector(model)
    detections, truths = [], []
    for frame in frames:
        out = detector.detect_frame(frame)
        if frame.truth is not None:
            detections.append((out.xy, out.scores))
            truths.append(frame.truth)
    return detections, truths


def evaluate_files(
    model: LoadedModel, files: Sequence[Path], topics: TopicMapping | None = None
) -> tuple[dict[str, EvalResult], dict[str, EvalResult], int]:
    """Curves per radius ("AP0.3", "AP0.5"), per distance band at 0.5 m, and frame count.

    ``files`` are any recordings (``common.data.recording``); ``topics`` map a ROS bag's.
    """
    return evaluate_streams(model, (read_recording(path, topics) for path in files))


def evaluate_streams(
    model: LoadedModel, streams: Iterable[Iterable[Frame]]
) -> tuple[dict[str, EvalResult], dict[str, EvalResult], int]:
    """``evaluate_files`` on streams of frames (each one sensor stream, a fresh detector)."""
    detections: list[tuple[np.ndarray, np.ndarray]] = []
    truths: list[GroundTruth] = []
    for frames in streams:
        d, t = detect_frames(model, frames)
        detections += d
        truths += t
    if not truths:
        raise ValueError("no frame in these streams has ground truth to evaluate against")
    dets = stack_detections(detections)
    gts = filter_visible(*stack_truth(truths))
    curves = {f"AP{r:g}": evaluate(*dets, *gts, radius=r) for r in REPORT_RADII}
    bands = evaluate_by_distance(*dets, *gts, radius=0.5)
    return curves, bands, len(truths)


def percent(value: float) -> float | None:
    """In percent; None (JSON null) where undefined, e.g. a distance band with nobody in it."""
    return round(100.0 * value, 2) if math.isfinite(value) else None


def summary(curves: dict[str, EvalResult], bands: dict[str, EvalResult]) -> dict[str, Any]:
    at_05 = curves["AP0.5"]
    return {
        **{name: percent(c.ap) for name, c in curves.items()},
        "peak_F1": percent(at_05.peak_f1),
        "EER": percent(at_05.eer),
        "AP0.5_by_distance": {name: percent(c.ap) for name, c in bands.items()},
    }


def register_eval(subparsers: Any) -> None:
    """Add ``rangeteach eval``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "eval", help="evaluate a model on datasets with ground truth", description=EVAL_DESCRIPTION
    )
    parser.add_argument("--model", type=Path, required=True, help="weights directory")
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        required=True,
        help="recordings with ground truth: rangeteach MCAP, rosbag2, ROS 1 .bag",
    )
    parser.add_argument("--plot", type=Path, help="write the precision-recall curves here")
    parser.add_argument(
        "--precision",
        choices=get_args(Precision),
        default="auto",
        help="inference path: auto (bf16 where the CPU has it), fp32, bf16, eager (reference), "
        "onnx (ONNX Runtime), onnx-int8 (its int8 file: models export-onnx --int8)",
    )
    add_topic_arguments(parser)
    parser.set_defaults(run=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    model = load_model(args.model, precision=args.precision)
    started = time.perf_counter()
    curves, bands, frames = evaluate_files(model, args.data, mapping_from_args(args))
    log.info("evaluated %d frames in %.1f s", frames, time.perf_counter() - started)
    print(json.dumps({"model": model.version, "frames": frames, **summary(curves, bands)}))
    if args.plot is not None:
        # Plotting needs matplotlib, an extra (rangeteach[trainer] or [sim]).
        from common.perception.evaluation_plot import plot_pr

        plot_pr(curves, args.plot, title=f"{args.model.name} on {len(args.data)} file(s)")
    return 0


# ---------------------------------------------------------------- models import-reference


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


def register_import_reference(actions: Any) -> None:
    """Add ``import-reference`` to ``rangeteach models``' actions."""
    imp: argparse.ArgumentParser = actions.add_parser(
        "import-reference",
        help="convert a checkpoint released with the paper's code",
        description="Convert a release checkpoint (DROW3 or DR-SPAAM) to a weights directory.",
    )
    imp.add_argument("checkpoint", type=Path, metavar="CKPT", help="release .pth file")
    imp.add_argument("--arch", choices=RELEASE_ARCH_NAMES, required=True)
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


# Simulated calibration scans (seed, count); common/cli.py gives common.sim's, which this
# room may not import.
ScanSource = Callable[[int, int], Sequence[Scan]]
CALIBRATION_SCANS = 32
CALIBRATION_SEED = 5  # places no bench or test holds out


def register_export_onnx(actions: Any, simulated: ScanSource | None = None) -> None:
    """Add ``export-onnx`` to ``rangeteach models``' actions; ``simulated`` gives the
    default int8 calibration scans."""
    exp: argparse.ArgumentParser = actions.add_parser(
        "export-onnx",
        help="write DIR/model.onnx for ONNX Runtime, TensorRT or OpenVINO (and int8)",
        description=(
            f"Export a weights directory's network (DROW3 or the student) to DIR/{ONNX_FILE} "
            f"and DIR/{ONNX_INFO_FILE}: opset {OPSET}, the beam count a dynamic axis "
            f"'{BEAMS_AXIS}' (any LiDAR), the sigmoid included, cutouts and NMS left to the "
            "caller. The edge's precision: onnx then runs that file. With --int8, also "
            f"DIR/{INT8_FILE} and DIR/{INT8_INFO_FILE} (static QDQ, common.perception.int8) "
            "for precision: onnx-int8, calibrated on simulated jrdb-like scans or on "
            "--calibration recordings (the robot's own are best)."
        ),
    )
    exp.add_argument("model", type=Path, metavar="DIR", help="weights directory")
    exp.add_argument("--int8", action="store_true", help="also write the int8 file")
    exp.add_argument(
        "--calibration",
        type=Path,
        nargs="+",
        help="recordings whose scans calibrate int8 (default: simulated jrdb-like places)",
    )
    exp.add_argument("--calibration-scans", type=int, default=CALIBRATION_SCANS)
    exp.add_argument(
        "--full-range",
        action="store_true",
        help="8-bit weights, only for CPUs with VNNI (default 7-bit: AVX2 kernels saturate)",
    )
    exp.set_defaults(run=partial(_run_export_onnx, simulated=simulated))


def _run_export_onnx(args: argparse.Namespace, simulated: ScanSource | None) -> int:
    if args.int8 and args.calibration_scans <= 0:
        raise ValueError(f"--calibration-scans must be positive, got {args.calibration_scans}")
    info = write_onnx(args.model)
    written: dict[str, Any] = {"out": str(args.model / ONNX_FILE), **info.model_dump(mode="json")}
    if args.int8:
        scans, where = calibration_scans(args.calibration, args.calibration_scans, simulated)
        recipe = Int8Recipe(calibration=where, scans=len(scans), reduce_range=not args.full_range)
        int8 = quantize_directory(args.model, scans, recipe)
        written["int8"] = {"out": str(args.model / INT8_FILE), **int8.model_dump(mode="json")}
    print(json.dumps(written))
    return 0


def calibration_scans(
    files: Sequence[Path] | None, count: int, simulated: ScanSource | None
) -> tuple[Sequence[Scan], str]:
    """The int8 calibration scans (from ``files``, else simulated) and where they came from."""
    if files is not None:
        return recorded_scans(files, count)
    if simulated is None:
        raise ValueError("no calibration scans: give --calibration FILES")
    where = f"simulated jrdb-like places, seed {CALIBRATION_SEED}"
    return simulated(CALIBRATION_SEED, count), where


def recorded_scans(files: Sequence[Path], count: int) -> tuple[list[Scan], str]:
    """``count`` scans spread evenly over recordings, and a description of them."""
    scans = [frame.scan for path in files for frame in read_recording(path)]
    if not scans:
        raise ValueError(f"no scans in {', '.join(map(str, files))}")
    picked = np.linspace(0, len(scans) - 1, min(count, len(scans))).round().astype(int)
    return [scans[i] for i in picked], f"{len(picked)} scans of {', '.join(p.name for p in files)}"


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
    written = {"out": str(args.out), "arch": manifest.arch.model_dump(), "sha256": manifest.sha256}
    print(json.dumps(written, indent=2))
    return 0
