"""A stand-in for drone camera drivers: ``python drone_driver.py BAG DRONE:TRANSPORT[,...] [PERIOD_S]``.

Republishes each drone's images from a simulated bag as a driver does: ``sensor_msgs/CompressedImage`` JPEG on
``/<drone>/camera/image_raw/compressed`` (TRANSPORT ``compressed``) or raw ``sensor_msgs/Image`` on
``/<drone>/camera/image_raw`` (``raw``), and ``camera_info`` with every image, all with
``qos_profile_sensor_data`` (best effort, volatile). Waits until each image topic has 3 subscribers
(segmentation, feature and dense nodes), sends one image every PERIOD_S seconds in stamp order, exits 0.
"""

from __future__ import annotations

import sys
import time

import rclpy
from rclpy.qos import qos_profile_sensor_data

from wing_inspection.io.bag import BagReader
from wing_inspection.io.convert import image_msg_to_rgb8, numpy_to_compressed
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import configure_ros_environment


def main() -> int:
    bag, spec = sys.argv[1], sys.argv[2]
    period = float(sys.argv[3]) if len(sys.argv) > 3 else 0.5
    transports = dict(item.split(":") for item in spec.split(","))
    configure_ros_environment()
    rclpy.init()
    node = rclpy.create_node("drone_driver")
    kit = RclpyKit()
    from rclpy.serialization import deserialize_message

    msgs = []   # (stamp, drone, kind, message)
    with BagReader(bag) as reader:
        wanted = {f"/{d}/camera/image_raw": d for d in transports} | {f"/{d}/camera/camera_info": d for d in transports}
        for topic, typ, _, raw in reader.raw_messages(list(wanted)):
            msg = deserialize_message(bytes(raw), kit.cls(typ))   # rosbags' CDR is rclpy's
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            msgs.append((stamp, wanted[topic], "image" if typ.endswith("/Image") else "info", msg))
    msgs.sort(key=lambda m: (m[0], m[2] != "info"))
    pubs = {}
    for d, transport in transports.items():
        if transport == "compressed":
            pubs[(d, "image")] = node.create_publisher(kit.cls("sensor_msgs/msg/CompressedImage"),
                                                       f"/{d}/camera/image_raw/compressed", qos_profile_sensor_data)
        else:
            pubs[(d, "image")] = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), f"/{d}/camera/image_raw",
                                                       qos_profile_sensor_data)
        pubs[(d, "info")] = node.create_publisher(kit.cls("sensor_msgs/msg/CameraInfo"), f"/{d}/camera/camera_info",
                                                  qos_profile_sensor_data)
    deadline = time.monotonic() + 300
    while any(pubs[(d, "image")].get_subscription_count() < 3 for d in transports):
        if time.monotonic() > deadline:
            print("no subscribers", file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.2)
    time.sleep(2.0)
    sent = 0
    for _, d, kind, msg in msgs:
        if kind == "image" and transports[d] == "compressed":
            out = numpy_to_compressed(image_msg_to_rgb8(msg), kit, fmt="jpeg", quality=95)
            out.header = msg.header
            msg = out
        pubs[(d, kind)].publish(msg)
        if kind == "image":
            sent += 1
            time.sleep(period)
    print(f"sent {sent} images", flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
