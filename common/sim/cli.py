"""``rangeteach sim``: simulate sequences of a preset and write them as MCAP datasets.

``rangeteach sim export`` writes them in the public datasets' layouts or as a rosbag2
instead (``common.sim.export``); ``rangeteach sim serve`` runs the simulated robot as a ROS 2
robot (``common.sim_ros2``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from common.config import deep_merge, load_config
from common.data.frame import Frame
from common.sim import export
from common.sim.export import write_sequence
from common.sim.scenarios import PRESET_NAMES, Preset, PresetName, preset
from common.sim.simulation import (
    Record,
    SequenceSimulator,
    frames_from_records,
)
from common.sim.stats import DatasetStats

log = logging.getLogger("rangeteach.sim")


class SimConfig(BaseModel):
    """What ``rangeteach sim`` makes; ``preset_overrides`` patches any preset field."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: PresetName = "jrdb-like"
    sequences: int = Field(default=4, ge=1, le=10_000)
    seconds: float = Field(default=60.0, gt=0.0)
    seed: int = 7
    first_sequence: int = Field(default=0, ge=0)
    out: Path = Path("out/sim")
    plot: Path | None = None
    preset_overrides: dict[str, Any] = Field(default_factory=dict)


def resolve_preset(config: SimConfig) -> Preset:
    base = preset(config.preset)
    return Preset.model_validate(deep_merge(base.model_dump(), config.preset_overrides))


def sequence_path(out: Path, config: SimConfig, sequence: int) -> Path:
    return out / f"{config.preset}-seed{config.seed}-seq{sequence:03d}.mcap"


def run_config(config: SimConfig) -> DatasetStats:
    """Simulate, write one MCAP per sequence, optionally draw one frame; return statistics."""
    log.info("resolved config: %s", config.model_dump_json())
    resolved = resolve_preset(config)
    total = DatasetStats()
    for seq in range(config.first_sequence, config.first_sequence + config.sequences):
        started = time.perf_counter()
        simulator = SequenceSimulator(resolved, config.seed, seq)
        records = list(simulator.run(config.seconds))
        stats = DatasetStats()
        for record in records:
            stats.add(record)
        total = total.merge(stats)
        path = sequence_path(config.out, config, seq)
        info = {
            "preset": resolved.name,
            "seed": str(config.seed),
            "sequence": str(seq),
            "place": simulator.place,
            "seconds": str(config.seconds),
            "people": str(len(simulator.crowd.centres()[0])),
            "faults": resolved.faults.model_dump_json(),
        }
        write_sequence(path, resolved, records, info)
        log.info(
            "wrote %s (%s, %.1f s): %s",
            path,
            simulator.place,
            time.perf_counter() - started,
            json.dumps(stats.summary()),
        )
        if config.plot is not None and seq == config.first_sequence:
            _plot_busiest(records, resolved, config.plot)
    return total


def _busyness(frame: Frame) -> int:
    """People the LiDAR sees plus boxes the cameras saw."""
    visible = int(frame.truth.visible.sum()) if frame.truth is not None else 0
    return visible + sum(len(b.boxes) for b in frame.boxes)


def _plot_busiest(records: list[Record], resolved: Preset, path: Path) -> None:
    """Draw the busiest frame: the most telling picture."""
    frames = frames_from_records(records, tuple(c.name for c in resolved.rig.cameras))
    frame = max(frames, key=_busyness)
    t = (frame.scan.stamp_ns - frames[0].scan.stamp_ns) / 1e9
    title = f"{resolved.name}: scan at t = {t:.2f} s"
    from common.data.frame_plot import plot_frame  # matplotlib: the [sim] extra

    plot_frame(frame, resolved.rig, path, title=title)
    log.info("drew %s", path)


def register(subparsers: Any, actions: Sequence[Callable[[Any], None]] = ()) -> None:
    """``rangeteach sim`` with its ``export`` action and ``actions`` of higher rooms (the
    ``serve`` of ``common.sim_ros2``, which the simulator itself must not import)."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "sim", help="simulate a robot and write MCAP datasets", description=__doc__
    )
    parser.add_argument("--config", type=Path, help="YAML overrides (see deploy/sim.yaml)")
    parser.add_argument("--preset", choices=PRESET_NAMES)
    parser.add_argument("--sequences", type=int)
    parser.add_argument("--first-sequence", type=int)
    parser.add_argument("--seconds", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--plot", type=Path, help="draw one frame of the first sequence here")
    parser.add_argument(
        "--time-offset-s", type=float, help="fault: camera stamps minus true capture times"
    )
    parser.add_argument(
        "--calib-error-deg",
        type=float,
        nargs=3,
        metavar=("ROLL", "PITCH", "YAW"),
        help="fault: rotation of the true camera against its calibration",
    )
    parser.set_defaults(run=_run)
    # Optional: plain `rangeteach sim ...` simulates to MCAP as it always did.
    sub_actions = parser.add_subparsers(dest="sim_command", metavar="ACTION")
    export.register(sub_actions)
    for register_action in actions:
        register_action(sub_actions)


def _fault_overrides(args: argparse.Namespace) -> dict[str, Any]:
    faults: dict[str, Any] = {}
    if args.time_offset_s is not None:
        faults["time_offset_s"] = args.time_offset_s
    if args.calib_error_deg is not None:
        faults["calib_rpy_deg"] = tuple(args.calib_error_deg)
    return {"faults": faults} if faults else {}


def _run(args: argparse.Namespace) -> int:
    cli = {
        "preset": args.preset,
        "sequences": args.sequences,
        "first_sequence": args.first_sequence,
        "seconds": args.seconds,
        "seed": args.seed,
        "out": args.out,
        "plot": args.plot,
        "preset_overrides": _fault_overrides(args) or None,
    }
    config = load_config(SimConfig, path=args.config, env_prefix="RANGETEACH_SIM_", cli=cli)
    stats = run_config(config)
    print(json.dumps({"preset": config.preset, **stats.summary()}, indent=2))
    return 0
