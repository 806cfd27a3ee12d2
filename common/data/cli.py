"""The data room's command: ``rangeteach convert``.

``convert IN... --out OUT`` writes rangeteach logs (dataset MCAP files, edge run logs,
trainer spool segments; one rig) as a ROS bag of standard messages
(``common.data.ros.export``): by default a rosbag2 MCAP folder that ``ros2 bag play`` and
Foxglove open; ``--storage sqlite3`` a rosbag2 sqlite3 one, ``--storage ros1`` a ROS 1 bag.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from common.data.ros.export import BAG_STORAGES, export_bag

CONVERT_DESCRIPTION = __doc__


def register_convert(subparsers: Any) -> None:
    """Add ``rangeteach convert``."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "convert",
        help="rangeteach logs as a rosbag2 (or ROS 1) bag of standard messages",
        description=CONVERT_DESCRIPTION,
    )
    parser.add_argument("inputs", type=Path, nargs="+", metavar="IN", help="rangeteach MCAP files")
    parser.add_argument("--out", type=Path, required=True, help="the bag to write (must not exist)")
    parser.add_argument(
        "--storage",
        choices=BAG_STORAGES,
        default="mcap",
        help="rosbag2 mcap (default), sqlite3, ros1",
    )
    parser.set_defaults(run=_run_convert)


def _run_convert(args: argparse.Namespace) -> int:
    summary = export_bag(args.inputs, args.out, args.storage)
    report = {
        "bag": str(summary.path),
        "calibration": str(summary.calibration),
        "written": dict(summary.written),
        "left_out": dict(summary.left_out),
        "skipped": dict(summary.skipped),
    }
    print(json.dumps(report, indent=2))
    return 0
