"""``wing-inspect``: the command line of wing_inspection.

Each subcommand is one stage of the pipeline (or a tool around it); ``wing-inspect SUBCOMMAND --help``
tells more. ROS is imported only by the subcommands that start nodes.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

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


def _cmd_info(args: argparse.Namespace) -> int:
    from wing_inspection.io.bag import BagReader
    from wing_inspection.io.info import bag_summary, format_summary

    with BagReader(args.bag) as reader:
        summary = bag_summary(reader)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _cmd_play(args: argparse.Namespace) -> int:
    from wing_inspection.nodes import bag_player

    ros_args = ["--ros-args", "-p", f"bag:={args.bag}", "-p", f"rate:={float(args.rate)}",
                "-p", f"wait_for_subscribers:={args.wait_for_subscribers}",
                "-p", f"reliable:={'false' if args.best_effort else 'true'}"]
    if args.namespace:
        ros_args += ["-p", f"namespace:={args.namespace}"]
    return bag_player.main(["bag_player", *ros_args])


def _cmd_simulate(args: argparse.Namespace) -> int:
    from wing_inspection.sim.flight import SimConfig, simulate_to_folder

    config = SimConfig.from_preset(args.preset, seed=args.seed, drones=args.drones, images_per_drone=args.images,
                                   bag_format=args.format, calib_views=args.calib_views,
                                   seg_images=args.seg_images)
    result = simulate_to_folder(config, Path(args.out), progress=not args.quiet)
    print(f"bag:   {result['bag']}")
    print(f"truth: {result['truth']}")
    print(f"sheet: {result['contact_sheet']}")
    return 0


def _pair(text: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None
    return a, b


def _parse_size(text: str) -> tuple[int, int]:
    return _pair(text, "expected WxH, e.g. 2832x2128")


def _parse_board(text: str) -> tuple[int, int]:
    return _pair(text, "board must look like 9x6 (inner corners)")


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from wing_inspection.config import load_config
    from wing_inspection.core.calibration import (
        CalibrationConfig, CalibrationError, CalibrationQualityError, calibrate_from_chessboard, check_quality,
        select_views)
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


def _print_calibration(result) -> None:
    cam = result.camera
    std = result.std
    print(f"camera {cam.name}: {cam.width}x{cam.height}, {cam.distortion_model}, "
          f"{len(result.used_views)}/{len(result.views)} views, RMS {result.rms_px:.3f} px")
    for key, val in [("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)]:
        print(f"  {key} = {val:10.3f} +- {std.get(key, float('nan')):.3f} px")
    names = ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"] if cam.distortion_model != "equidistant" else ["k1", "k2", "k3", "k4"]
    for key, val in zip(names, cam.dist):
        print(f"  {key} = {val:+.6f} +- {std.get(key, float('nan')):.6f}")
    for v in result.views:
        status = f"{v.rms_px:.3f} px" if v.rms_px is not None else "-"
        print(f"  {'used    ' if v.used else 'REJECTED'} {v.name:<28} {status:>10}  {v.reason}")
    cov = result.coverage
    print(f"  coverage {100 * cov.fraction:.0f} % of the image"
          + (f"; few corners in: {', '.join(cov.missing_regions)}" if cov.missing_regions else ""))


def _load_images(source: str, topic: str | None, limit: int) -> list:
    """RGB images of a folder (sorted by name) or of an image topic of a bag (time order)."""
    import cv2

    from wing_inspection.errors import WingInspectionError

    src = Path(source)
    if src.is_dir() and not (src / "metadata.yaml").exists() and not list(src.glob("*.mcap")) and not list(src.glob("*.db3")):
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:limit]
        if not files:
            raise WingInspectionError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {src}")
        out = []
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise WingInspectionError(f"{f} is not a readable image")
            out.append((f.name, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
        return out
    from wing_inspection.io.bag import BagReader

    with BagReader(src) as reader:
        name = topic or next((t for t in reader.image_topics() if "calibration" not in t), None)
        if name is None:
            raise WingInspectionError(f"{src} has no image topic")
        out = []
        for stamp, rgb in reader.images(name):
            out.append((f"{name}@{stamp}", rgb))
            if len(out) >= limit:
                break
        return out


def _cmd_study_features(args: argparse.Namespace) -> int:
    from wing_inspection.core.feature_study import study_features, write_study
    from wing_inspection.core.features import FeatureConfig

    cfg = FeatureConfig(extractor=args.extractor, matcher="mutual_nn", superpoint_weights=args.superpoint_weights or "",
                        resize_long_edge=args.resize)
    images = _load_images(args.source, args.topic, args.max_images)
    print(f"studying {len(images)} images with {cfg.extractor}")
    study = study_features(images, cfg)
    paths = write_study(study, images, Path(args.out))
    print(paths["table"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _read_camera(path: str, width: int, height: int):
    """A camera_info YAML, or a bare 3x3 K matrix (openMVG's K.txt: no distortion, refine it)."""
    import numpy as np

    from wing_inspection.core.calibration import read_camera_info_yaml
    from wing_inspection.core.camera import CameraModel

    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):
        return read_camera_info_yaml(p)
    K = np.loadtxt(p)
    if K.shape != (3, 3):
        raise WingInspectionError(f"{p}: expected a camera_info YAML or a 3x3 matrix, got shape {K.shape}")
    return CameraModel(width, height, K, np.zeros(5))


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
        loaded = _load_images(args.images, None, args.max_images)
        if not args.camera_info:
            raise WingInspectionError("missing camera_info: --images needs --camera-info YAML (wing-inspect calibrate) "
                                      "or a 3x3 K matrix file")
        h, w = loaded[0][1].shape[:2]
        cam = _read_camera(args.camera_info, w, h)
        for name, img in loaded:
            images[name], cameras[name] = img, cam
            sequences.setdefault("camera", []).append(name)
    else:
        from wing_inspection.io.bag import BagReader
        from wing_inspection.io.info import camera_info_topic_for

        with BagReader(args.bag) as reader:
            topics = [t for t in reader.image_topics() if "calibration" not in t]
            have = {t.name for t in reader.topics()}
            for topic in topics:
                drone = topic.strip("/").split("/")[0]
                if args.camera_info:
                    cam = None
                elif camera_info_topic_for(topic) in have:
                    first = next(reader.messages([camera_info_topic_for(topic)]))
                    cam = camera_info_to_model(first.msg, drone)
                else:
                    raise WingInspectionError(f"missing camera_info for {topic} in {args.bag}: pass --camera-info")
                for k, (stamp, rgb) in enumerate(reader.images(topic)):
                    if k >= args.max_images:
                        break
                    name = f"{drone}/{k:06d}"
                    images[name] = rgb
                    cameras[name] = cam or _read_camera(args.camera_info, rgb.shape[1], rgb.shape[0])
                    sequences.setdefault(drone, []).append(name)
    print(f"{len(images)} images from {len(sequences)} camera(s)")
    unknown = [n for n in (known or ())[:2] if n not in images]
    if unknown:
        raise WingInspectionError(f"--known-length names image(s) not in the input: {', '.join(unknown)} (e.g. "
                                  f"{next(iter(images), '-')})")
    model = run_sparse(images, cameras, sequences, Path(args.out),
                       FeatureConfig(resize_long_edge=args.resize, max_keypoints=args.max_keypoints,
                                     refine_keypoints=not args.no_refine_keypoints),
                       PoseConfig(refine_intrinsics=args.refine_intrinsics),
                       PairConfig(mode=args.pairs, window=args.window, retrieval_k=args.retrieval_k),
                       pose_priors=priors, known_length=known)
    frame = ("model up to scale (no pose priors or known length)" if model.scale is None else
             f"metric: {model.scale.source}, scale +- {100 * model.scale.std / model.scale.metres_per_unit:.2f} %")
    print(f"registered {len(model.registered)}/{len(images)} images, {len(model.points)} points, mean reprojection "
          f"error {model.mean_reproj_error_px:.3f} px; {frame}")
    print(f"wrote {Path(args.out) / 'sparse'} (COLMAP), poses.json, sparse_points.ply, poses.png, sparse_stats.json")
    return 0 if len(model.registered) == len(images) else 3


