"""``wing-inspect inspect``: every module through the core functions (no ROS)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wing_inspection.cli.common import params_options, parse_board


def _cmd_inspect(args: argparse.Namespace) -> int:
    from wing_inspection.pipeline import PipelineConfig, run_pipeline

    over = list(args.set or ())
    if args.max_keypoints is not None:
        over.append(f"feature_node.max_keypoints={args.max_keypoints}")
    if args.no_refine_keypoints:
        over.append("feature_node.refine_keypoints=false")
    cfg = PipelineConfig(reference_path=args.reference or "", segmenter_path=args.segmenter or "",
                         max_images=args.max_images, dense_views=args.dense_views, fig17_views=args.fig17_views,
                         aircraft_id=args.aircraft_id, use_masks=not args.no_masks, params_file=args.params or "",
                         overrides=tuple(over), workers=args.workers, ray_address=args.ray or "")
    board = (args.board[0], args.board[1], args.square_mm / 1000.0) if args.board else None
    res = run_pipeline(args.bag, Path(args.out), cfg, board=board)
    for i, f in enumerate(res["inspection"]["findings"]):
        print(f"  finding {i + 1}: {f['kind']} on the {f['part'].replace('_', ' ')}, depth {f['depth_mm']:+.1f} mm, "
              f"area {f['area_mm2']:.0f} mm2 at {f['center_m']}")
    return 0 if not res["report"].errors else 4


def add_parsers(sub) -> None:
    """The ``inspect`` subcommand."""
    p = sub.add_parser("inspect", help="the offline pipeline: bag -> calibration, poses, masks, dense, mesh, report",
                       description="Every module through the core functions (no ROS): chessboard calibration per "
                                   "drone (when the bag has /<drone>/calibration/image_raw and --board is given, "
                                   "else the bag's camera_info), features and poses, part masks, masked dense MVS, "
                                   "Poisson mesh, deviation from --reference, findings; OUT/report.html and "
                                   "report.json. Exit 4 when a stage reported an error.")
    p.add_argument("bag")
    p.add_argument("--out", required=True)
    p.add_argument("--reference", help="reference mesh (PLY/OBJ/STL) in the aircraft frame")
    p.add_argument("--segmenter", help="part segmenter .pt (default: the shipped one)")
    p.add_argument("--board", type=parse_board, help="chessboard inner corners, e.g. 9x6, to calibrate from the bag")
    p.add_argument("--square-mm", type=float, default=22.0)
    p.add_argument("--max-images", type=int, default=500)
    p.add_argument("--dense-views", type=int, default=0, help="views of the dense stage (0: all)")
    p.add_argument("--fig17-views", type=int, default=8, help="views of the unmasked comparison run (0: skip)")
    p.add_argument("--max-keypoints", type=int,
                   help="ALIKED keypoints per image, i.e. --set feature_node.max_keypoints=N (fewer: faster "
                        "LightGlue on CPU, less accurate poses)")
    p.add_argument("--no-refine-keypoints", action="store_true",
                   help="keep the detector's keypoint positions, i.e. --set feature_node.refine_keypoints=false")
    p.add_argument("--no-masks", action="store_true",
                   help="no part segmentation; dense on whole images (scenes that are not aircraft)")
    p.add_argument("--aircraft-id", default="aircraft")
    p.add_argument("--workers", type=int, default=0,
                   help="run features, matches and segmentation on this many Ray workers (a local Ray, no set-up; "
                        "0: in this process)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run that work on a Ray cluster instead ('auto' on a cluster node, or ray://HEAD:10001)")
    params_options(p)
    p.set_defaults(func=_cmd_inspect)
