"""``wing-inspect``: the command line of wing_inspection.

Each subcommand is one stage of the pipeline (or a tool around it); ``wing-inspect SUBCOMMAND --help``
tells more. ROS is imported only by the subcommands that start nodes.
"""

from __future__ import annotations

import argparse
import logging
import sys

from wing_inspection import __version__
from wing_inspection.errors import WingInspectionError

DESCRIPTION = """\
wing_inspection turns drone camera images of an aircraft into a measured 3D surface and a
damage report (the six-module framework of Kuang, Rana and Zhao, AEC 2020, as ROS 2 nodes).

Start here:
  wing-inspect demo                       simulate a 2-drone flight and inspect it
  wing-inspect simulate --preset demo OUT write a simulated flight bag + ground truth
  wing-inspect info BAG                   what is in a bag (topics, rates, image sizes)
"""

# the modules of wing_inspection.cli, one per subcommand (graph holds run too), in --help order
COMMANDS = ("info", "play", "simulate", "calibrate", "study_features", "sparse", "train_segmenter", "segment", "inspect",
            "graph", "discovery", "pack", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wing-inspect", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"wing_inspection {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    import importlib

    for name in COMMANDS:
        importlib.import_module(f"wing_inspection.cli.{name}").add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except WingInspectionError as err:
        print(f"wing-inspect {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # missing files and the like, with the path in the message
        print(f"wing-inspect {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
