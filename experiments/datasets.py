"""The paper's real data for its experiments: DROW to pre-train on, JRDB to train and test on.

``--drow DIR`` is DROW's ``DROW-data`` (its ``train`` split pre-trains DROW3 on persons,
wheelchairs and walking aids). ``--jrdb DIR`` is JRDB's root, whose ``train_dataset``
holds both of the paper's splits: the release's 17 training and 10 validation sequences
(``dr_spaam``'s ``jrdb_dataset``) where those sequences are there, else the sorted
sequences with the last third held out (fixtures and other collections). Every frame is
an annotated scan (the release's samples); ``--limit N`` keeps the first N of each
sequence, for a CPU run.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from common.data.drow import ANNOTATION_SUFFIXES, drow_sequences, open_drow, read_drow
from common.data.jrdb import jrdb_sequences, load_json, open_jrdb, read_jrdb, sequence_of
from trainer.dataset import Recording

log = logging.getLogger("rangeteach.paper")

DatasetName = Literal["drow", "jrdb"]

# The release's split of JRDB's train_dataset (dr_spaam/dataset/jrdb_dataset.py).
JRDB_TRAIN_SEQUENCES = (
    "packard-poster-session-2019-03-20_2",
    "clark-center-intersection-2019-02-28_0",
    "huang-lane-2019-02-12_0",
    "memorial-court-2019-03-16_0",
    "cubberly-auditorium-2019-04-22_0",
    "tressider-2019-04-26_2",
    "jordan-hall-2019-04-22_0",
    "clark-center-2019-02-28_1",
    "gates-basement-elevators-2019-01-17_1",
    "stlc-111-2019-04-19_0",
    "forbes-cafe-2019-01-22_0",
    "tressider-2019-03-16_0",
    "svl-meeting-gates-2-2019-04-08_0",
    "huang-basement-2019-01-25_0",
    "nvidia-aud-2019-04-18_0",
    "hewlett-packard-intersection-2019-01-24_0",
    "bytes-cafe-2019-02-07_0",
)
JRDB_TEST_SEQUENCES = (
    "packard-poster-session-2019-03-20_1",
    "gates-to-clark-2019-02-28_1",
    "packard-poster-session-2019-03-20_0",
    "tressider-2019-03-16_1",
    "clark-center-2019-02-28_0",
    "svl-meeting-gates-2-2019-04-08_1",
    "meyer-green-2019-03-16_0",
    "gates-159-group-meeting-2019-04-03_0",
    "huang-2-2019-01-25_0",
    "gates-ai-lab-2019-02-08_0",
)


class DatasetSpec(BaseModel):
    """Sequences of DROW or JRDB on disk, the annotated scans of each (the first ``limit``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dataset: DatasetName
    role: str = Field(description="which of the paper's splits: train, test")
    paths: tuple[Path, ...] = Field(min_length=1, description="one per sequence")
    limit: int | None = Field(None, gt=0)
    frame_count: int = Field(ge=0, description="annotated scans taken, counted when planned")
    beam_count: int = Field(gt=0)

    @property
    def name(self) -> str:
        return f"{self.dataset}-{self.role}"

    @property
    def sequences(self) -> int:
        return len(self.paths)

    def frames(self) -> int:
        return self.frame_count

    def beams(self) -> int:
        return self.beam_count


def load_recordings(spec: DatasetSpec) -> list[Recording]:
    """Every sequence of the spec in memory, one recording each, annotated scans only."""
    recordings = []
    for path in spec.paths:
        reader = (read_drow if spec.dataset == "drow" else read_jrdb)(
            path, frames="annotated", limit=spec.limit
        )
        frames = list(reader)
        if reader.skipped:
            log.warning("%s: dropped %s", path, dict(reader.skipped))
        recordings.append(
            Recording(
                name=str(path), frames=frames, rig=reader.info.rig, source=dict(reader.info.info)
            )
        )
    return recordings


def drow_pretrain_spec(root: Path, limit: int | None) -> DatasetSpec:
    """DROW's train split: what the paper's DROW3 was pre-trained on."""
    paths = tuple(drow_sequences(root, "train"))
    counts = [_drow_annotated(p) for p in paths]
    return DatasetSpec(
        dataset="drow",
        role="train",
        paths=paths,
        limit=limit,
        frame_count=sum(min(c, limit or c) for c in counts),
        beam_count=open_drow(paths[0]).rig.lidar.beams,
    )


def _drow_annotated(csv: Path) -> int:
    """Annotated scans of a sequence (lines of its persons file), for the plan's estimate."""
    persons = csv.with_suffix(ANNOTATION_SUFFIXES[0])
    return sum(1 for line in persons.read_text().splitlines() if line.strip())


def jrdb_split_specs(root: Path, limit: int | None) -> tuple[DatasetSpec, DatasetSpec]:
    """(train, test) of JRDB's train_dataset, as the paper splits it (module doc)."""
    dataset_dir = root / "train_dataset" if (root / "train_dataset").is_dir() else root
    paths = {sequence_of(p)[0].name: p for p in jrdb_sequences(dataset_dir)}
    if set(JRDB_TRAIN_SEQUENCES + JRDB_TEST_SEQUENCES) <= set(paths):
        train_names, test_names = list(JRDB_TRAIN_SEQUENCES), list(JRDB_TEST_SEQUENCES)
    else:
        if len(paths) < 2:
            raise ValueError(f"{dataset_dir}: JRDB needs 2 sequences or more (train and test)")
        names = sorted(paths)
        held_out = max(1, math.ceil(len(names) / 3))
        train_names, test_names = names[:-held_out], names[-held_out:]
        log.info("JRDB: not the release's sequences; testing on %s", test_names)
    beams = open_jrdb(paths[train_names[0]]).rig.lidar.beams
    return tuple(  # type: ignore[return-value]
        DatasetSpec(
            dataset="jrdb",
            role=role,
            paths=tuple(paths[n] for n in names),
            limit=limit,
            frame_count=sum(min(c, limit or c) for c in (_jrdb_labelled(paths[n]) for n in names)),
            beam_count=beams,
        )
        for role, names in (("train", train_names), ("test", test_names))
    )


def _jrdb_labelled(path: Path) -> int:
    """Labelled point-cloud frames of a sequence, for the plan's estimate."""
    files = sequence_of(path)[0]
    if not files.labels_3d.is_file():
        return 0
    labels = load_json(files.labels_3d)
    return len(labels.get("labels", {})) if isinstance(labels, dict) else 0
