"""``rangeteach eval-tracks``: tracking metrics of a detector + tracker on recorded datasets."""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import time
from pathlib import Path
from typing import Any, get_args

from common.data.dataset import read_frames
from common.perception.detector import Precision, load_model
from common.perception.tracking.evaluation import RADIUS_M, FrameTracks, track_metrics
from common.perception.tracking.streams import frame_tracks, track_stream
from common.perception.tracking.tracker import TrackerParams

EVAL_TRACKS_DESCRIPTION = """\
``rangeteach eval-tracks``: CLEAR-MOT (MOTA, MOTP in m, ID switches), IDF1 and HOTA of the
detector + tracker against the person ids of datasets with ground truth (the simulator's:
``rangeteach sim --preset NAME --out DIR``).

Every file is one sensor stream with a fresh detector and tracker. Tracks count when
confirmed or lost (coasting); people count when the LiDAR sees them (SPEC 7), and a track
on a person it does not see is left out of that frame.
"""

log = logging.getLogger("rangeteach.eval_tracks")


def evaluate_track_files(
    files: list[Path],
    model_dir: Path,
    precision: Precision,
    params: TrackerParams,
    radius: float,
    max_frames: int | None = None,
) -> dict[str, Any]:
    """The metrics over all files' frames with truth (the first ``max_frames`` of each)."""
    model = load_model(model_dir, precision=precision)
    frames: list[FrameTracks] = []
    for path in files:
        reader = read_frames(path)
        first = itertools.islice(reader, max_frames)
        for scan in track_stream(model, first, reader.info.rig, params):
            scored = frame_tracks(scan)
            if scored is not None:
                frames.append(scored)
    if not frames:
        raise ValueError("no frame in these files has ground truth to evaluate against")
    metrics = track_metrics(frames, radius)
    return {"model": model.version, "files": len(files), "frames": len(frames), **metrics}


def register(subparsers: Any) -> None:
    """Add ``rangeteach eval-tracks``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "eval-tracks",
        help="tracking metrics (MOTA, IDF1, HOTA) on datasets with person ids",
        description=EVAL_TRACKS_DESCRIPTION,
    )
    parser.add_argument("--model", type=Path, required=True, help="weights directory")
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="MCAP datasets")
    parser.add_argument(
        "--radius", type=float, default=RADIUS_M, help="m, a track matches a person within"
    )
    parser.add_argument(
        "--precision", choices=get_args(Precision), default="auto", help="inference path"
    )
    parser.add_argument(
        "--max-frames", type=int, default=None, help="only the first N frames of each file"
    )
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    result = evaluate_track_files(
        list(args.data), args.model, args.precision, TrackerParams(), args.radius, args.max_frames
    )
    log.info("tracked %d frames in %.1f s", result["frames"], time.perf_counter() - started)
    print(json.dumps(result))
    return 0
