"""Release checkpoints (SPEC section 3): loaded exactly, safely, with clear refusals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from pydantic import ValidationError
from torch import nn

from common.perception.models import DROW3, DRSPAAM
from common.perception.models.checkpoints import (
    ArchConfig,
    CheckpointError,
    build_model,
    from_reference_checkpoint,
    read_reference_checkpoint,
)
from tests.common.perception.trained_nets import JRDB_SPAAM, trained_like


def save_release(path: Path, net: nn.Module, optimizer_state: Any = None) -> Path:
    """What the release's Logger.save_ckpt writes."""
    checkpoint = {
        "epoch": 3,
        "step": 100,
        "model_state": net.state_dict(),
        "optimizer_state": optimizer_state,
    }
    torch.save(checkpoint, path)
    return path


def outputs(net: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        out = net(x)
    return out.cls_logits, out.reg


def cutouts(t: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(1, 16, t, 56, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize(
    ("arch", "kwargs", "t"), [("drow3", {}, 1), ("dr_spaam", {}, 2), ("dr_spaam", JRDB_SPAAM, 2)]
)
def test_release_checkpoint_loads_into_an_eval_network_with_identical_outputs(
    tmp_path: Path, arch: str, kwargs: dict[str, Any], t: int
) -> None:
    net = trained_like(arch, seed=0, **kwargs)
    path = save_release(tmp_path / "ckpt.pth", net)
    loaded = from_reference_checkpoint(path, arch, **kwargs)
    assert not loaded.training
    x = cutouts(t)
    # The loaded network started from other random weights: equality means all of it loaded.
    for got, want in zip(outputs(loaded, x), outputs(net, x), strict=True):
        assert torch.equal(got, want)


def test_release_kwargs_reach_the_network(tmp_path: Path) -> None:
    path = save_release(tmp_path / "ckpt.pth", trained_like("dr_spaam", 0, **JRDB_SPAAM))
    loaded = from_reference_checkpoint(path, "dr_spaam", alpha=0.3, **JRDB_SPAAM)
    assert isinstance(loaded, DRSPAAM)
    assert (loaded.gate.window_size, loaded.gate.panoramic_scan) == (17, True)
    assert loaded.gate.alpha == 0.3 and loaded.dropout == 0.5


def adam_state(net: nn.Module) -> dict[str, Any]:
    """Adam(amsgrad=True).state_dict() after a step, by hand (torch.optim is slow to import)."""
    params = list(net.parameters())
    moments = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq")
    state = {
        i: {"step": torch.tensor(1.0)} | {m: torch.full_like(p, 1e-3) for m in moments}
        for i, p in enumerate(params)
    }
    group = {
        "lr": 1e-3,
        "betas": (0.9, 0.999),
        "eps": 1e-8,
        "weight_decay": 0,
        "amsgrad": True,
        "maximize": False,
        "foreach": None,
        "capturable": False,
        "differentiable": False,
        "fused": None,
        "params": list(range(len(params))),
    }
    return {"state": state, "param_groups": [group]}


def test_checkpoint_with_adam_state_reads_with_its_counters(tmp_path: Path) -> None:
    net = trained_like("drow3", 0)
    path = save_release(tmp_path / "ckpt.pth", net, adam_state(net))
    ckpt = read_reference_checkpoint(path)
    assert (ckpt.epoch, ckpt.step) == (3, 100)
    assert len(ckpt.sha256) == 64 and set(ckpt.sha256) <= set("0123456789abcdef")
    assert torch.equal(ckpt.model_state["conv_cls.weight"], net.state_dict()["conv_cls.weight"])


def test_wrong_arch_is_named_with_the_keys_that_differ(tmp_path: Path) -> None:
    drow = save_release(tmp_path / "drow.pth", trained_like("drow3", 0))
    spaam = save_release(tmp_path / "spaam.pth", trained_like("dr_spaam", 0))
    with pytest.raises(CheckpointError, match=r"7 missing keys \(gate\.conv.*looks like a drow3"):
        from_reference_checkpoint(drow, "dr_spaam")
    with pytest.raises(CheckpointError, match=r"unexpected keys.*looks like a dr_spaam"):
        from_reference_checkpoint(spaam, "drow3")


def test_shape_mismatch_lists_the_tensor_and_both_shapes(tmp_path: Path) -> None:
    path = save_release(tmp_path / "ckpt.pth", trained_like("dr_spaam", 0))
    with pytest.raises(CheckpointError, match=r"gate\.conv\.0\.bias \(128,\) instead of \(64,\)"):
        from_reference_checkpoint(path, "dr_spaam", embedding_length=64)


def test_files_that_are_not_checkpoints(tmp_path: Path) -> None:
    text = tmp_path / "notes.pth"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint"):
        from_reference_checkpoint(text, "drow3")
    whole = save_release(tmp_path / "ckpt.pth", trained_like("drow3", 0))
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(whole.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint"):
        from_reference_checkpoint(truncated, "drow3")
    with pytest.raises(FileNotFoundError):
        from_reference_checkpoint(tmp_path / "absent.pth", "drow3")


def test_checkpoints_without_a_usable_model_state(tmp_path: Path) -> None:
    path = tmp_path / "ckpt.pth"
    torch.save({"epoch": 1, "state_dict": {}}, path)
    with pytest.raises(CheckpointError, match=r"no 'model_state'.*epoch, state_dict"):
        from_reference_checkpoint(path, "drow3")
    torch.save({"model_state": {"conv_cls.weight": [1.0, 2.0]}}, path)
    with pytest.raises(CheckpointError, match=r"not tensors: conv_cls\.weight"):
        from_reference_checkpoint(path, "drow3")
    torch.save([torch.zeros(2)], path)
    with pytest.raises(CheckpointError, match="got list"):
        from_reference_checkpoint(path, "drow3")


def touch(path: str) -> None:
    Path(path).write_text("code ran")


class Payload:
    """Unpickling this calls ``touch``: a stand-in for code hidden in a checkpoint."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return touch, (str(self.marker),)


def test_code_in_a_checkpoint_is_refused_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    net = trained_like("drow3", 0)
    path = tmp_path / "evil.pth"
    torch.save({"epoch": 0, "model_state": net.state_dict(), "extra": Payload(marker)}, path)
    with pytest.raises(CheckpointError, match=r"refused to unpickle \S*touch"):
        from_reference_checkpoint(path, "drow3")
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the payload is live: plain unpickling runs it
    assert marker.read_text() == "code ran"


def test_arch_config_validates_and_fills_release_defaults() -> None:
    spaam = ArchConfig.of("dr_spaam", window_size=17, panoramic_scan=True)
    assert spaam.name == "dr_spaam"
    assert spaam.kwargs == {
        "dropout": 0.5,
        "num_pts": 56,
        "alpha": 0.5,
        "embedding_length": 128,
        "window_size": 17,
        "panoramic_scan": True,
    }
    assert ArchConfig.model_validate_json(spaam.model_dump_json()) == spaam
    assert isinstance(ArchConfig.of("drow3").build(), DROW3)
    with pytest.raises(ValidationError, match="window_size"):
        ArchConfig.of("drow3", window_size=17)
    with pytest.raises(ValidationError, match="does not match any of the expected tags"):
        ArchConfig.of("drow2")
    with pytest.raises(ValidationError, match="multiple of 4"):
        ArchConfig.of("dr_spaam", num_pts=54)
    with pytest.raises(ValidationError, match="dropout"):
        build_model("drow3", dropout=1.5)
