"""Training samples from recorded or simulated frames: cutouts and per-point targets.

A recording (one sensor stream) is turned once into its network view: ranges padded as
SPEC 1 says, in the beam order the model is trained with, and cls/reg targets (SPEC 5)
from ground truth or from pseudo-labels. The view is exactly the detector facade's
(``common.perception.detector.network_view``), so a model trained here and run by ``Detector``
reports people where they are: for clockwise models (the release's DROW frame) the beams
are reversed and targets are built for mirrored positions, which is what
``to_scan_frame`` undoes at inference.

Targets are precomputed per frame (a few kB each); cutouts are cut per sample
(about 2 ms for a 1091-beam scan, 16 ms for ten), which keeps memory flat for DR-SPAAM's
ten-scan sequences and lets augmentation act on the scans. A multi-scan model's T - 1
earlier scans are a keyframe's own history where the edge sent one (``Frame.history``: the
LiDAR's rate), else the recording's earlier frames (right for a recording of every scan,
seconds apart for keyframes without history).

``cutouts_per_scan`` deviates from the paper, which trains on every point of a scan: it
keeps a balanced sample of K points per scan (up to half positives) so that DROW3 trains
on a CPU in minutes. Positives are then over-represented, which shifts scores but not
their order, and so not the AP.

A network over the whole scan (the student, ``network_input="polar"``) takes the newest
scan in polar form (2, N), its padded ranges and their bearings, instead of cutouts, and
every beam's target: there
``cutouts_per_scan`` keeps the same balanced K points in the loss and marks the others
IGNORED, since the network still needs the whole scan around them.

With a teacher (``trainer.distillation``), a stream also holds a soft cls target for every
beam of every frame (``Stream.soft``): the teacher's probabilities joined with the labels.
The cls loss then takes the soft targets, the regression the codes, which mark where
offsets (the labels', or the confident teacher's) supervise.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.data.frame import Frame
from common.data.recording import read_recording
from common.data.ros.topics import TopicMapping
from common.data.sensors import Rig
from common.perception.cutout import CutoutParams, scans_to_cutout
from common.perception.detector import StreamKey, network_view, polar_scan, stacked_views
from common.perception.models.checkpoints import NetworkInput
from common.perception.pseudo_labels import PseudoLabelParams, PseudoLabels, pseudo_labels_for_frame
from common.perception.weights import BeamOrder
from trainer.corrections import LabelCorrections, correct_targets
from trainer.distillation import DistillConfig, TeacherOutputs, distilled_targets
from trainer.mixup import TrainBatch
from trainer.propagation import PropagationParams, propagate, with_carried
from trainer.targets import (
    IGNORED,
    NEGATIVE,
    POSITIVE,
    REGRESSION_ONLY,
    TargetParams,
    Targets,
    make_pseudo_targets,
    make_targets,
    mirrored_offsets,
)

LabelSource = Literal["gt", "pseudo"]
FLIP_PROBABILITY = 0.5


class SampleConfig(BaseModel):
    """How frames become training samples; defaults are the release's (DROW3, T = 1)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    labels: LabelSource = "gt"
    beam_order: BeamOrder = Field("cw", description="the release's networks see beams clockwise")
    num_scans: int = Field(1, gt=0, description="T: the newest scan and T - 1 before it")
    crop_points: int | None = Field(
        None, gt=0, description="random crop of this many consecutive points per sample"
    )
    cutouts_per_scan: int | None = Field(
        None, gt=0, description="balanced sample of K points per scan (not the paper's: all)"
    )
    flip: bool = Field(False, description="mirror half of the samples left-right")
    network_input: NetworkInput = Field(
        "cutouts", description="what the network takes: cutouts, or the polar scan (the student)"
    )
    cutout: CutoutParams = CutoutParams()
    targets: TargetParams = TargetParams()
    pseudo_labels: PseudoLabelParams = PseudoLabelParams()
    corrections: LabelCorrections = Field(
        LabelCorrections(), description="pseudo-label errors corrected from the truth (ablation)"
    )
    propagate: bool = Field(
        False, description="tracks carry camera-confirmed people out of view (trainer.propagation)"
    )
    propagation: PropagationParams = PropagationParams()

    @model_validator(mode="after")
    def _corrections_need_pseudo_labels(self) -> SampleConfig:
        if self.corrections.any and self.labels != "pseudo":
            raise ValueError("label corrections apply to pseudo-labels only")
        if self.propagate and self.labels != "pseudo":
            raise ValueError("propagation carries pseudo-labels only")
        if self.network_input == "polar" and self.num_scans != 1:
            raise ValueError("a network over the polar scan takes one scan (num_scans 1)")
        return self