def _cmd_train_segmenter(args: argparse.Namespace) -> int:
    from wing_inspection.config import from_mapping
    from wing_inspection.core.segmentation_train import TrainConfig, train_segmenter

    values = {k: getattr(args, k) for k in ("arch", "epochs", "runs", "batch_size", "lr", "min_size", "max_size",
                                            "max_steps", "seed", "threads", "device", "pretrained", "eval_every")
              if getattr(args, k) is not None}
    if args.no_mirror:
        values["mirror"] = False
    cfg = from_mapping(TrainConfig, values, "train-segmenter")
    result = train_segmenter(args.coco_json, args.images, Path(args.out), cfg, resume=args.resume,
                             progress=not args.quiet)
    best = result["best"]
    print("validation: mean IoU {:.3f}; ".format(best["mean_iou"]) +
          ", ".join(f"{k} {v:.3f}" for k, v in best["iou"].items()) +
          f"; mask AP50 {best['ap50']:.3f}, AP {best['ap']:.3f}")
    print(f"wrote {result['model']}, metrics.json, loss_curves.png in {args.out}")
    return 0


def _cmd_segment(args: argparse.Namespace) -> int:
    import cv2

    from wing_inspection.core.segmentation import PartSegmenter, SegmentationConfig, overlay

    cfg = SegmentationConfig(model_path=args.model or "", score_threshold=args.score_threshold,
                             resize_long_edge=args.resize, device=args.device)
    segmenter = PartSegmenter(cfg)
    images = _load_images(args.images, None, args.max_images)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for name, rgb in images:
        seg = segmenter.segment(rgb)
        stem = Path(name).stem
        cv2.imwrite(str(out / f"{stem}.png"), seg.label)
        if args.overlays:
            cv2.imwrite(str(out / f"{stem}_overlay.jpg"), cv2.cvtColor(overlay(rgb, seg.label), cv2.COLOR_RGB2BGR))
        summary[stem] = [i.to_dict() for i in seg.instances]
        print(f"{stem}: " + (", ".join(f"{i.part.label} {i.score:.2f}" for i in seg.instances) or "no aircraft"))
    (out / "instances.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {len(images)} label masks (0 background, 1 left wing, 2 right wing, 3 fuselage, 4 tail) to {out}")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from wing_inspection.pipeline import PipelineConfig, run_pipeline

    cfg = PipelineConfig(reference_path=args.reference or "", segmenter_path=args.segmenter or "",
                         max_images=args.max_images, dense_views=args.dense_views, fig17_views=args.fig17_views,
                         aircraft_id=args.aircraft_id, use_masks=not args.no_masks, max_keypoints=args.max_keypoints,
                         refine_keypoints=not args.no_refine_keypoints)
    board = (args.board[0], args.board[1], args.square_mm / 1000.0) if args.board else None
    res = run_pipeline(args.bag, Path(args.out), cfg, board=board)
    for i, f in enumerate(res["inspection"]["findings"]):
        print(f"  finding {i + 1}: {f['kind']} on the {f['part'].replace('_', ' ')}, depth {f['depth_mm']:+.1f} mm, "
              f"area {f['area_mm2']:.0f} mm2 at {f['center_m']}")
    return 0 if not res["report"].errors else 4


