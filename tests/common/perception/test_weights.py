"""The project's weights format: exact round trips, and refusal of anything not verified."""

from __future__ import annotations

import hashlib
import json
import math
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
import torch
from pydantic import ValidationError
from safetensors.torch import save as safetensors_save
from torch import nn

from common.cli import build_parser
from common.perception.cutout import CutoutParams
from common.perception.models import DRSPAAM
from common.perception.models.checkpoints import ArchConfig
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    ModelInfo,
    ScanGeometry,
    WeightsError,
    load_weights,
    load_weights_bytes,
    read_manifest,
    save_weights,
    weights_to_bytes,
)
from common.sim.scenarios import PRESET_NAMES, PresetName, preset
from tests.common.perception.trained_nets import JRDB_SPAAM, trained_like


def info_for(arch: str, **kwargs: Any) -> ModelInfo:
    return ModelInfo(arch=ArchConfig.of(arch, **kwargs), beam_order="cw")


def same_outputs(a: nn.Module, b: nn.Module, t: int) -> bool:
    x = torch.rand(1, 16, t, 56, generator=torch.Generator().manual_seed(3)) * 2 - 1
    with torch.no_grad():
        out_a, out_b = a(x), b(x)
    return torch.equal(out_a.cls_logits, out_b.cls_logits) and torch.equal(out_a.reg, out_b.reg)


@pytest.fixture(scope="module")
def drow_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("drow3")
    save_weights(directory, trained_like("drow3", 0), info_for("drow3"))
    return directory


def test_round_trip_gives_identical_outputs_and_a_verified_manifest(tmp_path: Path) -> None:
    net = trained_like("drow3", 0)
    info = ModelInfo(
        arch=ArchConfig.of("drow3"),
        beam_order="cw",
        scan_geometry=ScanGeometry(
            beams=450,
            angle_min=-224.5 * math.radians(0.5),
            angle_increment=math.radians(0.5),
            fov=math.radians(225.0),
        ),
        training={"dataset": "sim", "frames": 1200},
        metrics={"ap_0.5": 0.77},
        parent="v3",
    )
    written = save_weights(tmp_path, net, info)
    loaded, manifest = load_weights(tmp_path, expected_sha256=written.sha256.upper())
    assert not loaded.training and same_outputs(loaded, net, t=1)
    assert manifest == written == read_manifest(tmp_path)
    assert manifest.sha256 == hashlib.sha256((tmp_path / WEIGHTS_FILE).read_bytes()).hexdigest()
    assert (manifest.beam_order, manifest.parent, manifest.metrics) == (
        "cw",
        "v3",
        {"ap_0.5": 0.77},
    )
    assert manifest.created_at.tzinfo is not None and manifest.signature is None
    assert sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST_FILE, WEIGHTS_FILE]


def test_dr_spaam_jrdb_config_survives_the_round_trip(tmp_path: Path) -> None:
    net = trained_like("dr_spaam", 0, **JRDB_SPAAM)
    save_weights(tmp_path, net, info_for("dr_spaam", **JRDB_SPAAM))
    loaded, manifest = load_weights(tmp_path)
    assert isinstance(loaded, DRSPAAM)
    assert (loaded.gate.window_size, loaded.gate.panoramic_scan) == (17, True)
    assert manifest.arch.kwargs["window_size"] == 17 and manifest.arch.kwargs["panoramic_scan"]
    assert json.loads((tmp_path / MANIFEST_FILE).read_text())["arch"]["window_size"] == 17
    assert same_outputs(loaded, net, t=2)


def test_bytes_round_trip_and_storage_dtypes() -> None:
    net = trained_like("drow3", 1)
    payload = weights_to_bytes(net, info_for("drow3"))
    loaded, _ = load_weights_bytes(payload.manifest, payload.weights)
    assert same_outputs(loaded, net, t=1)
    state = loaded.state_dict()
    assert state["conv_cls.weight"].dtype == torch.float32
    assert state["conv_block_1.0.1.num_batches_tracked"].dtype == torch.int64


