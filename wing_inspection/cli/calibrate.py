"""``wing-inspect calibrate``: module 1, chessboard calibration."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wing_inspection.cli.common import parse_board
from wing_inspection.io.pack import IMAGE_SUFFIXES


def _print_calibration(result) -> None:
    cam = result.camera
    std = result.std
    print(f"camera {cam.name}: {cam.width}x{cam.height}, {cam.distortion_model}, "
          f"{len(result.used_views)}/{len(result.views)} views, RMS {result.rms_px:.3f} px")
    for key, val in [("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)]:
        print(f"  {key} = {val:10.3f} +- {std.get(key, float('nan')):.3f} px")
    names = (["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"] if cam.distortion_model != "equidistant"
             else ["k1", "k2", "k3", "k4"])
    for key, val in zip(names, cam.dist):
        print(f"  {key} = {val:+.6f} +- {std.get(key, float('nan')):.6f}")
    for v in result.views:
        status = f"{v.rms_px:.3f} px" if v.rms_px is not None else "-"
        print(f"  {'used    ' if v.used else 'REJECTED'} {v.name:<28} {status:>10}  {v.reason}")
    cov = result.coverage
    print(f"  coverage {100 * cov.fraction:.0f} % of the image"
          + (f"; few corners in: {', '.join(cov.missing_regions)}" if cov.missing_regions else ""))


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from wing_inspection.config import load_config
    from wing_inspection.core.calibration import (
        CalibrationConfig,
        CalibrationError,
        CalibrationQualityError,
        calibrate_from_chessboard,
        check_quality,
        select_views,
    )
    from wing_inspection.core.calibration_output import write_calibration

    cols, rows = args.board
    cfg = load_config(CalibrationConfig, args.params, "calibration_node", board_cols=cols, board_rows=rows,
                      square_size_m=args.square_mm / 1000.0, model=args.model, max_rms_px=args.max_rms,
                      min_coverage=args.min_coverage, camera_name=args.camera_name)
    if args.images:
        folder = Path(args.images)
        if not folder.is_dir():
            raise CalibrationError(f"--images {folder} is not a folder")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise CalibrationError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        images = [(p.name, p) for p in files]
    else:
        from wing_inspection.io.bag import BagReader

        if not args.topic:
            raise CalibrationError("--bag needs --topic (the chessboard image topic)")
        with BagReader(args.bag) as reader:
            frames = ((f"{args.topic}@{stamp}", rgb) for stamp, rgb in reader.images(args.topic))
            images = select_views(frames, cfg, max_views=args.max_views)
        print(f"selected {len(images)} diverse chessboard views from {args.topic}")
    try:
        result = calibrate_from_chessboard(images, cfg)
        problems = check_quality(result, force=args.force)
    except CalibrationQualityError as err:
        _print_calibration(err.result)
        print(f"wing-inspect calibrate: {err}; nothing written to {args.out}", file=sys.stderr)
        return 2
    _print_calibration(result)
    for p in problems:
        print(f"WARNING (forced): {p}")
    written = write_calibration(result, args.out)
    print("wrote " + ", ".join(str(p) for p in written.values()))
    return 0


def add_parsers(sub) -> None:
    """The ``calibrate`` subcommand."""
    p = sub.add_parser("calibrate", help="calibrate a camera from chessboard images (module 1)",
                       description="Zhang calibration with the plumb_bob model (or rational/fisheye), outlier views "
                                   "rejected with the reason, sigma of every intrinsic, coverage, and a quality "
                                   "gate: refuses (exit 2, nothing written) when RMS > --max-rms or coverage is poor, "
                                   "unless --force. Writes OUT/camera_info.yaml (camera_calibration's format), "
                                   "OUT/calibration.json, OUT/per_view_errors.png, OUT/board_poses.png.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of chessboard images")
    src.add_argument("--bag", help="bag with a chessboard image topic (diverse views are selected)")
    p.add_argument("--topic", help="image topic in --bag, e.g. /drone1/calibration/image_raw")
    p.add_argument("--board", type=parse_board, default=(9, 6), help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square-mm", type=float, default=22.0, help="square size in mm (default 22, the paper's)")
    p.add_argument("--model", default="plumb_bob", choices=["plumb_bob", "rational_polynomial", "equidistant"])
    p.add_argument("--max-rms", type=float, default=0.5, help="quality gate: largest RMS in px (default 0.5)")
    p.add_argument("--min-coverage", type=float, default=0.5, help="quality gate: smallest image coverage (0..1)")
    p.add_argument("--max-views", type=int, default=40, help="--bag: most views to keep")
    p.add_argument("--camera-name", default="camera", help="camera_name in the YAML")
    p.add_argument("--params", help="ros__parameters YAML (calibration_node section) with defaults")
    p.add_argument("--force", action="store_true", help="write even when the quality gate fails")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_calibrate)