def _cmd_graph(args: argparse.Namespace, in_process: bool = False) -> int:
    from wing_inspection.graph import GraphConfig, GraphError, run_graph

    cfg = GraphConfig(drones=args.drones, reference_path=args.reference or "", rate=args.rate,
                      settle_s=args.settle, timeout_s=args.timeout, calibrate=not args.no_calibrate,
                      board=tuple(args.board) if args.board else (9, 6), square_m=args.square_mm / 1000.0,
                      record=not args.no_record, aircraft_id=args.aircraft_id, overrides=tuple(args.set or ()),
                      overwrite=args.overwrite)
    try:
        res = run_graph(args.bag, Path(args.out), cfg, in_process=in_process)
    except GraphError as err:
        print(f"wing-inspect {'run' if in_process else 'graph'}: {err}", file=sys.stderr)
        return err.code
    print(f"report: {res['report']}; outputs recorded in {Path(args.out) / 'outputs.mcap'}")
    for err in res.get("report_errors", []):
        print(f"  report error ({err.get('stage')}): {err.get('message')}", file=sys.stderr)
    return 4 if res.get("report_errors") else 0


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
    cam = _read_camera(args.camera, w, h)
    n = pack_images(folder, args.out, cam, drone=args.drone, fps=args.fps, long_edge=args.long_edge)
    print(f"packed {n} images of {folder} into {args.out} (/{args.drone}/camera/image_raw + camera_info)")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    return _cmd_graph(args, in_process=True)


