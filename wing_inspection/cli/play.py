"""``wing-inspect play``: publish a bag over ROS 2 (the bag_player node)."""

from __future__ import annotations

import argparse


def _cmd_play(args: argparse.Namespace) -> int:
    from wing_inspection.nodes import bag_player

    ros_args = ["--ros-args", "-p", f"bag:={args.bag}", "-p", f"rate:={float(args.rate)}",
                "-p", f"wait_for_subscribers:={args.wait_for_subscribers}",
                "-p", f"reliable:={'false' if args.best_effort else 'true'}"]
    if args.namespace:
        ros_args += ["-p", f"namespace:={args.namespace}"]
    return bag_player.main(["bag_player", *ros_args])


def add_parsers(sub) -> None:
    """The ``play`` subcommand."""
    p = sub.add_parser("play", help="publish a bag's images and camera_info over ROS 2 (bag_player node)",
                       description="Start the bag_player node on BAG. Topics keep their names unless "
                                   "--namespace is given.")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="1 recorded rate (default), 0 as fast as subscribers keep up")
    p.add_argument("--namespace", default="", help="publish under this namespace, e.g. /drone2")
    p.add_argument("--best-effort", action="store_true", help="BEST_EFFORT instead of RELIABLE QoS")
    p.add_argument("--wait-for-subscribers", type=int, default=1, help="subscribers per topic to wait for (0: none)")
    p.set_defaults(func=_cmd_play)
