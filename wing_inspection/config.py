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
    """Read the ``ros__parameters`` of ``/**`` and ``node_name`` (its own section wins) of a ROS 2 parameter YAML into
    ``cls`` (defaults when no file)."""
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"parameter file {path} not found")
        doc = yaml.safe_load(path.read_text()) or {}
        for key in ("/**", node_name, f"/{node_name}"):   # the node's own section over the wildcard
            section = doc.get(key)
            if isinstance(section, dict):
                values.update(section.get("ros__parameters", {}) or {})
    values.update({k: v for k, v in overrides.items() if v is not None})
    return from_mapping(cls, values, str(path or node_name))


def parse_override(item: str) -> tuple[str, str, Any]:
    """``"node.param=value"`` -> (node, param, YAML value); :class:`ConfigError` when malformed."""
    key, sep, value = item.partition("=")
    node, dot, param = key.partition(".")
    if not sep or not dot or not node or not param:
        raise ConfigError(f"override {item!r} must look like node.param=value (e.g. feature_node.max_keypoints=1024)")
    return node.strip(), param.strip(), yaml.safe_load(value)


class StageParams:
    """The parameters of every stage, as the graph's nodes and the offline pipeline both read them: the shipped
    ``config/<node>.yaml``, then the sections of a user's parameter file (``node:`` / ``/node:`` / ``/**:`` with
    ``ros__parameters``), then ``node.param=value`` overrides. ``values(node)`` gives a node's merged parameters;
    ``config(cls, node)`` builds one of the stage's dataclasses from them."""

    def __init__(self, params_file: str | Path | None = None, overrides: tuple[str, ...] | list[str] = ()) -> None:
        self.params_file = Path(params_file) if params_file else None
        self._file: dict[str, Any] = {}
        if self.params_file is not None:
            if not self.params_file.is_file():
                raise ConfigError(f"parameter file {self.params_file} not found")
            try:
                doc = yaml.safe_load(self.params_file.read_text()) or {}
            except yaml.YAMLError as err:
                raise ConfigError(f"parameter file {self.params_file} is not valid YAML: {err}") from err
            if not isinstance(doc, dict):
                raise ConfigError(f"parameter file {self.params_file}: expected node sections with ros__parameters")
            self._file = doc
        self.overrides: dict[str, dict[str, Any]] = {}
        for item in overrides:
            node, param, value = parse_override(item)
            self.overrides.setdefault(node, {})[param] = value

    @staticmethod
    def shipped(node: str) -> dict[str, Any]:
        """``ros__parameters`` of the shipped ``config/<node>.yaml`` (empty when there is none)."""
        from wing_inspection.paths import share_dir

        path = share_dir("config") / f"{node}.yaml"
        if not path.is_file():
            return {}
        doc = yaml.safe_load(path.read_text()) or {}   # "/**": applies to the node in any namespace
        return dict((doc.get("/**") or doc.get(node) or {}).get("ros__parameters") or {})

    def values(self, node: str) -> dict[str, Any]:
        """The merged parameters of ``node``."""
        out = self.shipped(node)
        for key in ("/**", node, f"/{node}"):
            section = self._file.get(key)
            if isinstance(section, dict):
                out.update(section.get("ros__parameters", {}) or {})
        out.update(self.overrides.get(node, {}))
        return out

    def config(self, cls: type[C], node: str, **fixed: Any) -> C:
        """``cls`` from ``node``'s parameters that are its fields (then ``fixed``)."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in self.values(node).items() if k in names}
        values.update(fixed)
        return from_mapping(cls, values, f"{self.params_file or 'config'}: {node}")

    def check(self) -> None:
        """Refuse (:class:`ConfigError`) a parameter of the file or the overrides that its node does not have: the
        shipped YAML of each node holds every one of its parameters."""
        bad = []
        sections = {k.lstrip("/"): v for k, v in self._file.items() if k != "/**" and isinstance(v, dict)}
        for node, params in [*self.overrides.items(),
                             *((n, v.get("ros__parameters") or {}) for n, v in sections.items())]:
            base = next((n for n in _NODES if node == n or node.startswith(n + "_")), None)
            known = set(self.shipped(base)) if base else set()
            bad += [f"{node}.{p}" for p in params if p not in known]
        if bad:
            raise ConfigError(f"unknown parameter(s) {', '.join(sorted(bad))}: see config/<node>.yaml for each "
                              "node's parameters")


_NODES = ("bag_player", "calibration_node", "feature_node", "pose_node", "segmentation_node", "dense_node",
          "inspection_node")
