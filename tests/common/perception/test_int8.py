"""int8: static QDQ files close to fp32 within the stated tolerance, refused when stale or
damaged, made and run through the CLI and the facade."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.cli import main
from common.perception.detector import (
    Detector,
    Runner,
    load_model,
    model_input,
    network_view,
    prepare_model,
)
from common.perception.int8 import (
    INT8_FILE,
    INT8_INFO_FILE,
    Int8Recipe,
    quantised_ops,
    quantize_onnx,
    read_int8,
)
from common.perception.models import DROW3, ArchConfig
from common.perception.onnx_backend import OnnxError, export_onnx, onnx_step
from common.perception.weights import ModelInfo, read_manifest, save_weights
from tests.common.perception.test_student import TINY, room_scan, trained_like

# Person probabilities, int8 against the fp32 ONNX model on the same input: the mean over
# beams and the 99th percentile (a few beams at a quantisation step's edge move more).
# Measured on these tiny random networks: mean 0.002-0.007, 99th percentile below 0.05;
# calibrated on inputs a hundredth of the real scale, the mean is several times larger.
INT8_MEAN_TOLERANCE = 0.02
INT8_P99_TOLERANCE = 0.1
RECIPE = Int8Recipe(calibration="test inputs", scans=8)


def student_scan(beams: int, seed: int, range_scale: float = 1.0) -> np.ndarray:
    """(2, N): random ranges (m, times ``range_scale``) at bearings over 360 degrees."""
    ranges = (np.random.default_rng(seed).random(beams) * 12 + 0.3) * range_scale
    bearings = np.linspace(-np.pi, np.pi, beams, endpoint=False)
    return np.stack([ranges, bearings]).astype(np.float32)


def prob_errors(int8: bytes | Runner, fp32: bytes | Runner, x: torch.Tensor) -> tuple[float, float]:
    """Mean and 99th percentile of |p_int8 - p_fp32| over the beams of ``x``."""
    quantised = onnx_step(int8) if isinstance(int8, bytes) else int8
    reference = onnx_step(fp32) if isinstance(fp32, bytes) else fp32
    diff = (quantised(x, None)[0] - reference(x, None)[0]).abs().numpy()  # (N,)
    return float(diff.mean()), float(np.percentile(diff, 99))


def test_student_int8_is_quantised_and_close_to_fp32() -> None:
    fp32 = export_onnx(trained_like(seed=1))
    int8 = quantize_onnx(fp32, [student_scan(300, seed) for seed in range(8)], RECIPE)
    ops = quantised_ops(int8)
    assert ops.get("QuantizeLinear", 0) > 0 and ops.get("DequantizeLinear", 0) > 0
    assert quantised_ops(fp32) == {}
    for beams in (1091, 450):  # the beam axis stays dynamic
        mean, p99 = prob_errors(int8, fp32, torch.from_numpy(student_scan(beams, 100)))
        assert mean < INT8_MEAN_TOLERANCE and p99 < INT8_P99_TOLERANCE, (mean, p99)


def test_drow3_int8_is_close_to_fp32() -> None:
    torch.manual_seed(0)
    fp32 = export_onnx(DROW3().eval())
    rng = np.random.default_rng(0)
    calibration = [(rng.random((64, 56)) * 2 - 1).astype(np.float32) for _ in range(4)]
    int8 = quantize_onnx(fp32, calibration, RECIPE)
    cutouts = torch.from_numpy((rng.random((40, 56)) * 2 - 1).astype(np.float32))
    mean, p99 = prob_errors(int8, fp32, cutouts)
    assert mean < INT8_MEAN_TOLERANCE and p99 < INT8_P99_TOLERANCE, (mean, p99)


def weight_codes(model: bytes) -> np.ndarray:
    """Every int8 weight code of a QDQ model's initialisers."""
    import onnx
    from onnx import numpy_helper

    tensors = onnx.load_from_string(model).graph.initializer
    codes = [
        numpy_helper.to_array(t).ravel() for t in tensors if t.data_type == onnx.TensorProto.INT8
    ]
    return np.concatenate(codes)


def test_weights_take_7_bits_unless_every_cpu_running_the_file_has_vnni() -> None:
    # 8-bit weights saturate the u8 x s8 AVX2 kernels of CPUs without VNNI (README, "int8").
    fp32 = export_onnx(trained_like(seed=1))
    inputs = [student_scan(300, seed) for seed in range(4)]
    assert RECIPE.reduce_range
    seven = weight_codes(quantize_onnx(fp32, inputs, RECIPE))
    full = RECIPE.model_copy(update={"reduce_range": False})
    eight = weight_codes(quantize_onnx(fp32, inputs, full))
    assert np.abs(seven.astype(int)).max() <= 64 < np.abs(eight.astype(int)).max()


