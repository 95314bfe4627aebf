"""Where the package's data files are: the repository (editable install) or ``<prefix>/share``."""

from __future__ import annotations

import sys
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]


def share_dir(name: str) -> Path:
    """Folder ``name`` (``config``, ``msg``) of the repository or of ``<prefix>/share/wing_inspection``."""
    for cand in (_REPO / name, Path(sys.prefix) / "share" / "wing_inspection" / name):
        if cand.is_dir():
            return cand
    raise FileNotFoundError(f"wing_inspection data folder {name!r} not found (run the README's install command)")


def config_file(name: str) -> Path:
    """A file of ``config/``, e.g. ``config_file("fastdds.xml")``."""
    path = share_dir("config") / name
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} is missing")
    return path