@dataclass(frozen=True)
class Recording:
    """One sensor stream: its frames in time order and the rig that recorded them."""

    name: str
    frames: Sequence[Frame]
    rig: Rig
    source: Mapping[str, str] = field(default_factory=dict)  # the dataset's provenance


def load_recording(path: str | os.PathLike[str], topics: TopicMapping | None = None) -> Recording:
    """All frames of a recording (rangeteach MCAP, rosbag2, ROS 1 bag), in memory (a few
    MB per thousand frames); ``topics`` map a ROS recording's topics."""
    reader = read_recording(path, topics)
    frames = list(reader)
    return Recording(name=str(path), frames=frames, rig=reader.info.rig, source=reader.info.info)


class NetworkView(NamedTuple):
    """A scan as the network sees it (``common.perception.detector.network_view``)."""

    ranges: np.ndarray  # (N,) float32, padded, in the model's beam order
    phi: np.ndarray  # (N,) float64, ascending, centred on 0
    offset: float  # rad, rotates network-frame results back (with the mirror for "cw")


def view_of(frame: Frame, beam_order: BeamOrder, padding: float) -> NetworkView:
    return NetworkView(*network_view(frame.scan, beam_order, padding))


def to_network_frame(xy: np.ndarray, beam_order: BeamOrder, offset: float) -> np.ndarray:
    """REP-103 positions in the scan's frame (P, 2) -> network frame (P, 2) float64.

    The inverse of ``common.perception.detector.to_scan_frame``: rotate by -offset, then mirror
    y for clockwise models.
    """
    c, s = math.cos(offset), math.sin(offset)
    rotated = np.asarray(xy, dtype=np.float64).reshape(-1, 2) @ np.array([[c, -s], [s, c]])
    return rotated * np.array([1.0, -1.0]) if beam_order == "cw" else rotated


def truth_targets(
    frame: Frame, view: NetworkView, beam_order: BeamOrder, params: TargetParams
) -> Targets:
    """Targets (network beam order) from every annotated person: ``make_targets`` applies
    SPEC 5's valid-person rule, so people with too few points never become positives."""
    if frame.truth is None:
        raise ValueError(
            f"the scan at {frame.scan.stamp_ns} ns has no ground truth: train on "
            "labels='pseudo' or on annotated data"
        )
    people = to_network_frame(frame.truth.xy, beam_order, view.offset)  # (P, 2)
    return make_targets(view.ranges, view.phi, people, params=params)


def pseudo_targets(
    labels: PseudoLabels, view: NetworkView, beam_order: BeamOrder, params: TargetParams
) -> Targets:
    """Targets (network beam order) from a frame's pseudo-labels (scan frame, SPEC 5)."""
    negative = labels.negative[::-1] if beam_order == "cw" else labels.negative  # (N,)
    in_view = labels._replace(
        locations=to_network_frame(labels.locations, beam_order, view.offset),
        negative=np.ascontiguousarray(negative),
    )
    return make_pseudo_targets(view.ranges, view.phi, in_view, params=params)


