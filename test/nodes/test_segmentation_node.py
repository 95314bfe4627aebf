"""segmentation_node in its own process: parts/mask and parts/masked_image per image, same header, bad input skipped."""

from __future__ import annotations

import subprocess

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.core.evaluation import mask_iou
from wing_inspection.io.convert import image_to_numpy, numpy_to_image
from wing_inspection.io.kit import RclpyKit, stamp_to_ns
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.sim.flight import SimConfig, render_flight


def test_segmentation_node_masks_every_image(node, tmp_path, venv_bin):
    kit = RclpyKit()
    masks, masked = [], []
    image_cls = kit.cls("sensor_msgs/msg/Image")
    node.create_subscription(image_cls, "/drone2/camera/parts/mask", masks.append, reliable_qos(50))
    node.create_subscription(image_cls, "/drone2/camera/parts/masked_image", masked.append, reliable_qos(50))
    pub = node.create_publisher(image_cls, "/drone2/camera/image_raw", reliable_qos(50))
    log = tmp_path / "node.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(venv_bin / "segmentation_node"), "--ros-args", "-r", "__ns:=/drone2/camera",
                                 "-p", "threads:=1", "-p", f"output_dir:={tmp_path / 'overlays'}",
                                 "-p", "overlay_every:=2"], stdout=out, stderr=subprocess.STDOUT)
    try:
        ready = lambda: (pub.get_subscription_count() > 0  # noqa: E731
                         and node.count_publishers("/drone2/camera/parts/mask") > 0
                         and node.count_publishers("/drone2/camera/parts/masked_image") > 0)
        assert spin_until(node, ready, 60), log.read_text()
        spin_until(node, lambda: False, 1.0)
        cfg = SimConfig.from_preset("demo", seed=8, drones=1, images_per_drone=3, width=480, height=360)
        views = [r for _, _, r in render_flight(cfg)]
        pub.publish(kit.new("sensor_msgs/msg/Image", {"height": 2, "width": 2, "encoding": "yuv9", "step": 2,
                                                      "data": np.zeros(4, np.uint8)}))
        pub.publish(kit.new("sensor_msgs/msg/Image", {"height": 0, "width": 0, "encoding": "rgb8", "step": 0}))
        for k, r in enumerate(views):
            pub.publish(numpy_to_image(r.rgb, "rgb8", kit, stamp_ns=(5 + k) * 10**9, frame_id="drone2/camera"))
        assert spin_until(node, lambda: len(masks) == 3 and len(masked) == 3, 120), log.read_text()
    finally:
        stop_node(proc, log, 30)
    assert [stamp_to_ns(m.header.stamp) for m in masks] == [(5 + k) * 10**9 for k in range(3)]
    assert all(m.encoding == "mono8" and m.header.frame_id == "drone2/camera" for m in masks)
    labels = [image_to_numpy(m) for m in masks]
    iou = mask_iou(labels, [r.part for r in views])
    assert iou["mean"] > 0.8, iou
    for lab, msg in zip(labels, masked):
        rgb = image_to_numpy(msg)
        assert rgb.shape == (360, 480, 3) and not rgb[lab == 0].any() and rgb[lab > 0].any()
    text = log.read_text()
    assert text.count("skipping image") >= 2 and "unknown image encoding" in text
    # every 2nd image's part overlay (Fig. 15) for the inspection report, named by its stamp; nothing half written
    written = sorted(p.name for p in (tmp_path / "overlays").iterdir())
    assert written == [f"overlay_{5 * 10**9}.png", f"overlay_{7 * 10**9}.png"], written
    import cv2

    ov = cv2.imread(str(tmp_path / "overlays" / written[0]))[..., ::-1]
    assert ov.shape == (360, 480, 3) and np.abs(ov.astype(int) - views[0].rgb).max() > 50   # coloured parts
