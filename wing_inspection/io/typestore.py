"""rosbags typestores holding the ROS 2 Jazzy (or ROS 1 Noetic) types plus our own messages.

Our messages are registered from the very ``.msg`` files that the rosidl build compiles for rclpy,
so a bag written here carries the same types (and RIHS01 hashes) that rclpy nodes publish.
"""

from __future__ import annotations

import functools
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MSG_PACKAGE = "wing_inspection_msgs"
MSG_NAMES = ("DamageFinding", "Features", "Matches", "InspectionReport")


def msg_dir() -> Path:
    """Folder of our ``.msg`` sources: the interface package's ``msg/`` in the repository, or the installed
    interface package's share (found through the ament index, e.g. in a colcon workspace, or in the venv)."""
    from wing_inspection.paths import share_candidates

    repo = Path(__file__).resolve().parents[2] / "interfaces" / MSG_PACKAGE / "msg"
    candidates = share_candidates(MSG_PACKAGE, "msg", repo)
    for cand in candidates:
        if (cand / "Features.msg").is_file():
            return cand
    raise FileNotFoundError(
        "wing_inspection message definitions not found; looked in "
        + ", ".join(str(c) for c in candidates)
        + " (run the README's install command, or source the colcon workspace's install/setup.bash)"
    )


def custom_types() -> dict:
    """Field definitions of our messages, parsed from ``msg/*.msg``."""
    types: dict = {}
    folder = msg_dir()
    for name in MSG_NAMES:
        text = (folder / f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"{MSG_PACKAGE}/msg/{name}"))
    return types


@functools.cache
def typestore(ros1: bool = False) -> Typestore:
    """ROS 2 Jazzy typestore (or ROS 1 Noetic when ``ros1``) with our messages registered."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    store.register(custom_types())
    return store
