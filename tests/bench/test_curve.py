"""bench.curve's pure parts: its arguments, its variants, its table and its cache keys
(no timings: those are the bench's)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from bench.curve import Point, Spec, format_table, variant_specs, width_dir
from bench.curve_models import SHIPPED_STUDENT, cache_key, student_config
from trainer.train import resolve_schedule


def test_student_arguments_are_width_and_directory() -> None:
    assert width_dir("16=models/s16") == (16, Path("models/s16"))
    for bad in ("models/s16", "x=models/s16", "16="):
        with pytest.raises(argparse.ArgumentTypeError, match="W=DIR"):
            width_dir(bad)


def test_the_baseline_comes_first_and_bf16_only_where_native() -> None:
    d, s, w8 = Path("d"), Path("s"), Path("w8")
    with_bf16 = variant_specs(d, s, {8: w8}, native_bf16=True)
    without = variant_specs(d, s, {8: w8}, native_bf16=False)
    assert (with_bf16[0].model, with_bf16[0].precision) == ("DROW3", "fp32")
    assert {x.label for x in with_bf16} - {x.label for x in without} == {
        "DROW3 bf16",
        "DR-SPAAM bf16",
    }
    assert not any(x.model == "DR-SPAAM" and x.precision.startswith("onnx") for x in with_bf16)
    assert [x.precision for x in without if x.model == "student w8"] == [
        "fp32",
        "onnx",
        "onnx-int8",
    ]


def test_the_table_gives_ratios_to_drow3_fp32_per_thread_count() -> None:
    base = Point(Spec("DROW3", "fp32", Path("d")), 20.0, {1: 2.0, 2: 4.0}, {1: 2.0, 2: 2.0})
    student = Point(
        Spec("student w8", "onnx-int8", Path("s")), 18.0, {1: 300.0, 2: 400.0}, {1: 310.0, 2: 200.0}
    )
    rows = format_table([base, student])
    assert rows[2].startswith("| DROW3 | fp32 | 20.0 | 2.0 / 2.0 | 1.0 | 4.0 / 2.0 | 1.0 |")
    assert (
        rows[3]
        == "| student w8 | onnx-int8 | 18.0 | 300.0 / 310.0 | 150.0 | 400.0 / 200.0 | 100.0 |"
    )


def test_the_cache_key_follows_config_data_and_code() -> None:
    config = student_config(8, Path("teacher"), steps=10, frames=80)
    key = cache_key(config, {"places": 2}, "code")
    assert key == cache_key(
        config.model_copy(update={"out": Path("elsewhere")}), {"places": 2}, "code"
    )
    assert key != cache_key(student_config(16, Path("teacher"), 10, 80), {"places": 2}, "code")
    assert key != cache_key(config, {"places": 3}, "code")
    assert key != cache_key(config, {"places": 2}, "other code")


def test_the_shipped_width_student_fine_tunes_gently_and_other_widths_start_from_scratch() -> None:
    shipped = student_config(16, Path("teacher"), steps=300, frames=360)
    schedule = resolve_schedule(shipped)
    assert (shipped.init, shipped.teacher, shipped.max_steps) == (
        SHIPPED_STUDENT,
        Path("teacher"),
        300,
    )
    # The demo's lr 1e-3 with mixup lost 5 AP0.5 on this round's six places, and their
    # statistics 4 more (README).
    assert schedule.mixup is None and schedule.lr0 == pytest.approx(1e-4)
    assert schedule.learning_rate(schedule.epochs) == pytest.approx(1e-5)
    assert schedule.freeze_batchnorm and shipped.distill.label_weight == 0.75
    assert student_config(8, Path("teacher"), steps=300, frames=360).init is None
