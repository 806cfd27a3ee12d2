"""The detector facade: real scans in, REP-103 people out, whatever the sensor's layout."""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.frame import Scan
from common.perception.cutout import CutoutParams
from common.perception.detector import (
    Detector,
    LoadedModel,
    ScanError,
    eager_runner,
    load_model,
    loaded_model,
)
from common.perception.models import DROW3, DRSPAAM, ArchConfig
from common.perception.weights import ModelInfo, ScanGeometry, save_weights

BEAMS = 360
INC = 2 * math.pi / BEAMS


def person_scan(angle_min: float, person_bearing: float, *, beams: int = BEAMS) -> Scan:
    """A round room of 6 m radius with two legs 2 m away at ``person_bearing``."""
    angles = angle_min + np.arange(beams) * INC
    ranges = np.full(beams, 6.0)
    for offset in (-0.05, 0.05):
        near = np.abs(np.angle(np.exp(1j * (angles - person_bearing - offset)))) < 0.03
        ranges[near] = 2.0
    ranges[::37] = np.nan  # no-returns the facade must pad
    return Scan(
        stamp_ns=1,
        frame_id="laser",
        angle_min=angle_min,
        angle_increment=INC,
        range_min=0.05,
        range_max=30.0,
        ranges=ranges.astype(np.float32),
    )


def model(network: torch.nn.Module, beam_order: str = "cw", version: str = "v1") -> LoadedModel:
    torch.manual_seed(0)
    return LoadedModel(
        runner=eager_runner(network),
        cutout=CutoutParams(),
        beam_order=beam_order,  # type: ignore[arg-type]
        version=version,
        panoramic_only=isinstance(network, DRSPAAM) and network.gate.panoramic_scan,
    )


@pytest.fixture(scope="module")
def drow() -> DROW3:
    torch.manual_seed(0)
    return DROW3().eval()


def best(scan: Scan, detector: Detector) -> np.ndarray:
    return detector(scan).xy[0]


def test_any_angle_min_gives_the_same_people(drow: DROW3) -> None:
    """A scan starting at 0 (budget scanners) sees the person where one from -pi does.

    Only the seam (where the two scans' ends meet) differs between them; the person is
    far from both seams.
    """
    bearing = 1.6
    a = Detector(model(drow))(person_scan(-math.pi, bearing))
    b = Detector(model(drow))(person_scan(0.0, bearing))
    near = [
        np.linalg.norm(d.xy - 2.0 * np.array([np.cos(bearing), np.sin(bearing)]), axis=1) < 1.0
        for d in (a, b)
    ]
    np.testing.assert_allclose(a.xy[near[0]], b.xy[near[1]], atol=1e-4)
    np.testing.assert_allclose(a.scores[near[0]], b.scores[near[1]], atol=1e-5)
    assert near[0].any()


def test_rotating_the_scan_rotates_the_detections(drow: DROW3) -> None:
    shift = 40
    base = person_scan(-math.pi, 1.0)
    rotated = replace(base, angle_min=base.angle_min + shift * INC)
    a = Detector(model(drow))(base)
    b = Detector(model(drow))(rotated)
    c, s = math.cos(shift * INC), math.sin(shift * INC)
    np.testing.assert_allclose(b.xy, a.xy @ np.array([[c, s], [-s, c]]), atol=1e-4)
    np.testing.assert_array_equal(a.instance_mask, b.instance_mask)


def test_mirrored_beam_order_mirrors_the_detections(drow: DROW3) -> None:
    """A clockwise-trained model fed a scan equals a CCW model fed its mirror image."""
    scan = person_scan(-math.pi + INC / 2, 0.8)
    mirrored = replace(scan, ranges=scan.ranges[::-1].copy())
    cw = Detector(model(drow, "cw"))(scan)
    ccw = Detector(model(drow, "ccw"))(mirrored)
    np.testing.assert_allclose(cw.xy, ccw.xy * np.array([1.0, -1.0]), atol=1e-4)
    np.testing.assert_array_equal(cw.instance_mask, ccw.instance_mask[::-1])


