"""Real rclpy nodes in separate processes: custom messages, 12 MP images over both QoS."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.ros import finish, spin_until, start_helper

from wing_inspection.io.convert import image_to_numpy
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import best_effort_qos, reliable_qos


def test_custom_features_message_between_processes(node, tmp_path):
    kit = RclpyKit()
    got = []
    sub = node.create_subscription(kit.cls("wing_inspection_msgs/msg/Features"), "/test/features",
                                   got.append, reliable_qos(depth=20))
    log = tmp_path / "pub.log"
    proc = start_helper("publisher.py", "features", "/test/features", "5", "reliable", log=log)
    ok = spin_until(node, lambda: len(got) >= 5, timeout_s=60)
    assert finish(proc, log) == 0, log.read_text()
    node.destroy_subscription(sub)
    assert ok, f"received {len(got)} of 5 Features messages; publisher log:\n{log.read_text()}"
    for k, msg in enumerate(got):
        n = 100 + k
        kp = np.frombuffer(msg.keypoints, np.float32)
        assert msg.image_id == f"drone1/{k:06d}" and msg.header.stamp.sec == k
        assert kp.shape == (2 * n,) and np.array_equal(kp, np.arange(2 * n, dtype=np.float32) * (k + 1))
        assert msg.descriptor_dim == 4 and len(msg.descriptors) == 4 * n


@pytest.mark.parametrize("qos_name", ["reliable", "best_effort"])
def test_12mp_image_between_processes(node, tmp_path, qos_name):
    """Without the Fast DDS profile, best effort delivers nothing above ~512 KiB (ROS_WHEELS.md)."""
    kit = RclpyKit()
    got = []
    qos = reliable_qos(depth=5) if qos_name == "reliable" else best_effort_qos(depth=5)
    topic = f"/test/image_{qos_name}"

    def keep(msg):
        arr = image_to_numpy(msg)
        got.append((arr.shape, int(arr[0, 0, 0]), int(arr[1, :, :].astype(np.int64).sum())))

    sub = node.create_subscription(kit.cls("sensor_msgs/msg/Image"), topic, keep, qos)
    log = tmp_path / "pub.log"
    proc = start_helper("publisher.py", "image12mp", topic, "5", qos_name, log=log)
    spin_until(node, lambda: len(got) >= 5 or proc.poll() is not None, timeout_s=120)
    spin_until(node, lambda: len(got) >= 5, timeout_s=2)
    assert finish(proc, log) == 0, log.read_text()
    node.destroy_subscription(sub)
    expected_row1 = int(np.random.default_rng(0).integers(0, 255, size=(3000, 4000, 3), dtype=np.uint8)[1]
                        .astype(np.int64).sum())
    if qos_name == "reliable":
        assert [g[1] for g in got] == [0, 1, 2, 3, 4]
    else:
        assert len(got) >= 3, f"best effort delivered {len(got)} of 5 12 MP images"
    assert all(g[0] == (3000, 4000, 3) and g[2] == expected_row1 for g in got)
