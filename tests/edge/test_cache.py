"""The edge's model cache: whole versions only, the last N kept, an atomic committed pointer."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from common.perception.detector import load_model
from common.perception.weights import read_manifest
from edge.cache import COMMITTED_FILE, VERSIONS_DIR, ModelCache
from tests.edge.tiny_models import TinyModel, tiny_model


@pytest.fixture(scope="module")
def models() -> list[TinyModel]:
    return [tiny_model(seed, None) for seed in range(5)]


def test_a_stored_version_loads_and_is_found_by_its_hash(
    tmp_path: Path, models: list[TinyModel]
) -> None:
    cache = ModelCache(tmp_path)
    model = models[0]
    entry = cache.store(7, model.sha256, model.manifest, model.weights)
    assert cache.get(7, model.sha256) == entry
    assert cache.get(7, models[1].sha256) is None  # same number, other weights
    assert cache.get(8, model.sha256) is None
    assert load_model(entry.directory, expected_sha256=model.sha256, precision="eager")
    assert cache.store(7, model.sha256, model.manifest, model.weights) == entry  # idempotent


def test_only_the_last_versions_stay_and_the_committed_one_always(
    tmp_path: Path, models: list[TinyModel]
) -> None:
    cache = ModelCache(tmp_path, keep=3)
    entries = [cache.store(v, m.sha256, m.manifest, m.weights) for v, m in enumerate(models)]
    cache.commit(entries[0])  # the oldest: pruning must keep it anyway
    kept = cache.versions()
    assert len(kept) == 3
    assert kept[0] == entries[0]
    assert {e.version for e in kept} == {0, 3, 4}
    cache.commit(entries[4])
    assert cache.committed() == entries[4]
    assert {e.version for e in cache.versions()} == {0, 3, 4}


def test_a_rollback_to_an_old_version_keeps_it(tmp_path: Path, models: list[TinyModel]) -> None:
    cache = ModelCache(tmp_path, keep=2)
    for v, m in enumerate(models[:4]):
        cache.commit(cache.store(v, m.sha256, m.manifest, m.weights))
    assert {e.version for e in cache.versions()} == {2, 3}
    old = models[1]
    cache.commit(cache.store(1, old.sha256, old.manifest, old.weights))
    assert [e.version for e in cache.versions()] == [1, 3]
    committed = cache.committed()
    assert committed is not None and committed.version == 1


def test_a_restarted_edge_finds_its_committed_version(
    tmp_path: Path, models: list[TinyModel]
) -> None:
    first = ModelCache(tmp_path)
    assert first.committed() is None
    model = models[2]
    first.commit(first.store(3, model.sha256, model.manifest, model.weights))
    again = ModelCache(tmp_path).committed()
    assert again is not None and (again.version, again.sha256) == (3, model.sha256)
    assert read_manifest(again.directory).sha256 == model.sha256


def test_a_broken_pointer_or_missing_version_means_nothing_committed(
    tmp_path: Path, models: list[TinyModel], caplog: pytest.LogCaptureFixture
) -> None:
    cache = ModelCache(tmp_path)
    model = models[0]
    entry = cache.store(1, model.sha256, model.manifest, model.weights)
    cache.commit(entry)
    pointer = tmp_path / COMMITTED_FILE
    pointer.write_text('{"v": 1, "version": "one"')
    with caplog.at_level(logging.WARNING):
        assert cache.committed() is None
    assert "unreadable" in caplog.text
    cache.commit(entry)
    (entry.directory / "manifest.json").unlink()
    assert ModelCache(tmp_path).committed() is None


def test_a_store_or_commit_cut_short_leaves_no_version_and_no_litter(
    tmp_path: Path, models: list[TinyModel]
) -> None:
    model = models[0]
    leftover = tmp_path / VERSIONS_DIR / ".incoming-v1-abc"
    leftover.mkdir(parents=True)
    (leftover / "model.safetensors").write_bytes(model.weights[:100])
    half_commit = tmp_path / f".{COMMITTED_FILE}.x7k2.tmp"  # replace_file's, before its rename
    half_commit.write_bytes(b'{"v": 1, "vers')
    cache = ModelCache(tmp_path)
    assert not leftover.exists() and not half_commit.exists()
    assert cache.versions() == [] and cache.committed() is None
