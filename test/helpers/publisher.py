"""Publisher process for cross-process tests: ``python publisher.py MODE TOPIC COUNT [QOS]``.

MODE ``features``: wing_inspection_msgs/Features with keypoints k*[1..2N]; MODE ``image12mp``:
4000x3000 rgb8 images whose first pixel row holds the message index. Waits for a subscriber,
publishes, waits for acknowledgements (reliable), exits 0.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import rclpy

from wing_inspection.io.convert import numpy_to_image
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import best_effort_qos, configure_ros_environment, reliable_qos


def main() -> int:
    mode, topic, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    qos_name = sys.argv[4] if len(sys.argv) > 4 else "reliable"
    configure_ros_environment()
    rclpy.init()
    node = rclpy.create_node("test_publisher")
    kit = RclpyKit()
    qos = reliable_qos(depth=count) if qos_name == "reliable" else best_effort_qos(depth=count)
    typ = kit.cls("wing_inspection_msgs/msg/Features" if mode == "features" else "sensor_msgs/msg/Image")
    pub = node.create_publisher(typ, topic, qos)
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # let the subscriber's side of discovery finish too
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, size=(3000, 4000, 3), dtype=np.uint8) if mode == "image12mp" else None
    for k in range(count):
        if mode == "features":
            n = 100 + k
            msg = kit.new("wing_inspection_msgs/msg/Features", {
                "header": {"stamp": {"sec": k, "nanosec": 7}, "frame_id": "cam"},
                "image_id": f"drone1/{k:06d}", "extractor": "aliked", "image_width": 640, "image_height": 480,
                "keypoints": np.arange(2 * n, dtype=np.float32) * (k + 1),
                "scores": np.full(n, 0.5, np.float32), "descriptor_dim": 4,
                "descriptors": np.ones(4 * n, np.float32)})
        else:
            base[0, :, 0] = k
            msg = numpy_to_image(base, "rgb8", kit, stamp_ns=k * 1_000_000, frame_id="cam")
        pub.publish(msg)
        time.sleep(0.3 if qos_name != "reliable" else 0.0)
    if qos_name == "reliable":
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=30))
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
