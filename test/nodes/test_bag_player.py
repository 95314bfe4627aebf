"""bag_player as its own process: a subscriber in another process receives every message."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from helpers.ros import spin_until

from wing_inspection.core.camera import CameraModel
from wing_inspection.io.bag import BagWriter
from wing_inspection.io.convert import image_to_numpy, model_to_camera_info, numpy_to_image
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos

N = 25


def write_flight(path, fmt):
    cam = CameraModel(320, 240, [[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    with BagWriter(path, fmt) as w:
        w.write("/drone1/camera/camera_info", "sensor_msgs/msg/CameraInfo", model_to_camera_info(cam, w.kit), 0)
        for k in range(N):
            for d in (1, 2):
                t = k * 40_000_000 + d * 1_000_000
                img = np.full((240, 320, 3), (k * 7 + d) % 256, np.uint8)
                w.write(f"/drone{d}/camera/image_raw", "sensor_msgs/msg/Image",
                        numpy_to_image(img, "rgb8", w.kit, stamp_ns=t, frame_id=f"drone{d}"), t)


@pytest.mark.parametrize("fmt,rate", [("mcap", 0.0), ("bag", 4.0)])
def test_player_delivers_every_message(node, tmp_path, venv_bin, fmt, rate):
    bag = tmp_path / ("flight.bag" if fmt == "bag" else "flight")
    write_flight(bag, fmt)
    kit = RclpyKit()
    got: dict[str, list[int]] = {"/replay/drone1/camera/image_raw": [], "/replay/drone2/camera/image_raw": []}
    infos = []
    subs = []

    def keep(topic):
        def cb(msg):
            time.sleep(0.005)  # a subscriber slower than the player must still get everything
            got[topic].append(int(image_to_numpy(msg)[0, 0, 0]))
        return cb

    for topic in got:
        subs.append(node.create_subscription(kit.cls("sensor_msgs/msg/Image"), topic, keep(topic), reliable_qos(100)))
    subs.append(node.create_subscription(kit.cls("sensor_msgs/msg/CameraInfo"), "/replay/drone1/camera/camera_info",
                                         infos.append, reliable_qos(100)))
    log = tmp_path / "player.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(venv_bin / "bag_player"), "--ros-args", "-p", f"bag:={bag}",
                                 "-p", f"rate:={rate}", "-p", "namespace:=/replay", "-p", "depth:=50"],
                                stdout=out, stderr=subprocess.STDOUT)
    total = lambda: sum(len(v) for v in got.values())  # noqa: E731
    spin_until(node, lambda: total() == 2 * N or proc.poll() is not None, timeout_s=120)
    spin_until(node, lambda: total() == 2 * N, timeout_s=5)
    code = proc.wait(timeout=30)
    for s in subs:
        node.destroy_subscription(s)
    assert code == 0, log.read_text()
    for d in (1, 2):
        assert got[f"/replay/drone{d}/camera/image_raw"] == [(k * 7 + d) % 256 for k in range(N)], log.read_text()
    assert len(infos) == 1 and infos[0].k[0] == 300.0
    assert "played 51 messages" in log.read_text()


def test_player_reports_a_missing_bag(tmp_path, venv_bin):
    res = subprocess.run([str(venv_bin / "bag_player"), "--ros-args", "-p", f"bag:={tmp_path / 'none.mcap'}"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "bag not found" in res.stderr
