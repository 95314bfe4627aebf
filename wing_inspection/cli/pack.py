"""``wing-inspect pack``: photos into a flight bag."""

from __future__ import annotations

import argparse
from pathlib import Path

from wing_inspection.cli.common import parse_size, read_camera
from wing_inspection.errors import WingInspectionError


def _cmd_pack(args: argparse.Namespace) -> int:
    import cv2

    from wing_inspection.io.pack import IMAGE_SUFFIXES, pack_images

    folder = Path(args.folder)
    first = next((p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES), None) \
        if folder.is_dir() else None
    img = cv2.imread(str(first)) if first else None
    if img is None:
        raise WingInspectionError(f"{folder}: no readable image to pack")
    w, h = img.shape[1], img.shape[0]
    if args.camera_size:
        w, h = args.camera_size
    cam = read_camera(args.camera, w, h)
    n = pack_images(folder, args.out, cam, drone=args.drone, fps=args.fps, long_edge=args.long_edge)
    print(f"packed {n} images of {folder} into {args.out} (/{args.drone}/camera/image_raw + camera_info)")
    return 0


def add_parsers(sub) -> None:
    """The ``pack`` subcommand."""
    p = sub.add_parser("pack", help="a folder of photos into a flight bag (image_raw + camera_info)",
                       description="Packs the photos of FOLDER (file-name order) into BAG as one drone's camera, "
                                   "so stills from any camera run through `inspect`, `graph` and `run`.")
    p.add_argument("folder")
    p.add_argument("--camera", required=True, help="camera_info YAML or a 3x3 K matrix file (openMVG K.txt)")
    p.add_argument("--out", required=True, help="bag to write (.mcap)")
    p.add_argument("--drone", default="drone1")
    p.add_argument("--camera-size", type=parse_size, help="WxH the bare K matrix was calibrated at (default: the "
                   "photos' size); the intrinsics are scaled to the photos")
    p.add_argument("--fps", type=float, default=1.0, help="frame rate of the stamps")
    p.add_argument("--long-edge", type=int, default=0, help="shrink to this long edge (px; 0: as they are)")
    p.set_defaults(func=_cmd_pack)
