"""Helpers for tests that spin real rclpy nodes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import rclpy

HELPERS = Path(__file__).resolve().parent


def spin_until(node, condition: Callable[[], bool], timeout_s: float = 60.0) -> bool:
    """Spin ``node`` until ``condition()`` or ``timeout_s`` (a guard against hangs, not a speed check)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        if condition():
            return True
    return condition()


def start_helper(script: str, *args: str, log: Path) -> subprocess.Popen:
    """Start ``test/helpers/<script>`` in its own Python process with stdout+stderr into ``log``."""
    out = open(log, "w")  # noqa: SIM115 - closed by the process end
    return subprocess.Popen([sys.executable, str(HELPERS / script), *args], stdout=out, stderr=subprocess.STDOUT)


def finish(proc: subprocess.Popen, log: Path, timeout_s: float = 60.0) -> int:
    """Wait for ``proc`` (killing it after ``timeout_s``); return its exit code, failing with its log."""
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"{proc.args} did not finish; log:\n{log.read_text()[-3000:]}") from None


def stop_node(proc: subprocess.Popen, log: Path, timeout_s: float = 30.0) -> int:
    """SIGTERM a node (as ``ros2 launch`` does) and wait; on a hang dump its threads (SIGUSR1), kill, and fail."""
    if proc.poll() is not None:
        return proc.returncode
    proc.terminate()
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        proc.kill()
        proc.wait()
        raise AssertionError(f"{proc.args[0]} did not stop {timeout_s:.0f} s after SIGTERM; log:\n"
                             f"{log.read_text()[-6000:]}") from None
