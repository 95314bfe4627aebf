"""The torch device a stage runs on: ``auto`` (CUDA when torch sees one), ``cpu`` or ``cuda[:N]``."""

from __future__ import annotations

from wing_inspection.errors import WingInspectionError


def resolve_device(name: str, error: type[Exception] = WingInspectionError) -> str:
    """The device for ``name``; ``error`` (the stage's own error class) when it cannot be had."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise error(f"device {name!r} asked for but torch sees no CUDA device; use device:=cpu")
    if name != "cpu" and not name.startswith("cuda"):
        raise error(f"unknown device {name!r}; use cpu, cuda or auto")
    return name
