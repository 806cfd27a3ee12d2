"""Multi-scan models through the facade: DROW3 over T scans as training feeds it, the fast
path's equality with eager, and keyframes seen after their history (``Frame.history``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from common.data.frame import Frame, Scan, ScanHistory
from common.perception.cutout import PADDING, scans_to_cutout
from common.perception.detector import (
    BeamOutputs,
    Detector,
    LoadedModel,
    Precision,
    network_view,
    prepare_model,
)
from common.perception.models import ArchConfig, Network
from common.perception.weights import Manifest, ModelInfo, parse_manifest, weights_to_bytes
from tests.common.perception.test_detector import person_scan

BEAMS = 64  # a partial scan: small enough for the full-size networks to take ~0.1 s a scan
DRSPAAM_ARCH = ArchConfig.of("dr_spaam", window_size=7)
DROW3_ARCH = ArchConfig.of("drow3")


def scans(count: int, first_bearing: float = 0.0) -> list[Scan]:
    """A person walking across the scans of one stream, 1/15 s apart."""
    return [
        replace(person_scan(-0.5, first_bearing + 0.03 * t, beams=BEAMS), stamp_ns=t * 66_666_667)
        for t in range(1, count + 1)
    ]


def network(arch: ArchConfig, seed: int = 0) -> Network:
    torch.manual_seed(seed)
    return arch.build().eval()


def manifest_of(net: Network, arch: ArchConfig, num_scans: int) -> Manifest:
    info = ModelInfo(arch=arch, num_scans=num_scans, beam_order="cw")
    return parse_manifest(weights_to_bytes(net, info).manifest)


def loaded(
    net: Network, arch: ArchConfig, num_scans: int, precision: Precision = "eager"
) -> LoadedModel:
    return prepare_model(net, manifest_of(net, arch, num_scans), precision=precision)


def recording_inputs(model: LoadedModel) -> tuple[LoadedModel, list[tuple[int, ...]]]:
    """``model`` with a runner that records the shape of each input it is given."""
    shapes: list[tuple[int, ...]] = []

    def run(
        x: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        shapes.append(tuple(x.shape))
        return model.runner(x, state)

    return replace(model, runner=run), shapes


def network_probs(net: Network, stream: list[Scan]) -> np.ndarray:
    """The network itself on the cutouts (N, T, L) of ``stream``'s views, oldest first, made
    as training makes them (numpy cutouts)."""
    views = [network_view(s, "cw", PADDING) for s in stream]
    cutouts = scans_to_cutout(np.stack([r for r, _, _ in views]), views[0][1])  # (N, T, L)
    with torch.no_grad():
        out = net(torch.from_numpy(cutouts)[None])
    return out.cls_logits[0, :, 0].sigmoid().numpy()


def test_drow3_over_two_scans_takes_the_scan_before_as_training_does() -> None:
    net = network(DROW3_ARCH)
    s0, s1 = scans(2)
    model, shapes = recording_inputs(loaded(net, DROW3_ARCH, num_scans=2))
    detector = Detector(model)
    first, second = detector.outputs(s0), detector.outputs(s1)
    assert shapes == [(BEAMS, 2, 56)] * 2
    # A stream's first scan repeats, as TrainingSet.sample does.
    np.testing.assert_allclose(first.prob, network_probs(net, [s0, s0]), atol=1e-5)
    np.testing.assert_allclose(second.prob, network_probs(net, [s0, s1]), atol=1e-5)
    one_scan = Detector(loaded(net, DROW3_ARCH, num_scans=1)).outputs(s1)
    assert np.abs(second.prob - one_scan.prob).max() > 1e-3
    three = Detector(loaded(net, DROW3_ARCH, num_scans=3))
    three.outputs(s0)
    np.testing.assert_allclose(three.outputs(s1).prob, network_probs(net, [s0, s0, s1]), atol=1e-5)


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_the_fast_path_runs_drow3_over_two_scans_as_eager_does(precision: Precision) -> None:
    net = network(DROW3_ARCH, seed=1)
    stream = scans(2)
    eager, fast = (Detector(loaded(net, DROW3_ARCH, 2, p)) for p in ("eager", precision))
    for scan in stream:
        want, got = eager.outputs(scan), fast.outputs(scan)
    tolerance = 1e-4 if precision == "fp32" else 2e-2  # auto: bf16 where the CPU has it
    np.testing.assert_allclose(got.prob, want.prob, atol=tolerance)
    np.testing.assert_allclose(got.reg, want.reg, atol=tolerance * (1 + np.abs(want.reg).max()))


def keyframe(stream: list[Scan]) -> Frame:
    """The last scan of ``stream`` as a keyframe carrying the others as its history."""
    return Frame(scan=stream[-1], history=ScanHistory.of(stream[:-1]))


def fed_in_order(model: LoadedModel, stream: list[Scan]) -> BeamOutputs:
    detector = Detector(model)
    outs = [detector.outputs(s) for s in stream]
    return outs[-1]


@pytest.mark.parametrize(
    ("arch", "num_scans", "runs"), [(DRSPAAM_ARCH, 3, 3), (DRSPAAM_ARCH, 1, 1), (DROW3_ARCH, 2, 1)]
)
def test_a_keyframe_is_seen_after_its_history(arch: ArchConfig, num_scans: int, runs: int) -> None:
    """As by a detector fed every scan from the newest T - 1 of its history on (DR-SPAAM
    runs on each, DROW3 keeps their cutouts' ranges); other frames fed before it do not
    count, and without its history they would."""
    model, shapes = recording_inputs(loaded(network(arch), arch, num_scans))
    frame = keyframe(scans(4, first_bearing=0.2))  # a history of 3 scans, T - 1 used
    earlier = Frame(scans(1, first_bearing=-0.3)[0])
    detector = Detector(model)
    detector.detect_frame(earlier)
    shapes.clear()
    got = detector.frame_outputs(frame)
    assert len(shapes) == runs
    assert frame.history is not None
    # In whole millimetres, the newest T - 1 (ScanHistory.newest(0) would be all of them).
    history = frame.history.scans(frame.scan)[len(frame.history) - (num_scans - 1) :]
    want = fed_in_order(model, [*history, frame.scan])
    np.testing.assert_allclose(got.prob, want.prob, atol=1e-6)
    np.testing.assert_allclose(got.reg, want.reg, atol=1e-6)

    detector.detect_frame(earlier)
    without = detector.frame_outputs(replace(frame, history=None))
    assert np.abs(without.prob - got.prob).max() > 1e-3
    detections = Detector(model).detect_frame(frame)
    assert detections.stamp_ns == frame.scan.stamp_ns and len(detections.scores) > 0


def test_a_one_scan_model_ignores_a_history() -> None:
    model, shapes = recording_inputs(loaded(network(DROW3_ARCH), DROW3_ARCH, num_scans=1))
    frame = keyframe(scans(3))
    with_history = Detector(model).frame_outputs(frame)
    alone = Detector(model).outputs(frame.scan)
    np.testing.assert_array_equal(with_history.prob, alone.prob)
    assert shapes == [(BEAMS, 56)] * 2  # one run each, on one scan's cutouts


def test_a_network_over_the_ranges_of_several_scans_is_refused() -> None:
    student = ArchConfig.of("student", width=4, context=4, stages=2)
    with pytest.raises(ValueError, match="takes one scan, the manifest says num_scans 2"):
        loaded(network(student), student, num_scans=2)
