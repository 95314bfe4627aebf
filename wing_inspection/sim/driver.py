"""Simulated drone camera drivers: a recorded flight republished live, as the drones' drivers would send it.

``python -m wing_inspection.sim.driver BAG DRONE:TRANSPORT[,...] [--period S] [--duration S]``

Each drone's images go out as ``sensor_msgs/CompressedImage`` JPEG on ``/<drone>/camera/image_raw/compressed``
(TRANSPORT ``compressed``) or raw ``sensor_msgs/Image`` on ``/<drone>/camera/image_raw`` (``raw``), with
``camera_info`` before every image, all with ``qos_profile_sensor_data`` (best effort, volatile). The driver waits
until each image topic has ``--subscribers`` readers (a graph's segmentation, feature and dense nodes), then sends
one image every ``--period`` seconds in stamp order. ``--duration`` loops the flight until that many seconds have
passed: each loop's stamps are shifted past the previous loop's, so every image is new to the graph (a long live
stream of the same aircraft). Prints ``sent N images`` and exits 0.
"""

from __future__ import annotations

import argparse
import sys
import time

LOOP_GAP_NS = 10**9   # between the last image of a loop and the first of the next (stamps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wing_inspection.sim.driver", description=__doc__.split("\n")[0])
    ap.add_argument("bag", help="a recorded flight (mcap, db3 or ROS 1 bag)")
    ap.add_argument("drones", help="DRONE:TRANSPORT[,...], TRANSPORT raw or compressed, e.g. drone1:compressed,drone2:raw")
    ap.add_argument("--period", type=float, default=0.5, help="seconds between images (default 0.5)")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="loop the flight until this many seconds have passed (default 0: the flight once)")
    ap.add_argument("--subscribers", type=int, default=3, help="readers each image topic must have before sending")
    ap.add_argument("--wait", type=float, default=300.0, help="give up after this long without those readers")
    args = ap.parse_args(argv)
    try:
        transports = dict(item.split(":") for item in args.drones.split(","))
    except ValueError:
        ap.error(f"drones: DRONE:TRANSPORT[,...], not {args.drones!r}")
    bad = {t for t in transports.values() if t not in ("raw", "compressed")}
    if bad:
        ap.error(f"unknown transport {', '.join(sorted(bad))}: raw or compressed")

    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import deserialize_message

    from wing_inspection.io.bag import BagReader
    from wing_inspection.io.convert import image_msg_to_rgb8, numpy_to_compressed
    from wing_inspection.io.kit import RclpyKit
    from wing_inspection.nodes.common import configure_ros_environment

    configure_ros_environment()
    rclpy.init()
    node = rclpy.create_node("drone_driver")
    kit = RclpyKit()
    msgs = []   # (stamp, drone, kind, message), the compressed transport's images encoded once
    with BagReader(args.bag) as reader:
        wanted = {f"/{d}/camera/image_raw": d for d in transports} | {f"/{d}/camera/camera_info": d for d in transports}
        for topic, typ, _, raw in reader.raw_messages(list(wanted)):
            msg = deserialize_message(bytes(raw), kit.cls(typ))   # rosbags' CDR is rclpy's
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            kind = "image" if typ.endswith("/Image") else "info"
            if kind == "image" and transports[wanted[topic]] == "compressed":
                out = numpy_to_compressed(image_msg_to_rgb8(msg), kit, fmt="jpeg", quality=95)
                out.header = msg.header
                msg = out
            msgs.append((stamp, wanted[topic], kind, msg))
    if not any(kind == "image" for _, _, kind, _ in msgs):
        print(f"no images of {', '.join(transports)} in {args.bag}", file=sys.stderr)
        return 2
    msgs.sort(key=lambda m: (m[0], m[2] != "info"))
    loop_ns = msgs[-1][0] - msgs[0][0] + LOOP_GAP_NS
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
    deadline = time.monotonic() + args.wait
    while any(pubs[(d, "image")].get_subscription_count() < args.subscribers for d in transports):
        if time.monotonic() > deadline:
            print(f"no {args.subscribers} subscribers on every image topic after {args.wait:.0f} s", file=sys.stderr)
            return 1
        rclpy.spin_once(node, timeout_sec=0.2)
    time.sleep(2.0)
    sent, loop, t0 = 0, 0, time.monotonic()
    while True:
        for stamp, d, kind, msg in msgs:
            if loop:
                s = stamp + loop * loop_ns
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(s, 10**9)
            pubs[(d, kind)].publish(msg)
            if kind == "image":
                sent += 1
                time.sleep(args.period)
            if args.duration and time.monotonic() - t0 >= args.duration:
                break
        loop += 1
        if not args.duration or time.monotonic() - t0 >= args.duration:
            break
    print(f"sent {sent} images in {loop} loop{'s' if loop != 1 else ''}", flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
