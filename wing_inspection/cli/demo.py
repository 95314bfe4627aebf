"""``wing-inspect demo``: the main job, no arguments."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_demo(args: argparse.Namespace) -> int:
    from wing_inspection.demo import run_demo

    return run_demo(Path(args.out), graph=args.graph)


def add_parsers(sub) -> None:
    """The ``demo`` subcommand."""
    p = sub.add_parser("demo", help="simulate a 2-drone flight with dents and run the pipeline on it",
                       description="The main job with no arguments: simulate, then run every stage that is "
                                   "available, writing everything under --out.")
    p.add_argument("--out", default="demo_run", help="run folder (default ./demo_run)")
    p.add_argument("--graph", action="store_true", help="run the ROS 2 node graph instead of the offline path")
    p.set_defaults(func=_cmd_demo)
