"""``wing-inspect info``: what a bag holds."""

from __future__ import annotations

import argparse
import json


def _cmd_info(args: argparse.Namespace) -> int:
    from wing_inspection.io.bag import BagReader
    from wing_inspection.io.info import bag_summary, format_summary

    with BagReader(args.bag) as reader:
        summary = bag_summary(reader)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def add_parsers(sub) -> None:
    """The ``info`` subcommand."""
    p = sub.add_parser("info", help="list a bag's topics, types, counts, rates, image sizes, camera_info",
                       description="Print what a bag holds: every topic with its type, message count and rate; "
                                   "image sizes and encodings; whether each camera has camera_info beside it. "
                                   "Reads ROS 1 .bag, ROS 2 bag folders, .mcap and .db3 files.")
    p.add_argument("bag", help="bag file or ROS 2 bag folder")
    p.add_argument("--json", action="store_true", help="print one JSON object (with a 'topics' list)")
    p.set_defaults(func=_cmd_info)