@dataclass(frozen=True)
class Stream:
    """A recording in the network's view, with the targets of every frame."""

    name: str
    source: Mapping[str, str]  # the recording's provenance (simulator preset, seed, ...)
    ranges: np.ndarray  # (F, N) float32, padded, network beam order
    phi: np.ndarray  # (N,) float64, ascending, centred on 0
    cls: np.ndarray  # (F, N) int8 target codes
    reg: np.ndarray  # (F, N, 2) float32 canonical offsets
    soft: np.ndarray | None = None  # (F, N) float32 cls targets, distilled from a teacher
    # Per frame, the network view (H, N) of the scans its keyframe carried before it
    # (``Frame.history``), or None: a multi-scan model's T - 1 earlier scans come from there.
    earlier: tuple[np.ndarray | None, ...] | None = None

    @property
    def beams(self) -> int:
        return self.ranges.shape[1]

    def trainable(self) -> np.ndarray:
        """(F,) True for frames with at least one point some loss applies to."""
        if self.soft is not None:
            return np.any(self.soft >= 0, axis=1)
        return np.any(self.cls != IGNORED, axis=1)


def prepare_stream(
    recording: Recording,
    config: SampleConfig,
    teacher: TeacherOutputs | None = None,
    distill: DistillConfig | None = None,
) -> Stream:
    """Network view and targets of every frame; one scan geometry per recording.
    ``teacher``: its outputs for every frame, joined with the labels as ``distill`` says."""
    frames = recording.frames
    if not frames:
        raise ValueError(f"{recording.name} holds no frames")
    keys = {StreamKey.of(f.scan) for f in frames}
    if len(keys) > 1:
        raise ValueError(
            f"{recording.name} changes scan geometry ({len(keys)} layouts): split it into "
            "one recording per layout"
        )
    views = [view_of(f, config.beam_order, config.cutout.padding_val) for f in frames]
    targets = recording_targets(recording, views, config)
    cls = np.stack([t.cls for t in targets])  # (F, N)
    reg = np.stack([t.reg for t in targets])  # (F, N, 2)
    soft = None
    if teacher is not None:
        cls, soft, reg = distilled_targets(
            cls, reg, teacher.prob, teacher.reg, distill or DistillConfig()
        )
    earlier = None
    if config.num_scans > 1 and any(f.history is not None for f in frames):
        earlier = tuple(earlier_view(f, config.num_scans - 1, config) for f in frames)
    return Stream(
        name=recording.name,
        source=recording.source,
        ranges=np.stack([v.ranges for v in views]),
        phi=views[0].phi,
        cls=cls,
        reg=reg,
        soft=soft,
        earlier=earlier,
    )


def earlier_view(frame: Frame, count: int, config: SampleConfig) -> np.ndarray | None:
    """The network view (H, N) of the newest ``count`` scans of the frame's history, oldest
    first; None without one."""
    if frame.history is None:
        return None
    scans = frame.history.newest(count).scans(frame.scan)
    padding = config.cutout.padding_val
    return np.stack([network_view(s, config.beam_order, padding)[0] for s in scans])


def recording_labels(
    recording: Recording, params: PseudoLabelParams, propagation: PropagationParams | None = None
) -> list[PseudoLabels]:
    """Every frame's pseudo-labels; with ``propagation``, what tracks carry joined in."""
    rig = recording.rig
    labels = [pseudo_labels_for_frame(f, rig, params=params) for f in recording.frames]
    if propagation is None:
        return labels
    carried = propagate(recording.frames, labels, rig, propagation, params)
    return [with_carried(own, c) for own, c in zip(labels, carried, strict=True)]


def recording_targets(
    recording: Recording, views: Sequence[NetworkView], config: SampleConfig
) -> list[Targets]:
    """The targets of every frame of a recording, from its truth or its pseudo-labels
    (pseudo-labels of one frame may depend on the others': ``propagate``)."""
    frames, order, params = recording.frames, config.beam_order, config.targets
    if config.labels == "gt":
        return [truth_targets(f, v, order, params) for f, v in zip(frames, views, strict=True)]
    propagation = config.propagation if config.propagate else None
    labels = recording_labels(recording, config.pseudo_labels, propagation)
    targets = [pseudo_targets(p, v, order, params) for p, v in zip(labels, views, strict=True)]
    if not config.corrections.any:
        return targets
    return [
        correct_targets(t, truth_targets(f, v, order, params), config.corrections)
        for t, f, v in zip(targets, frames, views, strict=True)
    ]


