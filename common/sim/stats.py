"""How hard a simulated dataset is: who the LiDAR sees and whom the image detector finds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.data.frame import CameraBoxes
from common.sim.simulation import Record, ScanRecord

PSEUDO_LABEL_SCORE = 0.75  # SPEC 5's T_c: boxes above it make pseudo-labels


@dataclass
class DatasetStats:
    """Counts over person instances (one person in one scan, or in one camera frame)."""

    scans: int = 0
    camera_frames: int = 0
    person_scans: int = 0
    person_scans_visible: int = 0
    person_frames_in_view: int = 0
    person_frames_detected: int = 0
    person_frames_confident: int = 0
    boxes: int = 0
    false_positive_boxes: int = 0
    confident_false_positive_boxes: int = 0

    def add(self, record: Record) -> None:
        if isinstance(record, ScanRecord):
            self.scans += 1
            self.person_scans += len(record.truth.ids)
            self.person_scans_visible += int(record.truth.visible.sum())
        else:
            self._add_boxes(record)

    def _add_boxes(self, boxes: CameraBoxes) -> None:
        self.camera_frames += 1
        self.boxes += len(boxes.boxes)
        if boxes.truth is None:
            return
        truth = boxes.truth
        fp = truth.box_person_ids < 0
        self.false_positive_boxes += int(fp.sum())
        self.confident_false_positive_boxes += int((fp & (boxes.scores > PSEUDO_LABEL_SCORE)).sum())
        in_view = truth.person_ids
        self.person_frames_in_view += len(in_view)
        found = truth.box_person_ids[~fp]
        confident = truth.box_person_ids[~fp & (boxes.scores > PSEUDO_LABEL_SCORE)]
        self.person_frames_detected += int(np.isin(in_view, found).sum())
        self.person_frames_confident += int(np.isin(in_view, confident).sum())

    def merge(self, other: DatasetStats) -> DatasetStats:
        return DatasetStats(**{k: getattr(self, k) + getattr(other, k) for k in self.__dict__})

    def summary(self) -> dict[str, float]:
        def ratio(a: int, b: int) -> float:
            return round(a / b, 3) if b else 0.0

        return {
            "scans": self.scans,
            "people_per_scan": ratio(self.person_scans, self.scans),
            "lidar_visible": ratio(self.person_scans_visible, self.person_scans),
            "camera_detected": ratio(self.person_frames_detected, self.person_frames_in_view),
            "camera_detected_above_0.75": ratio(
                self.person_frames_confident, self.person_frames_in_view
            ),
            "boxes_per_frame": ratio(self.boxes, self.camera_frames),
            "false_positive_boxes": ratio(self.false_positive_boxes, self.boxes),
            "false_positive_above_0.75": ratio(self.confident_false_positive_boxes, self.boxes),
        }
