"""The order samples are trained in: whole-split shuffles or sequences kept together."""

from __future__ import annotations

import math

import numpy as np

from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from trainer.dataset import Recording, SampleConfig, TrainingSet, prepare_stream
from trainer.train import epoch_batches, epoch_order


def test_within_sequence_order_never_mixes_sequences_in_a_batch() -> None:
    streams = np.repeat(np.arange(4), [13, 7, 20, 1])  # (41,)
    for epoch in range(3):
        batches = epoch_batches("sequence", 5, epoch, streams, batch_size=8)
        assert all(len(set(streams[b].tolist())) == 1 for b in batches)
        order = np.concatenate(batches)
        assert sorted(order.tolist()) == list(range(len(streams)))
        assert np.all(np.diff(streams[order]) >= 0)  # the sequences in their recorded order
        assert len(batches) == sum(math.ceil(n / 8) for n in (13, 7, 20, 1))
    shuffled = np.concatenate(epoch_batches("sequence", 5, 0, streams, 8))
    assert not np.array_equal(shuffled, np.arange(len(streams)))  # shuffled within each


def test_whole_split_order_is_unchanged() -> None:
    streams = np.repeat(np.arange(3), [10, 10, 5])
    batches = epoch_batches("shuffle", 2, 1, streams, batch_size=8)
    np.testing.assert_array_equal(np.concatenate(batches), epoch_order(2, 1, len(streams)))
    assert [len(b) for b in batches] == [8, 8, 8, 1]
    assert any(len(set(streams[b].tolist())) > 1 for b in batches)


def test_training_set_knows_each_samples_sequence() -> None:
    preset = jrdb_like()
    recordings = [
        Recording(f"seq{s}", simulate_frames(preset, 4, 0.3, sequence=s), preset.rig)
        for s in range(2)
    ]
    config = SampleConfig(labels="gt", cutouts_per_scan=8)
    dataset = TrainingSet([prepare_stream(r, config) for r in recordings], config)
    streams = dataset.sample_streams()
    assert streams.tolist() == sorted(streams.tolist()) and set(streams.tolist()) == {0, 1}
    for batch in epoch_batches("sequence", 0, 0, streams, 4):
        assert len({dataset.sample_streams()[i] for i in batch}) == 1
