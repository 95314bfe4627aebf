"""Real rclpy nodes in separate processes: custom messages, 12 MP images over both QoS, a discovery server."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.ros import HELPERS, finish, spin_until, start_helper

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


def test_processes_find_each_other_through_a_discovery_server(tmp_path):
    """`wing-inspect discovery` (the wheels' Fast DDS Discovery Server): a publisher and a listener that know only
    the server find each other through it; a listener on the same domain without it does not see them (discovery
    no longer goes by multicast)."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:   # a free UDP port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server_log = tmp_path / "server.log"
    with open(server_log, "w") as out:
        server = subprocess.Popen([sys.executable, "-m", "wing_inspection.cli", "discovery", "--listen", "127.0.0.1",
                                   "--port", str(port)], stdout=out, stderr=subprocess.STDOUT)
    env = {**os.environ, "ROS_DISCOVERY_SERVER": f"127.0.0.1:{port}"}
    logs = {k: tmp_path / f"{k}.log" for k in ("pub", "client", "outsider")}

    def helper(script, *args, log, env):
        return subprocess.Popen([sys.executable, str(HELPERS / script), *args], stdout=open(log, "w"),  # noqa: SIM115
                                stderr=subprocess.STDOUT, env=env)

    try:
        listen = helper("listener.py", "/ds_test/features", "20", log=logs["client"], env=env)
        outsider = helper("listener.py", "/ds_test/features", "20", log=logs["outsider"], env=dict(os.environ))
        pub = helper("publisher.py", "features", "/ds_test/features", "5", log=logs["pub"], env=env)
        assert finish(pub, logs["pub"], 60) == 0, logs["pub"].read_text()
        assert finish(listen, logs["client"], 60) == 0 and finish(outsider, logs["outsider"], 60) == 0
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert "Server is running" in server_log.read_text(), server_log.read_text()
    assert "received 5" in logs["client"].read_text(), logs["client"].read_text()
    assert "received 0" in logs["outsider"].read_text(), logs["outsider"].read_text()


def test_the_wheels_fast_dds_is_built_without_its_security_plugins():
    """The evidence behind README's "Secured fleet networks": the Fast DDS library the ros-jazzy wheels install
    says security is disabled and holds none of the builtin plugins (PKI-DH authentication, AES-GCM-GMAC
    cryptography, Access-Permissions), so DDS security needs a system ROS 2. Should a wheel ever ship them, this
    fails, and the graph can get its own keystore."""
    import sys
    from pathlib import Path

    libs = sorted(Path(sys.prefix, "lib").glob("libfastrtps.so*"))
    assert libs, f"no libfastrtps in {Path(sys.prefix, 'lib')}"
    data = libs[0].read_bytes()
    assert b"security is disabled" in data
    assert not any(name in data for name in (b"PKI-DH", b"AES-GCM-GMAC", b"Access-Permissions"))
