"""The student: built from a manifest, through the weights format, the facade and its
fast path; a tiny width throughout so each test takes well under a second."""

from __future__ import annotations

import json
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


def polar(ranges: torch.Tensor, increment: float | None = None) -> torch.Tensor:
    """Ranges (B, N) -> the student's input (B, 2, N), bearings centred on 0 at
    ``increment`` (default: N beams over 360 degrees)."""
    n = ranges.shape[-1]
    step = 2 * math.pi / n if increment is None else increment
    bearings = (torch.arange(n, dtype=torch.float32) - (n - 1) / 2) * step
    return torch.stack([ranges, bearings.expand_as(ranges)], dim=1)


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
        "window": 1.0,
    }
    assert manifest.arch.network_input == "polar"
    loaded, _ = load_weights(directory)
    assert isinstance(loaded, Student)
    scans = polar(torch.rand(3, 200) * 10)
    with torch.no_grad():
        torch.testing.assert_close(loaded(scans).reg, network(scans).reg, rtol=0, atol=0)
    assert guess_arch(network.state_dict()) == "student"


def test_the_manifest_window_builds_the_student_it_names(tmp_path: Path) -> None:
    arch = ArchConfig.of("student", width=4, context=4, stages=2, window=0.6)
    network = arch.build()
    assert isinstance(network, Student) and network.window == 0.6
    save(tmp_path / "m", trained_like(arch), arch)
    loaded, _ = load_weights(tmp_path / "m")
    assert isinstance(loaded, Student) and loaded.window == 0.6


def test_weights_of_another_width_are_refused(tmp_path: Path) -> None:
    directory = save(tmp_path / "m", trained_like())
    manifest = (directory / "manifest.json").read_text()
    (directory / "manifest.json").write_text(manifest.replace('"width": 4', '"width": 8'))
    with pytest.raises(WeightsError, match="shape mismatches"):
        load_weights(directory)


def test_a_student_from_before_metric_sampling_is_refused(tmp_path: Path) -> None:
    directory = save(tmp_path / "m", trained_like())
    manifest = json.loads((directory / "manifest.json").read_text())
    del manifest["arch"]["window"]
    (directory / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(WeightsError, match="before metric context sampling"):
        load_weights(directory)


def test_outputs_are_per_beam_for_any_beam_count() -> None:
    network = trained_like()
    for beams in (450, 1091, 7):  # odd counts round up at every stride-2 level and back
        out = network(polar(torch.rand(2, beams) * 10))
        assert out.cls_logits.shape == (2, beams, 1) and out.reg.shape == (2, beams, 2)


def edge_scene(distance: float, increment: float, behind: float) -> torch.Tensor:
    """(1, 2, N): a surface ``distance`` m away, ``behind`` m further beyond 0.3 m either
    side of the ray of the middle beam (a 0.6 m wide object seen face on)."""
    n = 401
    bearings = (torch.arange(n, dtype=torch.float32) - n // 2) * increment
    ranges = torch.full((n,), distance)
    ranges[bearings.abs() > math.atan(0.3 / distance)] += behind
    return torch.stack([ranges, bearings])[None]


@pytest.mark.parametrize("increment_deg", [0.5, 1 / 3])
@pytest.mark.parametrize("distance", [1.0, 4.0])
def test_the_context_is_sampled_at_metric_offsets(distance: float, increment_deg: float) -> None:
    scene = edge_scene(distance, math.radians(increment_deg), behind=0.5)
    features = beam_features(scene, context=4, window=1.0, depth_clip=1.0)  # (1, 9, 401)
    depth, own = features[0, :8, 200], features[0, 8, 200]
    # Offsets -0.5 .. 0.5 m: the two outer ones each side lie beyond the 0.3 m edge, at
    # every range and beam spacing (a fixed count of beams would see 4x less at 4 m).
    expected = torch.tensor([0.5, 0.5, 0, 0, 0, 0, 0.5, 0.5])
    torch.testing.assert_close(depth, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(own, torch.tensor(distance / 10.0))


def test_features_clip_depth_and_take_the_end_beam_beyond_the_scan() -> None:
    scene = edge_scene(2.0, math.radians(0.5), behind=20.0)
    features = beam_features(scene, context=4, window=1.0, depth_clip=1.0)
    assert features[0, 7, 200] == 1.0  # a 20 m gap clips like a 1 m one
    flat = polar(torch.full((1, 50), 5.0), math.radians(0.5))
    ends = beam_features(flat, context=4, window=1.0, depth_clip=1.0)[0, :8][:, [0, -1]]
    assert torch.all(ends == 0.0)  # past the ends the end beam repeats: no fake edge


def test_the_fast_path_matches_eager() -> None:
    network = trained_like(ArchConfig.of("student", width=8, context=3, stages=3), seed=1)
    fast = FastStudent(network)
    for beams in (1091, 450):
        scan = polar(torch.rand(1, beams) * 15 + 0.3)[0]  # (2, N)
        with torch.no_grad():
            eager = network(scan[None])
        out = fast.step(scan)
        torch.testing.assert_close(
            out.cls_prob, eager.cls_logits[0, :, 0].sigmoid(), rtol=0, atol=1e-5
        )
        torch.testing.assert_close(out.reg, eager.reg[0], rtol=0, atol=1e-4)


@pytest.mark.parametrize("precision", ["eager", "auto", "fp32"])
def test_the_facade_detects_with_the_student(tmp_path: Path, precision: str) -> None:
    directory = save(tmp_path / "m", trained_like())
    model = load_model(directory, precision=precision)  # type: ignore[arg-type]
    assert model.network_input == "polar"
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
