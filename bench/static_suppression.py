"""Does flagging static, never-boxed tracks remove false positives without losing people?

    .venv/bin/python -m bench.static_suppression --model models/drow3-drow-like/model \
        --data out/tracks/budget-robot-seed7-seq00{0,1}.mcap

Every file is one stream (``rangeteach sim --preset ... --out``: the simulator's places
have furniture, pillars, bins and mannequins that the detector takes for people). Each is
detected and tracked as the edge does (``common.perception.tracking.streams``); then AP
(SPEC 7's, against the people the LiDAR sees) of all detections and of the detections
left when those that went to a track flagged static are suppressed. Also: how many tracks
were ever flagged and how many of those were on a person (within 0.5 m of a visible person
in most of their flagged scans: what suppression wrongly hides); and, to see why a track
is not flagged, the tracks that stayed still longest (seconds within ``still_radius_m``,
scans in a camera's view unboxed, ever boxed, within 0.5 m of a person then) and the
detections a scan scores 0.5 or more.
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
from common.perception.tracking.streams import TrackedScan, suppressed, track_stream
from common.perception.tracking.tracker import NS

ON_PERSON_M = 0.5
LONGEST_SHOWN = 5


def on_people(xy: np.ndarray, truth: GroundTruth) -> np.ndarray:
    """(T,) whether each scan-frame point (T, 2) lies within 0.5 m of a visible person."""
    people = truth.xy[truth.visible]  # (G, 2)
    if not len(people):
        return np.zeros(len(xy), dtype=bool)
    return np.asarray((distances(xy, people) <= ON_PERSON_M).any(axis=1))


def stillest(scan: TrackedScan, truth: GroundTruth) -> dict[int, tuple[float, int, bool, bool]]:
    """Per track id: seconds still so far, unboxed scans in view, boxed, on a person now."""
    history, tracks = scan.history, scan.tracks
    order = np.argsort(tracks.ids, kind="stable")  # the history's order: ids ascending
    near = on_people(tracks.in_scan_frame()[0][order], truth)  # (T,)
    still_s = (tracks.stamp_ns - history.still_since_ns) / NS  # (T,)
    rows = zip(history.ids.tolist(), still_s.tolist(), history.views.tolist(), strict=True)
    return {
        i: (s, v, bool(b), bool(n))
        for (i, s, v), b, n in zip(rows, history.boxed, near, strict=True)
    }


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
    still: dict[tuple[int, int], tuple[float, int, bool, bool]] = {}  # at its stillest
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
            near = on_people(scan.tracks.in_scan_frame()[0][scan.static], truth)  # (F,)
            for track_id, shown in stillest(scan, truth).items():
                if shown[0] >= still.get((stream, track_id), (-1.0,))[0]:
                    still[(stream, track_id)] = shown
            for track_id, on_person in zip(
                scan.tracks.ids[scan.static].tolist(), near.tolist(), strict=True
            ):
                flagged_scans[(stream, track_id)].append(on_person)
    before, after = ap_report(plain, truths), ap_report(kept, truths)
    flagged_on_people = sum(np.mean(v) > 0.5 for v in flagged_scans.values())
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
        "flagged_tracks_on_people": int(flagged_on_people),
        "detections_0.5_per_scan": round(float(np.mean([(s >= 0.5).sum() for _, s in plain])), 1),
        "longest_still": [
            {"still_s": round(s, 1), "views_unboxed": v, "boxed": b, "on_person": n}
            for s, v, b, n in sorted(still.values(), reverse=True)[:LONGEST_SHOWN]
        ],
        "without_suppression": {k: round(100 * v, 2) for k, v in before.items()},
        "with_suppression": {k: round(100 * v, 2) for k, v in after.items()},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
