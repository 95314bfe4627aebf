"""feature_node in its own process: Features for every image, Matches for the selected pairs, survives bad input."""

from __future__ import annotations

import subprocess

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.io.convert import model_to_camera_info, numpy_to_image
from wing_inspection.io.feature_msgs import msg_to_features, msg_to_matches
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.sim.flight import SimConfig, drone_camera, render_flight

SMALL = SimConfig.from_preset("demo", width=480, height=360, drones=1)


def frames(n):
    return [r.rgb for _, _, r in render_flight(SMALL)[:n]]


def test_feature_node_publishes_features_and_matches(node, tmp_path, venv_bin):
    kit = RclpyKit()
    feats, matches = [], []
    node.create_subscription(kit.cls("wing_inspection_msgs/msg/Features"), "/drone1/camera/features", feats.append,
                             reliable_qos(50))
    node.create_subscription(kit.cls("wing_inspection_msgs/msg/Matches"), "/drone1/camera/matches", matches.append,
                             reliable_qos(50))
    pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), "/drone1/camera/image_raw", reliable_qos(50))
    info = node.create_publisher(kit.cls("sensor_msgs/msg/CameraInfo"), "/drone1/camera/camera_info", reliable_qos(10))
    cpub = node.create_publisher(kit.cls("sensor_msgs/msg/CompressedImage"), "/drone1/camera/image_raw/compressed",
                                 reliable_qos(10))
    log = tmp_path / "node.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(venv_bin / "feature_node"), "--ros-args", "-r", "__ns:=/drone1/camera",
                                 "-p", "extractor:=sift", "-p", "matcher:=mutual_nn", "-p", "nn_threshold:=0.9",
                                 "-p", "window:=2", "-p", "retrieval_k:=1", "-p", "verify_px:=1.5",
                                 "-p", f"output_dir:={tmp_path / 'features'}"], stdout=out, stderr=subprocess.STDOUT)
    try:
        # features/matches are volatile: wait until the node's publishers have matched our subscriptions too
        ready = lambda: (pub.get_subscription_count() > 0 and info.get_subscription_count() > 0  # noqa: E731
                         and cpub.get_subscription_count() > 0
                         and node.count_publishers("/drone1/camera/features") > 0
                         and node.count_publishers("/drone1/camera/matches") > 0)
        assert spin_until(node, ready, 60), log.read_text()
        spin_until(node, lambda: False, 1.0)  # let the reverse direction of discovery settle
        imgs = frames(4)
        bad = kit.new("sensor_msgs/msg/Image", {"height": 2, "width": 2, "encoding": "yuv9", "step": 2,
                                                "data": np.zeros(4, np.uint8)})
        pub.publish(bad)  # the node must log and go on
        cpub.publish(kit.new("sensor_msgs/msg/CompressedImage", {"header": {"stamp": {"sec": 3}}, "format": "png",
                                                                 "data": np.arange(64, dtype=np.uint8)}))
        # the lens for the matches' epipolar check; an uncalibrated camera_info (K all zero) is refused, not used
        info.publish(kit.new("sensor_msgs/msg/CameraInfo", {"width": 480, "height": 360}))
        info.publish(model_to_camera_info(drone_camera(SMALL, 0), kit, frame_id="drone1/camera"))
        spin_until(node, lambda: False, 0.5)
        for k, img in enumerate(imgs):
            pub.publish(numpy_to_image(img, "rgb8", kit, stamp_ns=(10 + k) * 10**9, frame_id="drone1/camera"))
        assert spin_until(node, lambda: len(feats) == 4 and len(matches) >= 6, 90), log.read_text()
    finally:
        stop_node(proc, log, 30)
    ids = [msg_to_features(f)[0] for f in feats]
    assert ids == [f"drone1/camera/{(10 + k) * 10**9}" for k in range(4)]
    _, _, f0 = msg_to_features(feats[0])
    assert len(f0) > 20 and f0.dim == 128 and f0.image_size == (480, 360)
    pairs = {(msg_to_matches(m)[0], msg_to_matches(m)[1]) for m in matches}
    # window 2: (0,1) (0,2) (1,2) (1,3) (2,3), plus one retrieval pair for image 3: (0,3)
    assert pairs == {(ids[a], ids[b]) for a, b in [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (0, 3)]}
    assert all(len(msg_to_matches(m)[2]) > 0 for m in matches if m.image_id1 == ids[1])
    text = log.read_text()
    assert "skipping image" in text and "unknown image encoding" in text and "corrupt png data" in text
    assert "bad camera_info" in text and "no camera_info" not in text
    # the counts for the inspection report (core/upstream.py): the same keypoints and pairs as the messages
    import json

    stats = json.loads((tmp_path / "features" / "feature_stats.json").read_text())
    assert list(stats["images"]) == ids and stats["extractor"] == "sift" and stats["window"] == 2
    assert stats["images"][ids[0]]["keypoints"] == len(f0)
    got = {(a, b): n for b, v in stats["images"].items() for a, n in v["matches"].items()}
    assert got == {(msg_to_matches(m)[0], msg_to_matches(m)[1]): len(msg_to_matches(m)[2]) for m in matches}