def test_a_half_precision_model_is_stored_as_float32() -> None:
    net = trained_like("drow3", 1)
    expected = net.state_dict()["conv_cls.weight"].half().float()
    payload = weights_to_bytes(net.half(), info_for("drow3"))
    loaded, _ = load_weights_bytes(payload.manifest, payload.weights)
    got = loaded.state_dict()["conv_cls.weight"]
    assert got.dtype == torch.float32 and torch.equal(got, expected)


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_damaged_weights_file_is_rejected(drow_dir: Path, tmp_path: Path, damage: str) -> None:
    data = bytearray((drow_dir / WEIGHTS_FILE).read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        del data[-100:]
    with pytest.raises(WeightsError, match="corrupt or replaced"):
        load_weights_bytes((drow_dir / MANIFEST_FILE).read_bytes(), bytes(data))


def manifest_with(directory: Path, **changes: Any) -> bytes:
    raw = json.loads((directory / MANIFEST_FILE).read_bytes())
    return json.dumps(raw | changes).encode()


def test_truncated_safetensors_is_rejected_even_with_a_matching_sha(drow_dir: Path) -> None:
    truncated = (drow_dir / WEIGHTS_FILE).read_bytes()[:-100]
    manifest = manifest_with(drow_dir, sha256=hashlib.sha256(truncated).hexdigest())
    with pytest.raises(WeightsError, match="unreadable safetensors"):
        load_weights_bytes(manifest, truncated)


def test_sha_mismatches_are_rejected(drow_dir: Path) -> None:
    weights = (drow_dir / WEIGHTS_FILE).read_bytes()
    with pytest.raises(WeightsError, match="differs from the manifest's"):
        load_weights_bytes(manifest_with(drow_dir, sha256="0" * 64), weights)
    with pytest.raises(WeightsError, match="is not the expected"):
        load_weights(drow_dir, expected_sha256="1" * 64)


def test_weights_of_another_arch_are_rejected(drow_dir: Path) -> None:
    weights = (drow_dir / WEIGHTS_FILE).read_bytes()
    as_spaam = manifest_with(drow_dir, arch={"arch": "dr_spaam"})
    with pytest.raises(WeightsError, match=r"missing keys \(gate\.conv.*looks like a drow3"):
        load_weights_bytes(as_spaam, weights)


def test_tensors_of_the_wrong_dtype_are_rejected(drow_dir: Path) -> None:
    state = {
        k: v.double() if v.is_floating_point() else v
        for k, v in trained_like("drow3", 0).state_dict().items()
    }
    weights = safetensors_save(state)
    manifest = manifest_with(drow_dir, sha256=hashlib.sha256(weights).hexdigest())
    with pytest.raises(WeightsError, match=r"dtype mismatches.*torch\.float64 instead of"):
        load_weights_bytes(manifest, weights)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format_version": 2}, "format_version 2 is not supported"),
        ({"beam_order": "left"}, "beam_order"),
        ({"created_at": "2025-01-01T00:00:00"}, "created_at: Input should have timezone info"),
        ({"surprise": 1}, "surprise: Extra inputs are not permitted"),
        ({"arch": {"arch": "drow3", "window_size": 17}}, "window_size"),
    ],
)
def test_invalid_manifests_are_rejected(
    drow_dir: Path, changes: dict[str, Any], message: str
) -> None:
    weights = (drow_dir / WEIGHTS_FILE).read_bytes()
    with pytest.raises(WeightsError, match=message):
        load_weights_bytes(manifest_with(drow_dir, **changes), weights)
    with pytest.raises(WeightsError, match="not JSON"):
        load_weights_bytes(b"\xff{", weights)


