"""Layered configuration: model defaults < YAML file < environment < command line.

Every service describes its settings as one pydantic model (the defaults live there and
nowhere else); YAML files in ``deploy/`` hold overrides only. Environment variables are
``{PREFIX}{FIELD}`` with ``__`` between nested fields, values parsed as YAML scalars:
``RANGETEACH_SIM_FAULTS__TIME_OFFSET_S=0.05``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel

ModelT = TypeVar("ModelT", bound=BaseModel)


class ConfigError(ValueError):
    """A configuration file or variable that cannot be used."""


def deep_merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Nested dicts merge key by key; anything else in ``overrides`` replaces ``base``."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def nest(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """{"a.b": 1, "c": 2} -> {"a": {"b": 1}, "c": 2}."""
    out: dict[str, Any] = {}
    for path, value in dotted.items():
        *parents, leaf = path.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping at the top level")
    return data


def env_overrides(prefix: str, environ: Mapping[str, str]) -> dict[str, Any]:
    """``PREFIX_A__B=1`` -> {"a": {"b": 1}}."""
    out: dict[str, Any] = {}
    for name, raw in environ.items():
        if not name.startswith(prefix):
            continue
        path = name[len(prefix) :].lower().split("__")
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = yaml.safe_load(raw)
    return out


def load_config(
    model: type[ModelT],
    *,
    path: Path | None = None,
    env_prefix: str = "",
    cli: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> ModelT:
    """Resolve a config from its layers; CLI values of None mean "not given", and a dotted
    CLI key sets a nested field (``{"zenoh.connect": [...]}``)."""
    layers: dict[str, Any] = {}
    if path is not None:
        layers = deep_merge(layers, read_yaml(path))
    if env_prefix:
        layers = deep_merge(
            layers, env_overrides(env_prefix, os.environ if environ is None else environ)
        )
    if cli:
        layers = deep_merge(layers, nest({k: v for k, v in cli.items() if v is not None}))
    return model.model_validate(layers)
