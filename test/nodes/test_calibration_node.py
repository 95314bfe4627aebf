"""calibration_node in its own process, per drone namespace: load mode and calibrate mode."""

from __future__ import annotations

import subprocess

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.core.calibration_output import camera_info_yaml, read_camera_info_yaml
from wing_inspection.core.camera import CameraModel
from wing_inspection.io.convert import numpy_to_image
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.sim.chessboard import Board, board_poses, render_board

CAM = CameraModel(640, 480, [[550.0, 0, 325.0], [0, 552.0, 237.0], [0, 0, 1]], [-0.12, 0.08, 0.0005, -0.0004, -0.01])


def start(venv_bin, log, ns, *params):
    args = [str(venv_bin / "calibration_node"), "--ros-args", "-r", f"__ns:={ns}"]
    for p in params:
        args += ["-p", p]
    out = open(log, "w")  # noqa: SIM115
    return subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT)


def test_load_mode_latches_and_follows_image_stamps(node, tmp_path, venv_bin):
    yaml_path = tmp_path / "drone1.yaml"
    yaml_path.write_text(camera_info_yaml(CAM))
    kit = RclpyKit()
    infos = []
    node.create_subscription(kit.cls("sensor_msgs/msg/CameraInfo"), "/drone1/camera/camera_info", infos.append,
                             reliable_qos(depth=10, transient_local=True))
    pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), "/drone1/camera/image_raw", reliable_qos(10))
    log = tmp_path / "node.log"
    proc = start(venv_bin, log, "/drone1/camera", "mode:=load", f"camera_info_url:=file://{yaml_path}")
    try:
        assert spin_until(node, lambda: len(infos) >= 1, 60), log.read_text()  # latched, arrives without images
        assert spin_until(node, lambda: pub.get_subscription_count() > 0, 30)
        img = numpy_to_image(np.zeros((480, 640), np.uint8), "mono8", kit, stamp_ns=1_234_000_000_567,
                             frame_id="drone1/camera")
        pub.publish(img)
        assert spin_until(node, lambda: any(i.header.stamp.sec == 1234 for i in infos), 30), log.read_text()
    finally:
        stop_node(proc, log)
    stamped = [i for i in infos if i.header.stamp.sec == 1234][0]
    assert stamped.header.stamp.nanosec == 567 and stamped.header.frame_id == "drone1/camera"
    assert np.allclose(np.asarray(stamped.k).reshape(3, 3), CAM.K) and stamped.distortion_model == "plumb_bob"


def test_calibrate_mode_from_image_stream(node, tmp_path, venv_bin):
    kit = RclpyKit()
    infos = []
    node.create_subscription(kit.cls("sensor_msgs/msg/CameraInfo"), "/drone2/camera/camera_info", infos.append,
                             reliable_qos(depth=10, transient_local=True))
    pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), "/drone2/camera/image_raw", reliable_qos(50))
    cpub = node.create_publisher(kit.cls("sensor_msgs/msg/CompressedImage"), "/drone2/camera/image_raw/compressed",
                                 reliable_qos(10))
    log = tmp_path / "node.log"
    out = tmp_path / "calib"
    proc = start(venv_bin, log, "/drone2/camera", "mode:=calibrate", "views_needed:=10", f"output_dir:={out}")
    try:
        assert spin_until(node, lambda: pub.get_subscription_count() > 0 and cpub.get_subscription_count() > 0, 60), \
            log.read_text()
        # malformed images first: an unknown encoding, data shorter than step x height, an empty image, a
        # CompressedImage that is not JPEG/PNG; each is logged and skipped, and the stream after them calibrates
        bad = [{"height": 2, "width": 2, "encoding": "yuv9", "step": 2, "data": np.zeros(4, np.uint8)},
               {"height": 480, "width": 640, "encoding": "mono8", "step": 640, "data": np.zeros(1000, np.uint8)},
               {"height": 0, "width": 0, "encoding": "mono8", "step": 0}]
        spin_until(node, lambda: False, 1.0)  # let the reverse direction of discovery settle
        for k, fields in enumerate(bad):
            pub.publish(kit.new("sensor_msgs/msg/Image", {"header": {"stamp": {"sec": 50 + k}}, **fields}))
            spin_until(node, lambda: False, 0.4)  # the node keeps at most 2 queued
        cpub.publish(kit.new("sensor_msgs/msg/CompressedImage", {"header": {"stamp": {"sec": 60}}, "format": "jpeg",
                                                                 "data": np.arange(64, dtype=np.uint8)}))
        spin_until(node, lambda: False, 0.4)
        rng = np.random.default_rng(7)
        board = Board()
        for k, T in enumerate(board_poses(CAM, board, 20, rng)):
            img = render_board(CAM, board, T, rng)
            pub.publish(numpy_to_image(img, "mono8", kit, stamp_ns=(100 + k) * 10**9, frame_id="drone2/camera"))
            spin_until(node, lambda: False, 0.4)  # a drone's frame rate; the node keeps at most 2 queued
        assert spin_until(node, lambda: len(infos) >= 1, 60), log.read_text()
    finally:
        stop_node(proc, log)
    est = np.asarray(infos[0].k).reshape(3, 3)
    assert abs(est[0, 0] / CAM.fx - 1) < 0.005 and abs(est[0, 2] - CAM.cx) < 2.0
    assert (out / "camera_info.yaml").is_file() and (out / "calibration.json").is_file()
    assert abs(read_camera_info_yaml(out / "camera_info.yaml").fy / CAM.fy - 1) < 0.005
    text = log.read_text()
    assert "calibrated from 10 views" in text
    assert text.count("skipping an image") >= 4, text   # the three bad Images and the bad CompressedImage