def test_model_info_checks_its_parts() -> None:
    with pytest.raises(ValidationError, match="num_pts 48 differs from num_cutout_pts 56"):
        ModelInfo(arch=ArchConfig.of("dr_spaam", num_pts=48), beam_order="cw")
    ModelInfo(
        arch=ArchConfig.of("dr_spaam", num_pts=48),
        cutout=CutoutParams(num_cutout_pts=48),
        beam_order="ccw",
    )
    with pytest.raises(ValidationError, match="does not fit 450 beams"):
        ScanGeometry(beams=450, angle_min=0.0, angle_increment=0.01, fov=math.pi)
    with pytest.raises(ValidationError, match="finite"):
        ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw", metrics={"ap": math.nan})


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_a_lidars_geometry_fits_it_and_no_other_lidar(name: PresetName) -> None:
    lidar = preset(name).rig.lidar
    geometry = ScanGeometry.of_lidar(lidar)
    assert geometry.beams == lidar.beams and geometry.fits(lidar)
    assert not any(
        geometry.fits(preset(other).rig.lidar) for other in PRESET_NAMES if other != name
    )
    turned = lidar.model_copy(update={"angle_min": lidar.angle_min + 1e-4})  # same beam count
    assert not geometry.fits(turned)
    assert str(lidar.beams) in geometry.describe()


def test_saving_checks_the_model_and_keeps_existing_models(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="the model does not fit dr_spaam"):
        save_weights(tmp_path / "a", trained_like("drow3", 0), info_for("dr_spaam"))
    assert not (tmp_path / "a").exists()
    save_weights(tmp_path / "b", trained_like("drow3", 0), info_for("drow3"))
    first = read_manifest(tmp_path / "b")
    with pytest.raises(FileExistsError, match="already holds a model"):
        save_weights(tmp_path / "b", trained_like("drow3", 1), info_for("drow3"))
    assert read_manifest(tmp_path / "b") == first
    later = datetime.fromisoformat("2030-01-01T00:00:00+00:00")
    second = save_weights(
        tmp_path / "b",
        trained_like("drow3", 1),
        info_for("drow3"),
        created_at=later,
        overwrite=True,
    )
    assert second.sha256 != first.sha256 and second.created_at == later
    assert load_weights(tmp_path / "b")[1] == second
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [MANIFEST_FILE, WEIGHTS_FILE]


def run_cli(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    code: int = args.run(args)
    return code


def test_import_reference_command_writes_a_loadable_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    net = trained_like("dr_spaam", 2, **JRDB_SPAAM)
    ckpt = tmp_path / "ckpt_jrdb_ann_dr_spaam_e20.pth"
    torch.save(
        {"epoch": 3, "step": 100, "model_state": net.state_dict(), "optimizer_state": None}, ckpt
    )
    out = tmp_path / "model"
    argv = ["models", "import-reference", str(ckpt), "--arch", "dr_spaam", "--out", str(out)]
    assert run_cli([*argv, "--window-size", "17", "--panoramic-scan", "--trained-on", "jrdb"]) == 0
    loaded, manifest = load_weights(out)
    assert same_outputs(loaded, net, t=2)
    assert manifest.training["imported_from"] == {
        "file": ckpt.name,
        "sha256": hashlib.sha256(ckpt.read_bytes()).hexdigest(),
        "epoch": 3,
        "step": 100,
    }
    assert manifest.beam_order == "cw" and manifest.num_scans == 10
    assert manifest.scan_geometry is not None and manifest.scan_geometry.beams == 1091
    assert json.loads(capsys.readouterr().out)["sha256"] == manifest.sha256
    with pytest.raises(FileExistsError):
        run_cli([*argv, "--window-size", "17", "--panoramic-scan"])
    with pytest.raises(ValidationError, match="window_size"):
        run_cli(
            [
                "models",
                "import-reference",
                str(ckpt),
                "--arch",
                "drow3",
                "--out",
                str(tmp_path / "x"),
                "--window-size",
                "17",
            ]
        )
