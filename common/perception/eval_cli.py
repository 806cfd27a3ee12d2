"""``rangeteach eval``: a model's AP0.3, AP0.5, peak F1 and EER on recorded datasets.

Every file is one sensor stream: it gets a fresh detector (DR-SPAAM's memory never
crosses files). People count as ground truth when the LiDAR sees them (SPEC 7).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, get_args

import numpy as np

from common.data.dataset import read_frames
from common.data.frame import Frame, GroundTruth
from common.perception.detector import Detector, LoadedModel, Precision, load_model
from common.perception.evaluation import (
    REPORT_RADII,
    EvalResult,
    evaluate,
    evaluate_by_distance,
    filter_visible,
    stack_detections,
    stack_truth,
)
from common.perception.evaluation_plot import plot_pr

log = logging.getLogger("rangeteach.eval")


def detect_frames(
    model: LoadedModel, frames: Iterable[Frame]
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[GroundTruth]]:
    """Run one stream through a fresh detector; keep frames that carry ground truth."""
    detector = Detector(model)
    detections, truths = [], []
    for frame in frames:
        out = detector(frame.scan)
        if frame.truth is not None:
            detections.append((out.xy, out.scores))
            truths.append(frame.truth)
    return detections, truths


def evaluate_files(
    model: LoadedModel, files: Sequence[Path]
) -> tuple[dict[str, EvalResult], dict[str, EvalResult], int]:
    """Curves per radius ("AP0.3", "AP0.5"), per distance band at 0.5 m, and frame count."""
    detections: list[tuple[np.ndarray, np.ndarray]] = []
    truths: list[GroundTruth] = []
    for path in files:
        d, t = detect_frames(model, read_frames(path))
        detections += d
        truths += t
    if not truths:
        raise ValueError("no frame in these files has ground truth to evaluate against")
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


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "eval", help="evaluate a model on datasets with ground truth", description=__doc__
    )
    parser.add_argument("--model", type=Path, required=True, help="weights directory")
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="MCAP datasets")
    parser.add_argument("--plot", type=Path, help="write the precision-recall curves here")
    parser.add_argument(
        "--precision",
        choices=get_args(Precision),
        default="auto",
        help="inference path: auto (bf16 where the CPU has it), fp32, bf16, eager (reference)",
    )
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    model = load_model(args.model, precision=args.precision)
    started = time.perf_counter()
    curves, bands, frames = evaluate_files(model, args.data)
    log.info("evaluated %d frames in %.1f s", frames, time.perf_counter() - started)
    print(json.dumps({"model": model.version, "frames": frames, **summary(curves, bands)}))
    if args.plot is not None:
        plot_pr(curves, args.plot, title=f"{args.model.name} on {len(args.data)} file(s)")
    return 0
