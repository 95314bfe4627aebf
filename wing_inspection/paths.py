"""Where the package's data files are: the repository (editable install), the ament index (a colcon workspace
or any ROS install: ``<prefix>/share/wing_inspection``), or ``<sys.prefix>/share`` (a plain pip install)."""

from __future__ import annotations

import sys
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
PACKAGE = "wing_inspection"


def ament_share(package: str) -> Path | None:
    """``share/<package>`` of the first prefix on ``AMENT_PREFIX_PATH`` that has it, or None."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(package))
    except (PackageNotFoundError, OSError, ValueError):   # not indexed, or AMENT_PREFIX_PATH unset
        return None


def share_candidates(package: str, name: str, in_repo: Path) -> list[Path]:
    """Where folder ``name`` of ``package`` may be, in order: ``in_repo`` (an editable install), the package's
    share in the ament index, ``<sys.prefix>/share/<package>/<name>``."""
    candidates = [in_repo]
    share = ament_share(package)
    if share is not None:
        candidates.append(share / name)
    candidates.append(Path(sys.prefix) / "share" / package / name)
    return candidates


def share_dir(name: str) -> Path:
    """Folder ``name`` (``config``, ``models``, ``launch``) of the repository, of the package's share in the ament
    index, or of ``<sys.prefix>/share/wing_inspection``."""
    candidates = share_candidates(PACKAGE, name, _REPO / name)
    for cand in candidates:
        if cand.is_dir():
            return cand
    raise FileNotFoundError(f"wing_inspection data folder {name!r} not found in " + ", ".join(map(str, candidates))
                            + " (run the README's install command, or source the workspace's install/setup.bash)")


def config_file(name: str) -> Path:
    """A file of ``config/``, e.g. ``config_file("fastdds.xml")``."""
    path = share_dir("config") / name
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} is missing")
    return path
