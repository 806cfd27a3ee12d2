"""``rangeteach train``, ``rangeteach pseudo-labels stats`` and ``rangeteach canary``.

``train`` fits DROW3 or DR-SPAAM to MCAP datasets, from ground truth or from pseudo-labels
(``trainer.train``). ``pseudo-labels stats`` rates pseudo-labels against the ground truth
as the paper's Table I does, with the image detector's boxes and, on simulated data, with
the simulator's true person boxes (the paper's ablation with annotated boxes), and draws
the distance distribution of labels and annotations (the paper's Fig. 3). ``canary
add|list|remove`` keeps a channel's canary set: recordings every round validates on
(``trainer.canary``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, get_args

import numpy as np

from common.config import load_config
from common.data.frame import Frame
from common.data.recording import open_recording
from common.data.ros.topics import add_topic_arguments, mapping_from_args
from common.data.sensors import LidarSpec
from common.perception.cutout import PADDING
from common.perception.detector import StreamKey
from common.perception.models.checkpoints import ARCH_NAMES
from common.perception.pseudo_labels import PseudoLabelParams
from trainer.canary import add_canary, canary_dir, load_canary, remove_canary
from trainer.dataset import (
    LabelSource,
    Recording,
    load_recording,
    pseudo_targets,
    recording_labels,
    truth_targets,
    view_of,
)
from trainer.losses import ClsLossKind
from trainer.propagation import CARRIED_CAMERA, PropagationParams
from trainer.schedule import TrainSchedule
from trainer.service_config import TrainerServiceConfig
from trainer.targets import NEGATIVE, POSITIVE, TargetParams, Targets, label_quality
from trainer.train import TrainConfig, release_arch, train

log = logging.getLogger("rangeteach.train")

SCHEDULES = {
    "drow3": TrainSchedule.drow3,
    "dr_spaam": TrainSchedule.dr_spaam,
    "online_finetune": TrainSchedule.online_finetune,
    "gentle_finetune": TrainSchedule.gentle_finetune,
}
HISTOGRAM_BIN = 0.5  # m
HISTOGRAM_RANGE = 20.0  # m, where pseudo-labels end (SPEC 5)


# ---------------------------------------------------------------- train


def register(subparsers: Any) -> None:
    """The trainer's commands (for a single entry point)."""
    register_train(subparsers)
    register_pseudo_labels(subparsers)
    register_canary(subparsers)