def test_the_tolerance_catches_a_wrong_calibration() -> None:
    # The same student calibrated on ranges a hundredth of the real ones: its activations
    # clip, and the check above fails.
    fp32 = export_onnx(trained_like(seed=1))
    wrong = quantize_onnx(fp32, [student_scan(300, s, range_scale=0.01) for s in range(8)], RECIPE)
    mean, p99 = prob_errors(wrong, fp32, torch.from_numpy(student_scan(1091, 100)))
    assert mean > INT8_MEAN_TOLERANCE or p99 > INT8_P99_TOLERANCE, (mean, p99)


def test_no_calibration_scans_is_a_clear_error() -> None:
    with pytest.raises(OnnxError, match="at least one scan"):
        quantize_onnx(export_onnx(trained_like()), [], RECIPE)


@pytest.fixture
def quantised(tmp_path: Path) -> Path:
    """A tiny student's directory through `rangeteach models export-onnx --int8` (on a few
    simulated jrdb-like scans)."""
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    args = ["models", "export-onnx", str(directory), "--int8", "--calibration-scans", "3"]
    assert main(args) == 0
    return directory


def test_the_cli_quantises_and_the_facade_runs_the_int8_file(quantised: Path) -> None:
    info = json.loads((quantised / INT8_INFO_FILE).read_text())
    assert info["weights_sha256"] == read_manifest(quantised).sha256
    assert info["recipe"]["scans"] == 3 and info["recipe"]["ops"] == ["Conv"]
    assert info["recipe"]["reduce_range"] is True  # --full-range not given
    assert "jrdb-like" in info["recipe"]["calibration"]

    int8, fp32 = (load_model(quantised, precision=p) for p in ("onnx-int8", "onnx"))
    scan = room_scan(540)
    found = Detector(int8)(scan)
    assert len(found.scores) > 0 and found.instance_mask.shape == (540,)
    ranges, phi, _ = network_view(scan, int8.beam_order, int8.cutout.padding_val)
    x = model_input(ranges, phi, int8.cutout, int8.network_input)  # (2, N)
    mean, p99 = prob_errors(int8.runner, fp32.runner, x)
    assert mean < INT8_MEAN_TOLERANCE and p99 < INT8_P99_TOLERANCE, (mean, p99)


def test_a_stale_or_damaged_int8_file_is_refused(quantised: Path) -> None:
    manifest = read_manifest(quantised)
    path = quantised / INT8_FILE
    original = path.read_bytes()
    damaged = bytearray(original)
    damaged[len(damaged) // 2] ^= 0xFF
    path.write_bytes(bytes(damaged))
    with pytest.raises(OnnxError, match="corrupt or replaced"):
        load_model(quantised, precision="onnx-int8")
    path.write_bytes(original)
    assert read_int8(quantised, manifest) == original

    # New weights in the directory: the int8 file describes another network.
    other = ArchConfig.of("student", width=4, context=4, stages=2)
    net = trained_like(other, seed=5)
    save_weights(quantised, net, ModelInfo(arch=other, beam_order="cw"), overwrite=True)
    with pytest.raises(OnnxError, match="other weights"):
        load_model(quantised, precision="onnx-int8")

    path.unlink()
    with pytest.raises(OnnxError, match=f"no {INT8_FILE}.*--int8"):
        load_model(quantised, precision="onnx-int8")
    with pytest.raises(OnnxError, match="int8 file"):
        prepare_model(net, read_manifest(quantised), precision="onnx-int8")


def test_the_cli_says_what_is_wrong_with_a_bad_calibration_count(tmp_path: Path) -> None:
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    args = ["models", "export-onnx", str(directory), "--int8", "--calibration-scans", "0"]
    assert main(args) == 2
    assert not (directory / INT8_FILE).exists()


def test_the_cli_keeps_8_bit_weights_when_told_to(tmp_path: Path) -> None:
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    args = ["models", "export-onnx", str(directory), "--int8", "--calibration-scans", "2"]
    assert main([*args, "--full-range"]) == 0
    info = json.loads((directory / INT8_INFO_FILE).read_text())
    assert info["recipe"]["reduce_range"] is False
    assert np.abs(weight_codes((directory / INT8_FILE).read_bytes()).astype(int)).max() > 64