def _cmd_demo(args: argparse.Namespace) -> int:
    from wing_inspection.demo import run_demo

    return run_demo(Path(args.out), graph=args.graph)


def _graph_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``graph`` and ``run``."""
    p.add_argument("--drones", type=int, default=0, help="drones to run (0: all in the bag)")
    p.add_argument("--reference", help="reference mesh for the deviation")
    p.add_argument("--board", type=_parse_board, help="chessboard inner corners (default 9x6)")
    p.add_argument("--square-mm", type=float, default=22.0)
    p.add_argument("--no-calibrate", action="store_true", help="use the bag's camera_info instead of the chessboard")
    p.add_argument("--rate", type=float, default=1.0, help="bag playback rate (1: as recorded; 0: as fast as DDS takes it)")
    p.add_argument("--settle", type=float, default=20.0, help="quiet seconds after the bag that end the run")
    p.add_argument("--timeout", type=float, default=1800.0)
    p.add_argument("--no-record", action="store_true", help="do not record outputs.mcap")
    p.add_argument("--aircraft-id", default="aircraft")
    p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE", help="override a node parameter")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what an earlier run left in --out (else such a folder is refused, exit 2)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wing-inspect", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"wing_inspection {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")

    p = sub.add_parser("info", help="list a bag's topics, types, counts, rates, image sizes, camera_info",
                       description="Print what a bag holds: every topic with its type, message count and rate; "
                                   "image sizes and encodings; whether each camera has camera_info beside it. "
                                   "Reads ROS 1 .bag, ROS 2 bag folders, .mcap and .db3 files.")
    p.add_argument("bag", help="bag file or ROS 2 bag folder")
    p.add_argument("--json", action="store_true", help="print one JSON object (with a 'topics' list)")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("play", help="publish a bag's images and camera_info over ROS 2 (bag_player node)",
                       description="Start the bag_player node on BAG. Topics keep their names unless "
                                   "--namespace is given.")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="1 recorded rate (default), 0 as fast as subscribers keep up")
    p.add_argument("--namespace", default="", help="publish under this namespace, e.g. /drone2")
    p.add_argument("--best-effort", action="store_true", help="BEST_EFFORT instead of RELIABLE QoS")
    p.add_argument("--wait-for-subscribers", type=int, default=1, help="subscribers per topic to wait for (0: none)")
    p.set_defaults(func=_cmd_play)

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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_simulate)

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
    p.add_argument("--board", type=_parse_board, default=(9, 6), help="inner corners COLSxROWS (default 9x6)")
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

    p = sub.add_parser("study-features", help="the paper's feature study: Table 1, Fig. 13, Fig. 11c",
                       description="Keypoint count for confidence thresholds v1 in {0.01..0.04}, the cumulative "
                                   "share of mutual nearest-neighbour matches under distance v2 in 0.1..1.0 "
                                   "(adjacent images), and the trace figure of one pair.")
    p.add_argument("source", help="bag (first non-calibration image topic, or --topic) or folder of images")
    p.add_argument("--topic", help="image topic of the bag")
    p.add_argument("--extractor", default="aliked", choices=["aliked", "superpoint", "sift"])
    p.add_argument("--superpoint-weights", help="official SuperPoint weights (for --extractor superpoint)")
    p.add_argument("--resize", type=int, default=1024, help="long edge the network sees (0: full size)")
    p.add_argument("--max-images", type=int, default=12)
    p.add_argument("--out", default="feature_study", help="output folder")
    p.set_defaults(func=_cmd_study_features)

    p = sub.add_parser("sparse", help="modules 2+3: features, matches, camera poses and sparse cloud (COLMAP)",
                       description="ALIKED + LightGlue features and matches, two-view RANSAC and COLMAP's incremental "
                                   "mapper with the calibrated intrinsics; writes OUT/sparse/ (readable by "
                                   "pycolmap.Reconstruction), poses.json, sparse_points.ply, poses.png (Fig. 14). "
                                   "Exit 3 when some images did not register.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of images of one camera")
    src.add_argument("--bag", help="bag: every non-calibration image topic, camera_info beside each")
    p.add_argument("--camera-info", help="camera_info YAML (or a 3x3 K matrix file) for all images")
    p.add_argument("--refine-intrinsics", action="store_true", help="refine focal, principal point, distortion")
    p.add_argument("--pairs", default="auto", choices=["auto", "exhaustive", "sequential"],
                   help="auto: exhaustive up to 30 images, else sequential")
    p.add_argument("--window", type=int, default=4, help="sequential: next images of the same camera matched")
    p.add_argument("--retrieval-k", type=int, default=4,
                   help="sequential: plus the k most similar images (loops, other drones)")
    p.add_argument("--max-keypoints", type=int, default=2048,
                   help="keypoints per image; 1024 with --pairs sequential --window 2 --retrieval-k 2 is the fast "
                        "setting (bench/bench_poses.py)")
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

    p = sub.add_parser("train-segmenter", help="module 4: train the Mask R-CNN part segmenter on a COCO set",
                       description="Mask R-CNN for left wing, right wing, fuselage, tail. The paper's augmentation "
                                   "(zoom, translation, mirror with left/right wing swapped) plus photometric "
                                   "jitter; shuffled 70/30 split; --runs independent runs, the best by validation "
                                   "IoU kept. Writes OUT/segmenter.pt, metrics.json (per-part IoU, mask AP), "
                                   "loss_curves.png (Fig. 16), checkpoint.pt (--resume).")
    p.add_argument("coco_json", help="COCO instance segmentation file (polygons; categories named by part)")
    p.add_argument("images", nargs="?", default=None, help="folder the file_name entries are relative to "
                   "(default: the JSON's folder)")
    p.add_argument("--out", required=True)
    p.add_argument("--arch", choices=["mobilenet_v3_small", "resnet50"], default=None,
                   help="mobilenet_v3_small (default, CPU) or resnet50 (the paper's ResNet-50-FPN)")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--runs", type=int, default=None, help="independent runs, best kept (paper: 12)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--min-size", type=int, default=None, help="network input short edge")
    p.add_argument("--max-size", type=int, default=None, help="network input long edge")
    p.add_argument("--max-steps", type=int, default=None, help="cap on steps per run")
    p.add_argument("--eval-every", type=int, default=None, help="validate every N epochs")
    p.add_argument("--pretrained", default=None, help="auto (torch hub cache, no download), none, or a weights file")
    p.add_argument("--no-mirror", action="store_true", help="no mirror augmentation")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_train_segmenter)

    p = sub.add_parser("segment", help="module 4: one PNG part label mask per image",
                       description="Run the part segmenter on every image of a folder (or the first image topic of "
                                   "a bag); writes OUT/<stem>.png (0 background, 1 left wing, 2 right wing, "
                                   "3 fuselage, 4 tail) and instances.json.")
    p.add_argument("--model", default=None, help="segmenter .pt (default: the model shipped for the simulator)")
    p.add_argument("--images", required=True, help="folder of images or a bag")
    p.add_argument("--out", required=True)
    p.add_argument("--score-threshold", type=float, default=0.5)
    p.add_argument("--resize", type=int, default=0, help="network input long edge (0: as trained)")
    p.add_argument("--device", default="auto")
    p.add_argument("--overlays", action="store_true", help="also write <stem>_overlay.jpg (Fig. 15)")
    p.add_argument("--max-images", type=int, default=100000)
    p.set_defaults(func=_cmd_segment)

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
    p.add_argument("--board", type=_parse_board, help="chessboard inner corners, e.g. 9x6, to calibrate from the bag")
    p.add_argument("--square-mm", type=float, default=22.0)
    p.add_argument("--max-images", type=int, default=500)
    p.add_argument("--dense-views", type=int, default=0, help="views of the dense stage (0: all)")
    p.add_argument("--fig17-views", type=int, default=8, help="views of the unmasked comparison run (0: skip)")
    p.add_argument("--max-keypoints", type=int, default=2048,
                   help="ALIKED keypoints per image (fewer: faster LightGlue on CPU, less accurate poses)")
    p.add_argument("--no-refine-keypoints", action="store_true",
                   help="keep the detector's keypoint positions (no local-affine refinement against earlier views)")
    p.add_argument("--no-masks", action="store_true",
                   help="no part segmentation; dense on whole images (scenes that are not aircraft)")
    p.add_argument("--aircraft-id", default="aircraft")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("graph", help="every module as its own ROS 2 process, fed by the bag player",
                       description="Starts calibration, segmentation and feature nodes per drone, then the pose, "
                                   "dense and inspection nodes, each its own process with parameters from "
                                   "config/*.yaml (written per run to OUT/params/), plays the bag, records every "
                                   "output topic into OUT/outputs.mcap, waits for the report and stops the nodes. "
                                   "A node that fails is named with its exit code (exit 3).")
    p.add_argument("--bag", required=True)
    p.add_argument("--out", required=True)
    _graph_options(p)
    p.set_defaults(func=_cmd_graph)

    p = sub.add_parser("pack", help="a folder of photos into a flight bag (image_raw + camera_info)",
                       description="Packs the photos of FOLDER (file-name order) into BAG as one drone's camera, "
                                   "so stills from any camera run through `inspect`, `graph` and `run`.")
    p.add_argument("folder")
    p.add_argument("--camera", required=True, help="camera_info YAML or a 3x3 K matrix file (openMVG K.txt)")
    p.add_argument("--out", required=True, help="bag to write (.mcap)")
    p.add_argument("--drone", default="drone1")
    p.add_argument("--camera-size", type=_parse_size, help="WxH the bare K matrix was calibrated at (default: the "
                   "photos' size); the intrinsics are scaled to the photos")
    p.add_argument("--fps", type=float, default=1.0, help="frame rate of the stamps")
    p.add_argument("--long-edge", type=int, default=0, help="shrink to this long edge (px; 0: as they are)")
    p.set_defaults(func=_cmd_pack)

    p = sub.add_parser("run", help="the same nodes as `graph`, all in this process on one executor",
                       description="The graph's nodes, parameters and completion rule, but every node in this one "
                                   "process spun by one executor (no child processes): for embedding, debugging "
                                   "and machines where many processes are unwelcome. Same outputs as `graph`.")
    p.add_argument("bag")
    p.add_argument("--out", required=True)
    _graph_options(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("demo", help="simulate a 2-drone flight with dents and run the pipeline on it",
                       description="The main job with no arguments: simulate, then run every stage that is "
                                   "available, writing everything under --out.")
    p.add_argument("--out", default="demo_run", help="run folder (default ./demo_run)")
    p.add_argument("--graph", action="store_true", help="run the ROS 2 node graph instead of the offline path")
    p.set_defaults(func=_cmd_demo)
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


if __name__ == "__main__":
    raise SystemExit(main())