def register_train(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="train a person detector on datasets", description=__doc__
    )
    parser.add_argument("--config", type=Path, help="YAML overrides of TrainConfig")
    parser.add_argument("--arch", choices=ARCH_NAMES, help="with the release's arguments")
    parser.add_argument("--width", type=int, help="the student's width (default 16)")
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        help="recordings to train on: rangeteach MCAP, rosbag2 (folder, .mcap, .db3), ROS 1 .bag",
    )
    parser.add_argument("--labels", choices=get_args(LabelSource))
    parser.add_argument("--init", type=Path, help="weights directory to start from")
    parser.add_argument(
        "--teacher",
        type=Path,
        help="weights directory of a teacher (DROW3, DR-SPAAM) to distil into this model",
    )
    parser.add_argument("--schedule", choices=sorted(SCHEDULES), help="recipe (default: arch's)")
    parser.add_argument("--loss", choices=get_args(ClsLossKind), help="cls loss")
    parser.add_argument("--mixup", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--flip", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument(
        "--propagate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="pseudo-labels: tracks carry camera-confirmed people out of view",
    )
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--cutouts-per-scan", type=int, help="balanced sample per scan")
    parser.add_argument("--checkpoint-every", type=int, help="steps between resume files")
    parser.add_argument("--val", type=Path, nargs="+", help="MCAP datasets with ground truth")
    parser.add_argument("--device", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--out", type=Path, help="resume file and model/ go here")
    add_topic_arguments(parser)
    parser.set_defaults(run=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    cli = {
        "labels": args.labels,
        "init": args.init,
        "teacher": args.teacher,
        "schedule": SCHEDULES[args.schedule]().model_dump() if args.schedule else None,
        "loss": args.loss,
        "mixup": args.mixup,
        "flip": args.flip,
        "propagate": args.propagate,
        "epochs": args.epochs,
        "max_steps": args.max_steps,
        "cutouts_per_scan": args.cutouts_per_scan,
        "checkpoint_every": args.checkpoint_every,
        "device": args.device,
        "seed": args.seed,
        "out": args.out,
        "data": args.data,
        "val": args.val,
    }
    config = load_config(TrainConfig, path=args.config, env_prefix="RANGETEACH_TRAIN_", cli=cli)
    if not config.data:
        raise ValueError("no training data: give --data FILES")
    topics = mapping_from_args(args)
    if args.arch is not None:
        lidar = open_recording(config.data[0], topics).rig.lidar
        arch = release_arch(args.arch, _is_panoramic(lidar))
        config = TrainConfig.model_validate({**config.model_dump(), "arch": arch})
    if args.width is not None:
        if config.arch.name != "student":
            raise ValueError(f"--width sets the student's width, not {config.arch.name}'s")
        arch_args = {**config.arch.model_dump(), "width": args.width}
        config = TrainConfig.model_validate({**config.model_dump(), "arch": arch_args})
    log.info("resolved config: %s", config.model_dump_json())
    data = [load_recording(p, topics) for p in config.data]
    val = [load_recording(p, topics) for p in config.val]
    result = train(config, data, val, command=shlex.join(sys.argv))
    summary = {
        "model": str(result.model_dir),
        "sha256": result.manifest.sha256,
        "steps": result.manifest.training["steps"],
        "metrics": result.manifest.metrics,
    }
    print(json.dumps(summary, indent=2))
    return 0


def _is_panoramic(lidar: LidarSpec) -> bool:
    return StreamKey(lidar.beams, lidar.angle_min, lidar.angle_increment).is_full_circle


# ---------------------------------------------------------------- pseudo-label statistics


@dataclasses.dataclass(frozen=True)
class LabelStats:
    """Pseudo-labels of some frames rated against their ground truth (paper Table I)."""

    tpr: float  # share of pseudo positives that are true positives (or near a person)
    tnr: float  # share of pseudo negatives that are true negatives (or near a person)
    frames: int
    labels: np.ndarray  # (P,) range of every pseudo-label, m
    annotations: np.ndarray  # (G,) range of every person the LiDAR sees (SPEC 7), m
    carried: int = 0  # of the labels, those tracks carried (trainer.propagation)
    positives: int = 0  # points trained as positives
    negatives: int = 0  # points trained as negatives

    def summary(self) -> dict[str, float | int | None]:
        return {
            "TPR": _percent(self.tpr),
            "TNR": _percent(self.tnr),
            "frames": self.frames,
            "pseudo_labels": len(self.labels),
            "carried_labels": self.carried,
            "positive_points": self.positives,
            "negative_points": self.negatives,
            "annotations": len(self.annotations),
        }


def with_truth_boxes(frame: Frame) -> Frame:
    """The frame with the simulator's true person boxes (score 1) for the detector's."""
    boxes = []
    for camera in frame.boxes:
        if camera.truth is None:
            raise ValueError(f"boxes of {camera.camera!r} carry no simulator truth")
        true_boxes = camera.truth.person_boxes
        scores = np.ones(len(true_boxes), dtype=np.float32)
        boxes.append(dataclasses.replace(camera, boxes=true_boxes, scores=scores, truth=None))
    return dataclasses.replace(frame, boxes=tuple(boxes))


def label_stats(
    recordings: Sequence[Recording],
    *,
    truth_boxes: bool = False,
    label_params: PseudoLabelParams | None = None,
    target_params: TargetParams | None = None,
    propagation: PropagationParams | None = None,
) -> LabelStats:
    """TPR/TNR of pseudo-label targets against ground-truth targets over all frames with
    ground truth, and the ranges of labels and annotations; ``propagation``: with what
    tracks carry (over every frame of a recording, with truth or not)."""
    label_params = label_params or PseudoLabelParams()
    target_params = target_params or TargetParams()
    pseudo: list[Targets] = []
    truth: list[Targets] = []
    label_ranges: list[np.ndarray] = []
    annotation_ranges: list[np.ndarray] = []
    carried = 0
    for recording in recordings:
        source = recording
        if truth_boxes:
            source = dataclasses.replace(
                recording, frames=[with_truth_boxes(f) for f in recording.frames]
            )
        labels = recording_labels(source, label_params, propagation)
        for frame, frame_labels in zip(recording.frames, labels, strict=True):
            if frame.truth is None:
                continue
            # Classes do not depend on the beam order: rate them in the scan's own.
            view = view_of(frame, "ccw", PADDING)
            pseudo.append(pseudo_targets(frame_labels, view, "ccw", target_params))
            truth.append(truth_targets(frame, view, "ccw", target_params))
            label_ranges.append(np.hypot(*frame_labels.locations.T))
            carried += int(np.count_nonzero(frame_labels.camera == CARRIED_CAMERA))
            seen = frame.truth.xy[frame.truth.visible]
            annotation_ranges.append(np.hypot(*seen.T))
    if not truth:
        raise ValueError("no frame has ground truth to rate pseudo-labels against")
    stacked = _stacked(pseudo)
    tpr, tnr = label_quality(stacked, _stacked(truth))
    return LabelStats(
        tpr=tpr,
        tnr=tnr,
        frames=len(truth),
        labels=np.concatenate(label_ranges),
        annotations=np.concatenate(annotation_ranges),
        carried=carried,
        positives=int(np.count_nonzero(stacked.cls == POSITIVE)),
        negatives=int(np.count_nonzero(stacked.cls == NEGATIVE)),
    )


def _stacked(targets: Sequence[Targets]) -> Targets:
    return Targets(
        np.concatenate([t.cls for t in targets]), np.concatenate([t.reg for t in targets])
    )


def _percent(value: float) -> float | None:
    return round(100.0 * float(value), 2) if math.isfinite(value) else None


def plot_distances(stats: LabelStats, path: Path, *, title: str = "") -> None:
    """Distance distributions of pseudo-labels and annotations as a PNG (paper Fig. 3)."""
    # Imported here: only this command draws, so the others start faster.
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    top = max(HISTOGRAM_RANGE, float(np.max(stats.annotations, initial=0.0)))
    bins = np.arange(0.0, top + HISTOGRAM_BIN, HISTOGRAM_BIN)
    fig, ax = plt.subplots(figsize=(7, 4))
    for ranges, name in ((stats.annotations, "annotations"), (stats.labels, "pseudo-labels")):
        if len(ranges):
            ax.hist(
                ranges,
                bins=bins.tolist(),
                density=True,
                histtype="step",
                lw=1.5,
                label=f"{name} ({len(ranges)})",
            )
    ax.set_xlabel("distance from the LiDAR (m)")
    ax.set_ylabel("density")
    ax.legend()
    if title:
        ax.set_title(title)
    save_figure(fig, path, dpi=100)


def register_pseudo_labels(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "pseudo-labels", help="inspect pseudo-labels made from camera boxes"
    )
    commands = parser.add_subparsers(dest="pseudo_labels_command", required=True)
    stats = commands.add_parser(
        "stats",
        help="TPR/TNR against ground truth (paper Table I) and distance histogram (Fig. 3)",
    )
    stats.add_argument("--data", type=Path, nargs="+", required=True, help="MCAP datasets")
    stats.add_argument("--plot", type=Path, help="write the distance histogram here (PNG)")
    stats.add_argument(
        "--propagate",
        action="store_true",
        help="also with what tracks carry out of the cameras' views (trainer.propagation)",
    )
    stats.set_defaults(run=_run_stats)


def _run_stats(args: argparse.Namespace) -> int:
    recordings = [load_recording(p) for p in args.data]
    detector = label_stats(recordings)
    report: dict[str, Any] = {"detector_boxes": detector.summary()}
    if args.propagate:
        propagated = label_stats(recordings, propagation=PropagationParams())
        report["detector_boxes_propagated"] = propagated.summary()
    if _all_boxes_have_truth(recordings):
        report["true_boxes"] = label_stats(recordings, truth_boxes=True).summary()
    else:
        log.info("no simulator box truth: skipping the ablation with true boxes")
    print(json.dumps(report, indent=2))
    if args.plot is not None:
        plot_distances(
            detector, args.plot, title=f"distance distribution, {len(args.data)} file(s)"
        )
    return 0


def _all_boxes_have_truth(recordings: Sequence[Recording]) -> bool:
    return all(b.truth is not None for r in recordings for f in r.frames for b in f.boxes)


# ---------------------------------------------------------------- canary


def register_canary(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "canary", help="a channel's canary recordings, validated on in every round"
    )
    commands = parser.add_subparsers(dest="canary_command", required=True)
    for name, help_text in (
        ("add", "copy MCAP recordings into the canary set"),
        ("list", "the canary set, with frames and people"),
        ("remove", "take recordings out of the canary set, by file name"),
    ):
        command = commands.add_parser(name, help=help_text)
        command.add_argument("--data-dir", type=Path, required=True, help="the trainer's")
        command.add_argument("--channel", required=True)
        if name != "list":
            command.add_argument("files", nargs="+", type=Path)
        command.set_defaults(run=_run_canary)


def _run_canary(args: argparse.Namespace) -> int:
    channel_dir = TrainerServiceConfig(data_dir=args.data_dir).registry_dir / args.channel
    if not channel_dir.is_dir():
        raise ValueError(f"no channel {args.channel!r} in {channel_dir.parent}")
    if args.canary_command == "add":
        for path in args.files:
            target, loaded = add_canary(channel_dir, path)
            print(f"added {target.name}: {len(loaded.frames)} frames")
    elif args.canary_command == "remove":
        for path in args.files:
            print(f"removed {remove_canary(channel_dir, path.name).name}")
    else:
        for recording in load_canary(channel_dir):
            truth = sum(f.truth is not None for f in recording.frames)
            print(f"{recording.name}: {len(recording.frames)} frames, {truth} with truth")
        print(f"({canary_dir(channel_dir)})")
    return 0
