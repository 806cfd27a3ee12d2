"""ONNX export and ONNX Runtime: equal to eager within ONNX_TOLERANCE for any beam count,
clear errors for files that must not be used."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.cli import main
from common.perception.detector import Detector, Precision, load_model, prepare_model
from common.perception.models import DROW3, DRSPAAM, ArchConfig
from common.perception.onnx_backend import (
    ONNX_FILE,
    ONNX_INFO_FILE,
    OPSET,
    SPINNING,
    OnnxError,
    export_onnx,
    onnx_files,
    onnx_session,
    onnx_step,
    read_onnx,
    write_onnx,
)
from common.perception.weights import (
    ModelInfo,
    OnnxFile,
    WeightsError,
    read_manifest,
    save_weights,
)
from tests.common.perception.test_student import TINY, polar, room_scan, trained_like

# Probabilities and offsets (m): float32 kernels of two libraries summing in other orders.
ONNX_TOLERANCE = 1e-4
# The student's offsets (m): its metric sampling takes atan of two libraries, whose last bit
# moves a sample along random ranges that jump up to 12 m from one beam to the next.
STUDENT_REG_TOLERANCE = 1e-3


def test_student_onnx_equals_eager_for_two_beam_counts() -> None:
    network = trained_like()
    step = onnx_step(export_onnx(network))
    for beams in (1091, 450):  # the beam axis is dynamic: neither is the trace's 101
        scan = polar(torch.rand(1, beams) * 15 + 0.3)[0]  # (2, N)
        prob, reg, state = step(scan, None)
        with torch.no_grad():
            eager = network(scan[None])
        assert prob.shape == (beams,) and reg.shape == (beams, 2) and state is None
        torch.testing.assert_close(
            prob, eager.cls_logits[0, :, 0].sigmoid(), rtol=0, atol=ONNX_TOLERANCE
        )
        torch.testing.assert_close(reg, eager.reg[0], rtol=0, atol=STUDENT_REG_TOLERANCE)


def test_a_session_takes_its_threads_and_its_idle_threads_sleep() -> None:
    options = onnx_session(export_onnx(trained_like()), threads=2).get_session_options()
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (2, 1)
    assert options.get_session_config_entry(SPINNING) == "0"


def test_drow3_onnx_equals_eager_for_two_beam_counts() -> None:
    torch.manual_seed(0)
    network = DROW3().eval()
    step = onnx_step(export_onnx(network))
    for beams in (40, 23):
        cutouts = torch.rand(beams, 56) * 2 - 1
        prob, reg, _ = step(cutouts, None)
        with torch.no_grad():
            eager = network(cutouts[None, :, None, :])
        torch.testing.assert_close(
            prob, eager.cls_logits[0, :, 0].sigmoid(), rtol=0, atol=ONNX_TOLERANCE
        )
        torch.testing.assert_close(reg, eager.reg[0], rtol=0, atol=ONNX_TOLERANCE)


def test_dr_spaam_is_refused_with_the_reason() -> None:
    with pytest.raises(OnnxError, match="memory"):
        export_onnx(DRSPAAM())


def test_drow3_over_several_scans_is_refused_naming_the_remedy(tmp_path: Path) -> None:
    """The file is the network on one scan: never run where the manifest says T > 1, not
    even a file exported from these weights before; auto takes the fast path."""
    torch.manual_seed(0)
    network = DROW3().eval()
    directory = tmp_path / "m"
    info = ModelInfo(arch=ArchConfig.of("drow3"), num_scans=2, beam_order="cw")
    manifest = save_weights(directory, network, info)
    refusal = "DROW3 over num_scans 2 has no ONNX path.*precision eager"
    with pytest.raises(OnnxError, match=refusal):
        write_onnx(directory)
    with pytest.raises(OnnxError, match=refusal):
        export_onnx(network, num_scans=2)
    precisions: tuple[Precision, ...] = ("onnx", "onnx-int8")
    for precision in precisions:
        with pytest.raises(OnnxError, match=refusal):
            load_model(directory, precision=precision)
        with pytest.raises(OnnxError, match=refusal):  # refused before the file is read
            prepare_model(network, manifest, precision=precision, onnx_model=b"a T = 1 file")
    assert load_model(directory, precision="auto").num_scans == 2


def test_the_cli_exports_and_the_facade_runs_the_file(tmp_path: Path) -> None:
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    assert main(["models", "export-onnx", str(directory)]) == 0
    info = json.loads((directory / ONNX_INFO_FILE).read_text())
    assert info["opset"] == 17 and info["dynamic_axis"] == "beams" and info["input"] == "polar"
    assert info["weights_sha256"] == read_manifest(directory).sha256

    scan = room_scan(540)
    found = Detector(load_model(directory, precision="onnx"))(scan)
    reference = Detector(load_model(directory, precision="eager"))(scan)
    np.testing.assert_allclose(found.scores, reference.scores, atol=ONNX_TOLERANCE)
    np.testing.assert_allclose(found.xy, reference.xy, atol=1e-3)
    np.testing.assert_array_equal(found.instance_mask, reference.instance_mask)


def test_without_a_file_precision_onnx_exports_in_memory(tmp_path: Path) -> None:
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    scan = room_scan(300)
    found = Detector(load_model(directory, precision="onnx"))(scan)
    reference = Detector(load_model(directory, precision="eager"))(scan)
    np.testing.assert_allclose(found.scores, reference.scores, atol=ONNX_TOLERANCE)
    assert not (directory / ONNX_FILE).exists()


@pytest.fixture
def exported(tmp_path: Path) -> Path:
    directory = tmp_path / "m"
    save_weights(directory, trained_like(), ModelInfo(arch=TINY, beam_order="cw"))
    write_onnx(directory)
    return directory


def test_a_corrupt_onnx_file_is_a_clear_error(exported: Path) -> None:
    path = exported / ONNX_FILE
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(OnnxError, match="corrupt or replaced"):
        load_model(exported, precision="onnx")
    with pytest.raises(OnnxError, match="not a usable ONNX model"):
        onnx_step(b"not an onnx model")


def test_a_missing_or_stale_onnx_file_is_a_clear_error(exported: Path) -> None:
    manifest = read_manifest(exported)
    (exported / ONNX_INFO_FILE).unlink()
    with pytest.raises(OnnxError, match=f"no {ONNX_INFO_FILE}"):
        read_onnx(exported, manifest)
    (exported / ONNX_FILE).unlink()
    with pytest.raises(OnnxError, match=f"no {ONNX_FILE}"):
        read_onnx(exported, manifest)

    # Exported, then the weights were replaced: the file describes another network.
    write_onnx(exported)
    other = ArchConfig.of("student", width=4, context=4, stages=2)
    save_weights(
        exported,
        trained_like(other, seed=5),
        ModelInfo(arch=other, beam_order="cw"),
        overwrite=True,
    )
    with pytest.raises(OnnxError, match="other weights"):
        load_model(exported, precision="onnx")


def test_a_file_other_than_the_one_the_manifest_names_is_refused(exported: Path) -> None:
    # A manifest that names the exported file (as a registry version's signed one does).
    manifest = read_manifest(exported)
    data = (exported / ONNX_FILE).read_bytes()
    named = manifest.model_copy(
        update={"onnx": OnnxFile(sha256=hashlib.sha256(data).hexdigest(), opset=OPSET)}
    )
    files = onnx_files(named, data)
    assert files[ONNX_FILE] == data and json.loads(files[ONNX_INFO_FILE])["input"] == "polar"
    assert read_onnx(exported, named) == data
    with pytest.raises(WeightsError, match="ONNX sha256"):
        onnx_files(named, data + b"\x00")

    # Another network's file with a matching onnx.json: whole, but not the named one.
    other = export_onnx(trained_like(seed=7))
    replaced = named.model_copy(
        update={"onnx": OnnxFile(sha256=hashlib.sha256(other).hexdigest(), opset=OPSET)}
    )
    for name, content in onnx_files(replaced, other).items():
        (exported / name).write_bytes(content)
    with pytest.raises(OnnxError, match="not the ONNX file the manifest names"):
        read_onnx(exported, named)
