"""``wing-inspect simulate``: a simulated inspection flight with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_simulate(args: argparse.Namespace) -> int:
    from wing_inspection.sim.flight import SimConfig, simulate_to_folder

    config = SimConfig.from_preset(args.preset, seed=args.seed, drones=args.drones, images_per_drone=args.images,
                                   bag_format=args.format, calib_views=args.calib_views,
                                   seg_images=args.seg_images, drone_light=args.drone_light)
    result = simulate_to_folder(config, Path(args.out), progress=not args.quiet)
    print(f"bag:   {result['bag']}")
    print(f"truth: {result['truth']}")
    print(f"sheet: {result['contact_sheet']}")
    return 0


def add_parsers(sub) -> None:
    """The ``simulate`` subcommand."""
    p = sub.add_parser("simulate", help="render a simulated inspection flight into a bag with ground truth",
                       description="Procedural aircraft with dents and paint damage on a cluttered floor under a "
                                   "lamp, orbited by drones at three depression angles. Writes OUT/flight "
                                   "(bag), OUT/truth/ (meshes, damage, poses, calibration, depth, masks), "
                                   "OUT/calibration/ (chessboard images per drone) and OUT/contact_sheet.png.")
    p.add_argument("out", help="output folder (created; must not hold a previous bag)")
    p.add_argument("--preset", default="demo", choices=["demo", "tiny", "paper", "airliner"],
                   help="demo: 2 drones x 36 images; tiny: for tests; paper: 201 images; airliner: 35 m span")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drones", type=int, default=None, help="number of drones (default of the preset)")
    p.add_argument("--images", type=int, default=None, help="images per drone (default of the preset)")
    p.add_argument("--format", default="mcap", choices=["mcap", "db3", "bag"], help="bag format")
    p.add_argument("--calib-views", type=int, default=None, help="chessboard views per drone (default of the preset)")
    p.add_argument("--seg-images", type=int, default=None,
                   help="images of the COCO segmentation set in OUT/segmentation (default of the preset)")
    p.add_argument("--drone-light", action=argparse.BooleanOptionalAction, default=None,
                   help="each drone carries a ring light at its lens and the hangar lamp dims: the shading that "
                        "the dense stage's photometric step measures plain skin from")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_simulate)
