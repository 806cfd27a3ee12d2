"""The student: built from a manifest, through the weights format, the facade and its
fast path; a tiny width throughout so each test takes well under a second."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.frame import Scan
from common.perception.detector import Detector, inference_dtype, load_model
from common.perception.models import ArchConfig, Student
from common.perception.models.checkpoints import guess_arch
from common.perception.models.student import beam_features
from common.perception.models.student_fast import FastStudent
from common.perception.weights import (
    ModelInfo,
    WeightsError,
    load_weights,
    read_manifest,
    save_weights,
)

TINY = ArchConfig.of("student", width=4, context=4, stages=2)


def trained_like(arch: ArchConfig = TINY, seed: int = 0) -> Student:
    """A student with non-trivial BatchNorm statistics, as after training (the fast path
    folds them into the convolutions, which identity statistics would not test)."""
    torch.manual_seed(seed)
    network = arch.build()
    assert isinstance(network, Student)
    for module in network.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            assert module.running_mean is not None and module.running_var is not None
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            torch.nn.init.uniform_(module.weight, 0.5, 1.5)
            torch.nn.init.uniform_(module.bias, -0.2, 0.2)
    return network.eval()


def room_scan(beams: int, person_bearing: float = 1.0) -> Scan:
    """A round room of 6 m with a person's two legs 2 m away at ``person_bearing``."""
    inc = 2 * math.pi / beams
    angles = -math.pi + np.arange(beams) * inc
    ranges = np.full(beams, 6.0)
    for offset in (-0.05, 0.05):
        near = np.abs(np.angle(np.exp(1j * (angles - person_bearing - offset)))) < 0.03
        ranges[near] = 2.0
    ranges[::41] = np.nan
    return Scan(1, "laser", -math.pi, inc, 0.05, 30.0, ranges.astype(np.float32))


def save(directory: Path, network: Student, arch: ArchConfig = TINY) -> Path:
    save_weights(directory, network, ModelInfo(arch=arch, beam_order="cw"))
    return directory


def test_the_manifest_builds_the_student_and_the_weights_round_trip(tmp_path: Path) -> None:
    network = trained_like()
    directory = save(tmp_path / "m", network)
    manifest = read_manifest(directory)
    assert manifest.arch.model_dump() == {
        "arch": "student",
        "width": 4,
        "context": 4,
        "stages": 2,
        "depth_clip": 1.0,
    }
    assert manifest.arch.network_input == "ranges"
    loaded, _ = load_weights(directory)
    assert isinstance(loaded, Student)
    ranges = torch.rand(3, 200) * 10
    with torch.no_grad():
        torch.testing.assert_close(loaded(ranges).reg, network(ranges).reg, rtol=0, atol=0)
    assert guess_arch(network.state_dict()) == "student"


def test_weights_of_another_width_are_refused(tmp_path: Path) -> None:
    directory = save(tmp_path / "m", trained_like())
    manifest = (directory / "manifest.json").read_text()
    (directory / "manifest.json").write_text(manifest.replace('"width": 4', '"width": 8'))
    with pytest.raises(WeightsError, match="shape mismatches"):
        load_weights(directory)


def test_outputs_are_per_beam_for_any_beam_count() -> None:
    network = trained_like()
    for beams in (450, 1091, 7):  # odd counts round up at every stride-2 level and back
        out = network(torch.rand(2, beams) * 10)
        assert out.cls_logits.shape == (2, beams, 1) and out.reg.shape == (2, beams, 2)


def test_features_clip_depth_and_see_a_leg_edge() -> None:
    ranges = torch.tensor([[5.0, 5.0, 2.0, 5.0, 5.0, 25.0]])  # a leg at beam 2, a far gap
    features = beam_features(ranges, context=1, depth_clip=1.0)  # (1, 3, 6)
    left, right, own = features[0]
    assert left[2] == 1.0 and right[2] == 1.0  # both neighbours 3 m behind: clipped to 1 m
    assert left[3] == -1.0 and right[1] == -1.0  # the leg in front of its neighbours
    assert right[4] == 1.0  # the 20 m jump clips like a 1 m one
    assert left[0] == 0.0  # the scan's end repeats its beam: no fake edge
    torch.testing.assert_close(own, ranges[0] / 10.0)


def test_the_fast_path_matches_eager() -> None:
    network = trained_like(ArchConfig.of("student", width=8, context=3, stages=3), seed=1)
    fast = FastStudent(network)
    for beams in (1091, 450):
        ranges = torch.rand(beams) * 15 + 0.3
        with torch.no_grad():
            eager = network(ranges[None])
        out = fast.step(ranges)
        torch.testing.assert_close(
            out.cls_prob, eager.cls_logits[0, :, 0].sigmoid(), rtol=0, atol=1e-5
        )
        torch.testing.assert_close(out.reg, eager.reg[0], rtol=0, atol=1e-4)


@pytest.mark.parametrize("precision", ["eager", "auto", "fp32"])
def test_the_facade_detects_with_the_student(tmp_path: Path, precision: str) -> None:
    directory = save(tmp_path / "m", trained_like())
    model = load_model(directory, precision=precision)  # type: ignore[arg-type]
    assert model.network_input == "ranges"
    scan = room_scan(720)
    found = Detector(model)(scan)
    reference = Detector(load_model(directory, precision="eager"))(scan)
    assert found.instance_mask.shape == (720,)
    assert len(found.scores) > 0 and np.all(np.diff(found.scores) <= 0)
    if inference_dtype(precision, torch.device("cpu")) == torch.bfloat16:  # type: ignore[arg-type]
        # auto on a CPU with native bf16 units: per-beam outputs within bf16's precision
        # (NMS may then keep other votes among near-equal ones).
        out = Detector(model).outputs(scan)
        exact = Detector(load_model(directory, precision="eager")).outputs(scan)
        np.testing.assert_allclose(out.prob, exact.prob, atol=2e-2)
        return
    np.testing.assert_allclose(found.scores, reference.scores, atol=1e-5)
    np.testing.assert_allclose(found.xy, reference.xy, atol=1e-3)
