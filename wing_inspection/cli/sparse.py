"""``wing-inspect sparse``: modules 2 + 3 on photos or a bag."""

from __future__ import annotations

import argparse
from pathlib import Path

from wing_inspection.cli.common import load_images, read_camera
from wing_inspection.errors import WingInspectionError


def _cmd_sparse(args: argparse.Namespace) -> int:
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.poses import PoseConfig, read_pose_priors
    from wing_inspection.core.sparse_pipeline import PairConfig, run_sparse
    from wing_inspection.io.convert import camera_info_to_model

    priors = read_pose_priors(args.pose_priors) if args.pose_priors else None
    known = None
    if args.known_length:
        a, b, metres = args.known_length
        try:
            known = (a, b, float(metres), args.known_length_std)
        except ValueError:
            raise WingInspectionError(f"--known-length IMAGE_A IMAGE_B METRES: {metres!r} is not a number") from None

    images, cameras, sequences = {}, {}, {}
    if args.images:
        loaded = load_images(args.images, None, args.max_images)
        if not args.camera_info:
            raise WingInspectionError("missing camera_info: --images needs --camera-info YAML (wing-inspect calibrate) "
                                      "or a 3x3 K matrix file")
        h, w = loaded[0][1].shape[:2]
        cam = read_camera(args.camera_info, w, h)
        for name, img in loaded:
            images[name], cameras[name] = img, cam
            sequences.setdefault("camera", []).append(name)
    else:
        from wing_inspection.io.bag import BagReader
        from wing_inspection.io.info import camera_info_topic_for, drone_of

        with BagReader(args.bag) as reader:
            topics = [t for t in reader.image_topics() if "calibration" not in t]
            have = {t.name for t in reader.topics()}
            for topic in topics:
                drone = drone_of(topic)
                if args.camera_info:
                    cam = None
                elif camera_info_topic_for(topic) in have:
                    first = next(reader.messages([camera_info_topic_for(topic)]))
                    cam = camera_info_to_model(first.msg, drone)
                else:
                    raise WingInspectionError(f"missing camera_info for {topic} in {args.bag}: pass --camera-info")
                for k, (_stamp, rgb) in enumerate(reader.images(topic)):
                    if k >= args.max_images:
                        break
                    name = f"{drone}/{k:06d}"
                    images[name] = rgb
                    cameras[name] = cam or read_camera(args.camera_info, rgb.shape[1], rgb.shape[0])
                    sequences.setdefault(drone, []).append(name)
    print(f"{len(images)} images from {len(sequences)} camera(s)")
    unknown = [n for n in (known or ())[:2] if n not in images]
    if unknown:
        raise WingInspectionError(f"--known-length names image(s) not in the input: {', '.join(unknown)} (e.g. "
                                  f"{next(iter(images), '-')})")
    model = run_sparse(images, cameras, sequences, Path(args.out),
                       FeatureConfig(resize_long_edge=args.resize, max_keypoints=args.max_keypoints,
                                     refine_keypoints=not args.no_refine_keypoints),
                       PoseConfig(refine_intrinsics=args.refine_intrinsics, mapper=args.mapper),
                       PairConfig(mode=args.pairs, window=args.window, retrieval_k=args.retrieval_k),
                       pose_priors=priors, known_length=known)
    frame = ("model up to scale (no pose priors or known length)" if model.scale is None else
             f"metric: {model.scale.source}, scale +- {100 * model.scale.std / model.scale.metres_per_unit:.2f} %")
    print(f"registered {len(model.registered)}/{len(images)} images, {len(model.points)} points, mean reprojection "
          f"error {model.mean_reproj_error_px:.3f} px; {frame}")
    print(f"wrote {Path(args.out) / 'sparse'} (COLMAP), poses.json, sparse_points.ply, poses.png, sparse_stats.json")
    return 0 if len(model.registered) == len(images) else 3


def add_parsers(sub) -> None:
    """The ``sparse`` subcommand."""
    p = sub.add_parser("sparse", help="modules 2+3: features, matches, camera poses and sparse cloud (COLMAP)",
                       description="ALIKED + LightGlue features and matches, two-view RANSAC and COLMAP's mapper "
                                   "(incremental, or GLOMAP's global one for large sets) with the calibrated "
                                   "intrinsics; writes OUT/sparse/ (readable by "
                                   "pycolmap.Reconstruction), poses.json, sparse_points.ply, poses.png (Fig. 14). "
                                   "Exit 3 when some images did not register.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of images of one camera")
    src.add_argument("--bag", help="bag: every non-calibration image topic, camera_info beside each")
    p.add_argument("--camera-info", help="camera_info YAML (or a 3x3 K matrix file) for all images")
    p.add_argument("--refine-intrinsics", action="store_true", help="refine focal, principal point, distortion")
    p.add_argument("--mapper", default="auto", choices=["auto", "incremental", "global"],
                   help="incremental (COLMAP), global (GLOMAP: rotation averaging + global positioning) or auto "
                        "(global from 400 images on)")
    p.add_argument("--pairs", default="auto", choices=["auto", "exhaustive", "sequential", "stream"],
                   help="auto: exhaustive up to 8 images, else sequential with half of --max-keypoints, then the "
                        "next similar images and all the keypoints for the images held by fewer than 2 pairs of "
                        "100 matches; sequential: "
                        "each camera's next images plus a retrieval over the whole set; stream: the feature "
                        "node's rule over the images in order")
    p.add_argument("--window", type=int, default=2, help="sequential, auto: next images of the same camera matched")
    p.add_argument("--retrieval-k", type=int, default=2,
                   help="sequential, auto: plus the k most similar images (loops, other drones)")
    p.add_argument("--max-keypoints", type=int, default=2048,
                   help="keypoints per image at most (auto pairs start with half of them)")
    p.add_argument("--resize", type=int, default=1024, help="long edge the feature network sees")
    p.add_argument("--pose-priors", help="camera centres in metres (RTK-GNSS): JSON {image: [x, y, z]} or CSV "
                                         "image,x,y,z; the model is written in their frame")
    p.add_argument("--known-length", nargs=3, metavar=("IMAGE_A", "IMAGE_B", "METRES"),
                   help="measured distance between two images' camera positions: the model is written in metres")
    p.add_argument("--known-length-std", type=float, default=0.0, help="standard deviation of --known-length (m)")
    p.add_argument("--no-refine-keypoints", action="store_true",
                   help="keep the detector's keypoint positions (no local-affine refinement against earlier views)")
    p.add_argument("--max-images", type=int, default=500)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_sparse)
