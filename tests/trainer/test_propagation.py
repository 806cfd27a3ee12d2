"""Track-propagated pseudo-labels on a budget robot: one 90-degree camera, 2 Hz keyframes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.data.frame import Frame
from common.perception.cutout import PADDING
from common.perception.pseudo_labels import PseudoLabels, in_frame_views, pseudo_labels_for_frame
from common.perception.tracking.evaluation import distances
from common.sim.scenarios import budget_robot
from common.sim.simulation import simulate_frames
from trainer.dataset import Recording, SampleConfig, prepare_stream, truth_targets, view_of
from trainer.gate import GateConfig
from trainer.propagation import (
    CARRIED_CAMERA,
    Carried,
    PropagationParams,
    carrying,
    confirmations,
    propagate,
    track_frames,
    with_carried,
)
from trainer.registry import ChannelRegistry
from trainer.rounds import ChannelTrainer, RoundConfig
from trainer.spool import SpooledFrame
from trainer.targets import POSITIVE, TargetParams

PRESET = budget_robot()
RIG = PRESET.rig
NS = 1_000_000_000
EAGER = PropagationParams(min_confirmations=1)
INIT_MODEL = Path(__file__).resolve().parents[2] / "models" / "drow3-drow-like" / "model"


@pytest.fixture(scope="module")
def keyframes() -> list[Frame]:
    """20 s of a budget robot among people, one scan in five (2 Hz, the edge's rate)."""
    return simulate_frames(PRESET, 4, 20.0)[1::5]


@pytest.fixture(scope="module")
def labels(keyframes: list[Frame]) -> list[PseudoLabels]:
    return [pseudo_labels_for_frame(f, RIG) for f in keyframes]


@pytest.fixture(scope="module")
def carried(keyframes: list[Frame], labels: list[PseudoLabels]) -> list[Carried]:
    return propagate(keyframes, labels, RIG)


def test_carried_positives_lie_out_of_view_and_near_people(
    keyframes: list[Frame], labels: list[PseudoLabels], carried: list[Carried]
) -> None:
    near, total = 0, 0
    for frame, extra in zip(keyframes, carried, strict=True):
        assert not in_frame_views(frame, RIG, extra.locations).any()
        assert frame.truth is not None
        if len(extra.locations):
            gap = distances(extra.locations, frame.truth.xy)  # (Q, G)
            near += int(np.count_nonzero(gap.min(axis=1) < 0.5))
            total += len(extra.locations)
    camera_labels = sum(len(own.locations) for own in labels)
    assert total > 0.5 * camera_labels  # the one camera's labels, multiplied
    assert near > 0.8 * total


def test_tracks_carry_labels_back_to_before_the_camera_saw_the_person(
    keyframes: list[Frame], labels: list[PseudoLabels], carried: list[Carried]
) -> None:
    confirmed = confirmations(track_frames(keyframes, labels, PropagationParams()))
    earlier = [
        track
        for frame, extra in zip(keyframes, carried, strict=True)
        for track in extra.track_ids.tolist()
        if frame.scan.stamp_ns < confirmed[track].min()
    ]
    assert earlier


def test_no_negative_where_a_confirmed_track_is(
    keyframes: list[Frame], labels: list[PseudoLabels], carried: list[Carried]
) -> None:
    on_people = {"camera": 0, "propagated": 0}
    for frame, own, extra in zip(keyframes, labels, carried, strict=True):
        joined = with_carried(own, extra)
        assert not (joined.negative & ~own.negative).any()  # never a new negative
        assert not (joined.negative & extra.keep_clear).any()
        truth = truth_targets(frame, view_of(frame, "ccw", PADDING), "ccw", TargetParams())
        person = truth.cls == POSITIVE  # (N,) on a person the LiDAR sees
        on_people["camera"] += int(np.count_nonzero(own.negative & person))
        on_people["propagated"] += int(np.count_nonzero(joined.negative & person))
    # The camera misses people in frames between its detections; their tracks do not.
    assert on_people["propagated"] < 0.6 * on_people["camera"]


def test_carried_labels_join_the_frame_without_a_box() -> None:
    own = PseudoLabels(
        locations=np.array([[1.0, 0.0]], np.float32),
        boxes=np.ones((1, 4), np.float32),
        negative=np.array([True, True, False]),
        scores=np.array([0.9], np.float32),
        camera=np.array([0]),
    )
    extra = Carried(
        locations=np.array([[-2.0, 1.0]], np.float32),
        track_ids=np.array([7]),
        keep_clear=np.array([False, True, False]),
    )
    joined = with_carried(own, extra)
    np.testing.assert_array_equal(joined.locations, [[1.0, 0.0], [-2.0, 1.0]])
    assert joined.camera.tolist() == [0, CARRIED_CAMERA] and np.isnan(joined.boxes[1]).all()
    assert joined.negative.tolist() == [True, False, False]


def test_only_tracks_confirmed_often_and_lately_enough_carry() -> None:
    confirmed = {1: np.array([0, NS]), 2: np.array([0]), 3: np.array([0, NS])}
    params = PropagationParams(min_confirmations=2, max_carry_s=5.0)
    at_3s = carrying(np.array([1, 2, 3, 4]), 3 * NS, confirmed, params)
    assert at_3s.tolist() == [True, False, True, False]  # 2: once only; 4: never
    assert not carrying(np.array([1]), 7 * NS, confirmed, params).any()  # 6 s after
    assert carrying(np.array([1]), -4 * NS, confirmed, params).all()  # 4 s before


def test_time_going_back_starts_the_tracks_afresh(
    keyframes: list[Frame], labels: list[PseudoLabels]
) -> None:
    twice = keyframes[:10] + keyframes[:10]  # a replay that loops
    result = propagate(twice, labels[:10] + labels[:10], RIG)
    assert len(result) == 20


def test_propagation_is_off_by_default_and_adds_positives_when_on(
    keyframes: list[Frame],
) -> None:
    assert not SampleConfig().propagate
    recording = Recording("budget", keyframes, RIG)
    plain = prepare_stream(recording, SampleConfig(labels="pseudo"))
    default = prepare_stream(recording, SampleConfig(labels="pseudo", propagation=EAGER))
    np.testing.assert_array_equal(default.cls, plain.cls)  # params alone switch nothing on
    on = prepare_stream(recording, SampleConfig(labels="pseudo", propagate=True))
    assert np.count_nonzero(on.cls == POSITIVE) > np.count_nonzero(plain.cls == POSITIVE)
    with pytest.raises(ValueError, match="pseudo-labels only"):
        SampleConfig(labels="gt", propagate=True)


def test_frames_without_odometry_are_tracked_in_the_lidar_frame(
    keyframes: list[Frame], labels: list[PseudoLabels]
) -> None:
    still = [dataclasses.replace(f, odometry=None) for f in keyframes[:10]]
    assert len(propagate(still, labels[:10], RIG)) == 10


def test_a_round_with_propagate_trains_on_carried_labels_and_says_so(
    tmp_path: Path, two_places: list[SpooledFrame]
) -> None:
    registry = ChannelRegistry(tmp_path / "registry", "ward", Ed25519PrivateKey.generate())
    registry.seed(INIT_MODEL, by="test")
    accept_all = GateConfig(
        guard_s=0.0, min_frames=10, min_people=20, block_s=0.5, tolerance=1.0, margin=1.0
    )
    rounds = RoundConfig(max_steps=1, batch_size=4, gate=accept_all, propagate=True)
    trainer = ChannelTrainer(registry, rounds, workdir=tmp_path / "rounds", trainer="t")
    result = trainer.run(two_places)
    assert result.outcome == "published"
    training = registry.manifest(result.version or 0).training
    assert training["propagation"] == PropagationParams().model_dump(mode="json")
    assert not RoundConfig().propagate
