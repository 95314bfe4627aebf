"""Listener process for cross-process tests: ``python listener.py TOPIC SECONDS``.

Subscribes to TOPIC (wing_inspection_msgs/Features, reliable) for SECONDS and prints ``received N``.
"""

from __future__ import annotations

import sys
import time

import rclpy

from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import configure_ros_environment, reliable_qos


def main() -> int:
    topic, seconds = sys.argv[1], float(sys.argv[2])
    configure_ros_environment()
    rclpy.init()
    node = rclpy.create_node("test_listener")
    got = []
    node.create_subscription(RclpyKit().cls("wing_inspection_msgs/msg/Features"), topic, got.append, reliable_qos(50))
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    print(f"received {len(got)}", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
