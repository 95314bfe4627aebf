"""Test-wide set-up: each pytest run gets its own ROS domain, localhost discovery and log folder.

Set before any test imports rclpy, and inherited by the node processes tests start.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

# a random domain, not one from the pid: runs started one after the other got neighbouring pids, one domain
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + int.from_bytes(os.urandom(2), "little") % 101))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="wing_ros_log_"))
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")  # node logs are read by the tests
REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds.xml"))
SHARED_DATA = REPO.parent / "shared" / "data"
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def shared_data() -> Path:
    """The read-only real images (``../shared/data``)."""
    if not SHARED_DATA.is_dir():
        raise FileNotFoundError(f"{SHARED_DATA} missing: tests expect shared/data beside the repository")
    return SHARED_DATA


@pytest.fixture(scope="module")
def venv_bin() -> Path:
    """bin/ of the environment running the tests (console scripts live there)."""
    return VENV_BIN
