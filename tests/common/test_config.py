"""Layered config: defaults < YAML < environment < CLI, with clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from common.config import ConfigError, deep_merge, load_config


class Inner(BaseModel):
    rate: float = 1.0
    name: str = "a"


class Outer(BaseModel):
    seed: int = 0
    inner: Inner = Inner()


def test_layers_override_in_order(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("seed: 3\ninner:\n  rate: 2.5\n  name: yaml\n")
    env = {"RT_INNER__NAME": "env", "OTHER": "x"}
    cfg = load_config(
        Outer, path=path, env_prefix="RT_", cli={"seed": 9, "inner": None}, environ=env
    )
    assert cfg == Outer(seed=9, inner=Inner(rate=2.5, name="env"))


def test_env_values_are_typed(tmp_path: Path) -> None:
    cfg = load_config(Outer, env_prefix="RT_", environ={"RT_INNER__RATE": "0.25"})
    assert cfg.inner.rate == 0.25


def test_bad_yaml_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="mapping at the top level"):
        load_config(Outer, path=path)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(Outer, path=tmp_path / "missing.yaml")


def test_wrong_types_rejected() -> None:
    with pytest.raises(ValidationError):
        load_config(Outer, cli={"seed": "many"})


def test_deep_merge_keeps_untouched_keys() -> None:
    assert deep_merge({"a": {"b": 1, "c": 2}, "d": 3}, {"a": {"b": 5}}) == {
        "a": {"b": 5, "c": 2},
        "d": 3,
    }


def test_dotted_cli_keys_set_nested_fields_and_none_is_not_given(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("inner:\n  rate: 2.5\n  name: yaml\n")
    cli = {"inner.name": "cli", "inner.rate": None, "seed": None}
    cfg = load_config(Outer, path=path, cli=cli, environ={})
    assert cfg == Outer(seed=0, inner=Inner(rate=2.5, name="cli"))
