"""One frozen dataclass per stage feeds the ROS parameters of its node and the CLI.

Every field has a default and a ``metadata={"help": ...}`` description. Nodes declare their
parameters from the dataclass (:func:`wing_inspection.nodes.common.declare_config`); the CLI and tests
read the same ``ros__parameters`` YAML (``config/*.yaml``) with :func:`load_config`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

import yaml

from wing_inspection.errors import WingInspectionError

C = TypeVar("C")


class ConfigError(WingInspectionError):
    """A configuration value or file is invalid."""


def describe(cls: type) -> dict[str, str]:
    """``{field name: help text}`` of a config dataclass."""
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(cls)}


def from_mapping(cls: type[C], values: dict[str, Any], source: str = "config") -> C:
    """Build ``cls`` from a dict, refusing unknown keys and coercing ints to floats where declared."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown parameter(s) {', '.join(unknown)} for {cls.__name__}; "
                          f"known: {', '.join(fields)}")
    kwargs = {}
    for name, value in values.items():
        default = fields[name].default
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def load_config(cls: type[C], path: str | Path | None, node_name: str, **overrides: Any) -> C:
    """Read ``node_name: ros__parameters:`` of a ROS 2 parameter YAML into ``cls`` (defaults when no file)."""
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"parameter file {path} not found")
        doc = yaml.safe_load(path.read_text()) or {}
        for key in (node_name, f"/{node_name}", "/**"):
            section = doc.get(key)
            if isinstance(section, dict):
                values.update(section.get("ros__parameters", {}) or {})
    values.update({k: v for k, v in overrides.items() if v is not None})
    return from_mapping(cls, values, str(path or node_name))
