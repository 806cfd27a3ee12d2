"""int8 calibration from scans: what the facade feeds a model's network for some scans of a
LiDAR, and the int8 file of a weights directory calibrated on them
(``common.perception.int8``). ``rangeteach models export-onnx --int8`` calibrates on
recordings or simulated places; the edge on its own LiDAR's recent scans."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.data.frame import Scan
from common.perception.detector import model_input, network_view
from common.perception.int8 import Int8Info, Int8Recipe, write_int8
from common.perception.weights import Manifest, read_manifest

# DROW3's cutouts sampled per calibration scan: ONNX Runtime's calibrator keeps every
# intermediate tensor of every input (~150 MB per whole 1091-beam scan).
CUTOUTS_PER_CALIBRATION_SCAN = 64


def calibration_inputs(manifest: Manifest, scans: Sequence[Scan]) -> list[np.ndarray]:
    """The network's input for each scan: the polar scan (2, N) or cutouts (N, L)."""
    p = manifest.cutout
    inputs = []
    for scan in scans:
        ranges, phi, _ = network_view(scan, manifest.beam_order, p.padding_val)
        inputs.append(model_input(ranges, phi, p, manifest.arch.network_input).numpy())
    return inputs


def quantize_directory(directory: Path, scans: Sequence[Scan], recipe: Int8Recipe) -> Int8Info:
    """Write ``directory``'s int8 file (its ``model.onnx`` must exist), calibrated on what the
    facade feeds the network for ``scans`` (DROW3: a sample of each scan's cutouts)."""
    manifest = read_manifest(directory)
    if recipe.beams_per_scan is None and manifest.arch.network_input == "cutouts":
        recipe = recipe.model_copy(update={"beams_per_scan": CUTOUTS_PER_CALIBRATION_SCAN})
    return write_int8(directory, manifest, calibration_inputs(manifest, scans), recipe)
