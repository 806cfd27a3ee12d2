"""Which finished files retention removes: by age, then the oldest until the rest fit."""

from __future__ import annotations

from pathlib import Path

from common.data.retention import FileStat, RetentionConfig, expired, remove, stat_files

DAY = 86400.0


def files(*ages_and_sizes: tuple[float, int]) -> list[FileStat]:
    return [
        FileStat(Path(f"f{i}"), size, 100 * DAY - age)
        for i, (age, size) in enumerate(ages_and_sizes)
    ]


def names(chosen: list[FileStat]) -> list[str]:
    return [f.path.name for f in chosen]


def test_old_files_go_first_then_the_oldest_until_the_rest_fit() -> None:
    now = 100 * DAY
    found = files((1 * DAY, 10), (5 * DAY, 10), (3 * DAY, 10), (0.5 * DAY, 10))
    assert names(expired(found, RetentionConfig(max_bytes=None, max_age_s=2 * DAY), now)) == [
        "f1",
        "f2",
    ]
    assert names(expired(found, RetentionConfig(max_bytes=25, max_age_s=None), now)) == [
        "f1",
        "f2",
    ]
    assert names(expired(found, RetentionConfig(max_bytes=15, max_age_s=4 * DAY), now)) == [
        "f1",
        "f2",
        "f0",
    ]
    assert expired(found, RetentionConfig(max_bytes=None, max_age_s=None), now) == []


def test_removing_counts_only_what_went(tmp_path: Path) -> None:
    kept, gone = tmp_path / "kept.mcap", tmp_path / "gone.mcap"
    kept.write_bytes(b"k")
    gone.write_bytes(b"g")
    stats = stat_files([gone, tmp_path / "never-was.mcap"])
    assert [f.path for f in stats] == [gone]
    assert remove(stats, "test") == [gone] and kept.exists() and not gone.exists()
    assert remove(stats, "test") == []  # already gone: nothing to count
