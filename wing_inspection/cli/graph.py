"""``wing-inspect graph`` and ``run``: every module as a ROS 2 node (a process each, or one executor)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wing_inspection.cli.common import graph_options


def _cmd_graph(args: argparse.Namespace, in_process: bool = False) -> int:
    from wing_inspection.graph import GraphConfig, GraphError, run_graph

    live = tuple(d for d in (getattr(args, "live", None) or "").split(",") if d.strip())
    cfg = GraphConfig(drones=args.drones, live=live, reference_path=args.reference or "", rate=args.rate,
                      settle_s=args.settle, timeout_s=args.timeout, calibrate=not args.no_calibrate,
                      board=tuple(args.board) if args.board else (9, 6), square_m=args.square_mm / 1000.0,
                      record=not args.no_record, aircraft_id=args.aircraft_id, overrides=tuple(args.set or ()),
                      params_file=args.params or "", feature_nodes=args.feature_nodes,
                      overwrite=args.overwrite)
    try:
        res = run_graph(None if live else args.bag, Path(args.out), cfg, in_process=in_process)
    except GraphError as err:
        print(f"wing-inspect {'run' if in_process else 'graph'}: {err}", file=sys.stderr)
        return err.code
    print(f"report: {res['report']}; outputs recorded in {Path(args.out) / 'outputs.mcap'}")
    for err in res.get("report_errors", []):
        print(f"  report error ({err.get('stage')}): {err.get('message')}", file=sys.stderr)
    return 4 if res.get("report_errors") else 0


def _cmd_run(args: argparse.Namespace) -> int:
    return _cmd_graph(args, in_process=True)


def add_parsers(sub) -> None:
    """The ``graph``, ``run`` subcommands."""
    p = sub.add_parser("graph", help="every module as its own ROS 2 process, fed by a bag or by live drones",
                       description="Starts calibration, segmentation and feature nodes per drone, then the pose, "
                                   "dense and inspection nodes, each its own process with parameters from "
                                   "config/*.yaml (written per run to OUT/params/), plays the bag (or, with "
                                   "--live, takes what drivers or `ros2 bag play` publish on "
                                   "/<drone>/camera/image_raw[/compressed] and camera_info), records every "
                                   "output topic into OUT/outputs.mcap, waits for the report and stops the nodes. "
                                   "A std_srvs/Trigger on /inspection/finish ends the run early (its response "
                                   "names the report). A node that fails is named with its exit code (exit 3).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="play this bag (mcap, db3 folder, ROS 1 .bag)")
    src.add_argument("--live", metavar="DRONE[,DRONE...]",
                     help="no bag: process these drones' live topics until /inspection/finish is called or "
                          "--settle seconds pass without a new image (use --no-calibrate when the drivers "
                          "publish camera_info)")
    p.add_argument("--out", required=True)
    graph_options(p)
    p.set_defaults(func=_cmd_graph)

    p = sub.add_parser("run", help="the same nodes as `graph`, all in this process on one executor",
                       description="The graph's nodes, parameters and completion rule, but every node in this one "
                                   "process spun by one executor (no child processes): for embedding, debugging "
                                   "and machines where many processes are unwelcome. Same outputs as `graph`.")
    p.add_argument("bag")
    p.add_argument("--out", required=True)
    graph_options(p)
    p.set_defaults(func=_cmd_run)