class Sample(NamedTuple):
    cutouts: np.ndarray  # (K, T, L) float32; network_input "polar": ranges, bearings (2, K)
    cls: np.ndarray  # (K,) int8
    reg: np.ndarray  # (K, 2) float32
    soft: np.ndarray | None = None  # (K,) float32 distilled cls targets


def mirror(
    scans: np.ndarray, cls: np.ndarray, reg: np.ndarray, soft: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Left-right mirror of scans (T, N) on bearings symmetric about 0, with their targets.

    Reversing the beams mirrors the scene; offsets across the ray (dx) change sign.
    """
    flipped = None if soft is None else soft[::-1]
    return scans[:, ::-1], cls[::-1], mirrored_offsets(reg), flipped


def balanced_points(cls: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k point indices (sorted) of a scan's targets (N,): up to half positives, the rest
    other points with a loss, topped up with positives, then with ignored points."""
    positive = np.flatnonzero(cls == POSITIVE)
    other = np.flatnonzero((cls != POSITIVE) & (cls != IGNORED))
    ignored = np.flatnonzero(cls == IGNORED)
    if k > len(cls):
        raise ValueError(f"cannot sample {k} points of a {len(cls)}-point scan")
    n_other = min(len(other), k - min(len(positive), k // 2))
    n_positive = min(len(positive), k - n_other)
    n_ignored = k - n_other - n_positive
    chosen = np.concatenate(
        [
            rng.choice(positive, n_positive, replace=False),
            rng.choice(other, n_other, replace=False),
            rng.choice(ignored, n_ignored, replace=False),
        ]
    )
    return np.sort(chosen)


class TrainingSet:
    """Samples of one or more streams: every frame with something to learn from."""

    def __init__(self, streams: Sequence[Stream], config: SampleConfig) -> None:
        if not streams:
            raise ValueError("no training data")
        sizes = {self._points_per_sample(s.beams, config) for s in streams}
        if len(sizes) > 1:
            raise ValueError(
                f"samples would hold {sorted(sizes)} points: scans of different sizes batch "
                "only with cutouts_per_scan or a crop no larger than the smallest scan"
            )
        self.streams = tuple(streams)
        self.config = config
        self._index = np.array(
            [(i, f) for i, s in enumerate(streams) for f in np.flatnonzero(s.trainable())],
            dtype=np.int64,
        ).reshape(-1, 2)  # (S, 2) stream, frame
        if len(self._index) == 0:
            raise ValueError(f"no frame of the data has {config.labels!r} targets to train on")

    @staticmethod
    def _points_per_sample(beams: int, config: SampleConfig) -> int:
        if config.cutouts_per_scan is not None and config.network_input == "cutouts":
            return config.cutouts_per_scan
        return min(beams, config.crop_points or beams)

    def __len__(self) -> int:
        return len(self._index)

    def sample_streams(self) -> np.ndarray:
        """(S,) the stream (index into ``streams``) of every sample."""
        return self._index[:, 0].copy()

    def sample(self, index: int, rng: np.random.Generator) -> Sample:
        """Sample ``index``: its newest scan's targets, T scans of cutouts."""
        stream_id, frame = self._index[index]
        stream = self.streams[stream_id]
        p = self.config
        scans, cls, reg = self._scans(stream, frame), stream.cls[frame], stream.reg[frame]
        soft = None if stream.soft is None else stream.soft[frame]
        if p.flip and rng.random() < FLIP_PROBABILITY:
            scans, cls, reg, soft = mirror(scans, cls, reg, soft)
        if p.network_input == "polar":
            return self._polar_sample(scans[-1], stream.phi, cls, reg, soft, rng)
        cutouts = scans_to_cutout(scans, stream.phi, **p.cutout.model_dump())  # (N, T, L)
        points = self._choose_points(cls, rng)
        return Sample(
            cutouts[points], cls[points], reg[points], None if soft is None else soft[points]
        )

    def _scans(self, stream: Stream, frame: int) -> np.ndarray:
        """(T, N) the frame's scan and the T - 1 before it, oldest first: its keyframe's own
        history (the LiDAR's rate) where it has one, else the stream's earlier frames. Where
        there are fewer, the oldest repeats, as the release does at a stream's start."""
        t = self.config.num_scans
        earlier = None if stream.earlier is None else stream.earlier[frame]
        if earlier is None:
            earlier = stream.ranges[max(0, frame - t + 1) : frame]  # (H, N)
        return stacked_views([*earlier, stream.ranges[frame]], t)  # (T, N)

    def _polar_sample(
        self,
        ranges: np.ndarray,
        phi: np.ndarray,
        cls: np.ndarray,
        reg: np.ndarray,
        soft: np.ndarray | None,
        rng: np.random.Generator,
    ) -> Sample:
        """The newest scan in polar form (2, K) (a crop of K consecutive beams, or all),
        with the loss on a balanced sample of its points when cutouts_per_scan is set.
        A mirrored scan keeps its bearings: they are symmetric about 0."""
        n, p = len(cls), self.config
        if p.crop_points is not None and p.crop_points < n:
            start = int(rng.integers(0, n - p.crop_points + 1))
            crop = slice(start, start + p.crop_points)
            ranges, phi, cls, reg = ranges[crop], phi[crop], cls[crop], reg[crop]
            soft = None if soft is None else soft[crop]
        if p.cutouts_per_scan is not None:
            chosen = balanced_points(cls, min(p.cutouts_per_scan, len(cls)), rng)
            kept = np.full(len(cls), IGNORED, dtype=cls.dtype)
            kept[chosen] = cls[chosen]
            cls = kept
            if soft is not None:
                kept_soft = np.full(len(soft), IGNORED, dtype=np.float32)
                kept_soft[chosen] = soft[chosen]
                soft = kept_soft
        return Sample(
            polar_scan(ranges, phi),
            cls,
            np.ascontiguousarray(reg),
            None if soft is None else np.ascontiguousarray(soft),
        )

    def _choose_points(self, cls: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        n, p = len(cls), self.config
        if p.cutouts_per_scan is not None:
            return balanced_points(cls, p.cutouts_per_scan, rng)
        if p.crop_points is not None and p.crop_points < n:
            start = int(rng.integers(0, n - p.crop_points + 1))
            return np.arange(start, start + p.crop_points)
        return np.arange(n)

    def batch(
        self, indices: np.ndarray, rng: np.random.Generator, device: torch.device
    ) -> TrainBatch:
        """Samples indices (B,) stacked: cutouts (B, K, T, L), cls (B, K) int64, reg (B, K, 2),
        and the distilled soft cls targets (B, K) when the streams have them."""
        samples = [self.sample(int(i), rng) for i in indices]
        soft = [s.soft for s in samples if s.soft is not None]
        if soft and len(soft) != len(samples):
            raise ValueError("a batch mixes streams with and without a teacher's targets")
        return TrainBatch(
            cutouts=torch.from_numpy(np.stack([s.cutouts for s in samples])).to(device),
            cls_target=torch.from_numpy(np.stack([s.cls for s in samples]).astype(np.int64)).to(
                device
            ),
            reg_target=torch.from_numpy(np.stack([s.reg for s in samples])).to(device),
            soft_target=torch.from_numpy(np.stack(soft)).to(device) if soft else None,
        )

    def summary(self) -> list[dict[str, Any]]:
        """Per stream: frames, samples and target counts (for manifests and logs)."""
        per_stream = np.bincount(self._index[:, 0], minlength=len(self.streams))
        return [
            {
                "name": s.name,
                "source": dict(s.source),
                "beams": s.beams,
                "frames": len(s.ranges),
                "samples": int(per_stream[i]),
                "targets": target_counts(s.cls),
            }
            for i, s in enumerate(self.streams)
        ]


def target_counts(cls: np.ndarray) -> dict[str, int]:
    codes = {
        "positive": POSITIVE,
        "negative": NEGATIVE,
        "regression_only": REGRESSION_ONLY,
        "ignored": IGNORED,
    }
    return {name: int(np.count_nonzero(cls == code)) for name, code in codes.items()}
