"""Does flagging static, never-boxed tracks remove false positives without losing people?

    .venv/bin/python -m bench.static_suppression --model models/drow3-drow-like/model \
        --data out/tracks/budget-robot-seed7-seq00{0,1}.mcap

Every file is one stream (``rangeteach sim --preset ... --out``: the simulator's places
have furniture, pillars, bins and mannequins that the detector takes for people). Each is
detected and tracked as the edge does (``common.perception.tracking.streams``); then AP
(SPEC 7's, against the people the LiDAR sees) of all detections and of the detections
left when those that went to a track flagged static are suppressed. Also: how many tracks
were ever flagged and how many of those were on a person (within 0.5 m of a visible person
in most of their flagged scans: what suppression wrongly hides).
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from common.data.dataset import read_frames
from common.data.frame import GroundTruth
from common.perception.detector import load_model
from common.perception.evaluation import ap_report
from common.perception.tracking.evaluation import distances
from common.perception.tracking.streams import suppressed, track_stream

ON_PERSON_M = 0.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--max-frames", type=int, default=None, help="per file, the first N")
    args = parser.parse_args()
    model = load_model(args.model)
    plain: list[tuple[np.ndarray, np.ndarray]] = []
    kept: list[tuple[np.ndarray, np.ndarray]] = []
    truths: list[GroundTruth] = []
    flagged_scans: dict[tuple[int, int], list[bool]] = defaultdict(list)  # on a person?
    for stream, path in enumerate(args.data):
        reader = read_frames(path)
        first = itertools.islice(reader, args.max_frames)
        for scan in track_stream(model, first, reader.info.rig):
            truth = scan.frame.truth
            if truth is None:
                continue
            plain.append((scan.xy, scan.scores))
            kept.append(suppressed(scan))
            truths.append(truth)
            people = truth.xy[truth.visible]  # (G, 2)
            xy = scan.tracks.in_scan_frame()[0][scan.static]  # (F, 2)
            near = np.zeros(len(xy), dtype=bool)  # (F,)
            if len(people):
                near = np.asarray((distances(xy, people) <= ON_PERSON_M).any(axis=1))
            for track_id, on_person in zip(
                scan.tracks.ids[scan.static].tolist(), near.tolist(), strict=True
            ):
                flagged_scans[(stream, track_id)].append(on_person)
    before, after = ap_report(plain, truths), ap_report(kept, truths)
    on_people = sum(np.mean(v) > 0.5 for v in flagged_scans.values())
    result = {
        "files": [p.name for p in args.data],
        "max_frames": args.max_frames,
        "frames": len(truths),
        "detections": int(sum(len(s) for _, s in plain)),
        "suppressed_detections": int(sum(len(s) for _, s in plain) - sum(len(s) for _, s in kept)),
        "suppressed_above_0.5": int(
            sum((s >= 0.5).sum() for _, s in plain) - sum((s >= 0.5).sum() for _, s in kept)
        ),
        "flagged_tracks": len(flagged_scans),
        "flagged_tracks_on_people": int(on_people),
        "without_suppression": {k: round(100 * v, 2) for k, v in before.items()},
        "with_suppression": {k: round(100 * v, 2) for k, v in after.items()},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