def test_output_is_rep103_with_scores_sorted(drow: DROW3) -> None:
    out = Detector(model(drow))(person_scan(-math.pi, 1.0))
    assert out.xy.dtype == np.float32 and out.xy.shape == (len(out.scores), 2)
    assert (np.diff(out.scores) <= 0).all() and out.model_version == "v1"
    assert out.instance_mask.shape == (BEAMS,)
    assert np.isfinite(out.xy).all()


def test_bad_scans_give_clear_errors(drow: DROW3) -> None:
    expected = ScanGeometry(beams=BEAMS, angle_min=-math.pi, angle_increment=INC, fov=2 * math.pi)
    detector = Detector(model(drow), expected=expected)
    with pytest.raises(ScanError, match="does not match the configured LiDAR"):
        detector(person_scan(-math.pi, 1.0, beams=BEAMS - 10))
    with pytest.raises(ScanError, match="angle_increment must be positive"):
        detector(replace(person_scan(-math.pi, 1.0), angle_increment=-INC))
    with pytest.raises(ScanError, match="1-D array"):
        detector(replace(person_scan(-math.pi, 1.0), ranges=np.zeros((2, 3), np.float32)))
    all_nan = replace(person_scan(-math.pi, 1.0), ranges=np.full(BEAMS, np.nan, np.float32))
    assert np.isfinite(detector(all_nan).xy).all()


def test_dr_spaam_memory_carries_and_resets() -> None:
    torch.manual_seed(0)
    net = DRSPAAM(window_size=17, panoramic_scan=True).eval()
    scans = [person_scan(-math.pi, 1.0 + 0.02 * t) for t in range(3)]
    detector = Detector(model(net))
    outs = [detector(s) for s in scans]
    fresh = Detector(model(net))(scans[-1])
    assert not np.allclose(outs[-1].scores[:3], fresh.scores[:3])  # memory mattered
    other_layout = person_scan(0.0, 1.0)
    restarted = Detector(model(net))(other_layout)
    np.testing.assert_allclose(detector(other_layout).scores, restarted.scores, atol=1e-6)


def test_panoramic_dr_spaam_refuses_a_partial_scan() -> None:
    net = DRSPAAM(window_size=17, panoramic_scan=True).eval()
    partial = person_scan(-1.0, 0.5, beams=200)
    with pytest.raises(ScanError, match="needs a 360-degree scan"):
        Detector(model(net))(partial)


def test_swap_takes_effect_at_the_next_scan(drow: DROW3) -> None:
    torch.manual_seed(5)
    other = DROW3().eval()
    detector = Detector(model(drow, version="v1"))
    scan = person_scan(-math.pi, 1.0)
    first = detector(scan)
    detector.swap(model(other, version="v2"))
    second = detector(scan)
    assert (first.model_version, second.model_version) == ("v1", "v2")
    assert not np.allclose(first.scores[:3], second.scores[:3])


def test_loads_the_project_weights_format(tmp_path: Path, drow: DROW3) -> None:
    info = ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw")
    manifest = save_weights(tmp_path / "m", drow, info, created_at=datetime(2026, 1, 1, tzinfo=UTC))
    scan = person_scan(-math.pi, 1.0)
    from_disk = Detector(load_model(tmp_path / "m", precision="eager"))(scan)
    in_memory = Detector(loaded_model(drow, manifest, version="x"))(scan)
    np.testing.assert_allclose(from_disk.scores, in_memory.scores, atol=1e-6)
    assert from_disk.model_version == manifest.sha256[:12]
    for precision, tol in (("fp32", 1e-4), ("auto", 2e-2)):
        fast = Detector(load_model(tmp_path / "m", precision=precision))(scan)  # type: ignore[arg-type]
        np.testing.assert_allclose(np.sort(fast.scores), np.sort(in_memory.scores), atol=tol)
