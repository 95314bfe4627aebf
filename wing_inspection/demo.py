"""``wing-inspect demo``: the main job with no arguments.

Simulates the demo flight (2 drones, dents on the right wing and fuselage, paint damage on the left
wing) and runs every stage that exists on it, writing everything under the run folder. Stages are
skipped when their outputs are already there, so a second run resumes.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from wing_inspection.io.bag import BagReader
from wing_inspection.io.info import bag_summary, format_summary
from wing_inspection.sim.flight import SimConfig, bag_path_for, simulate_to_folder

log = logging.getLogger(__name__)


def _calibrate_drones(bag: Path, sim_dir: Path, out: Path, drones: int) -> None:
    from wing_inspection.core.calibration import (
        CalibrationConfig, calibrate_from_chessboard, check_quality, max_distortion_difference_px, select_views)
    from wing_inspection.core.calibration_output import write_calibration
    from wing_inspection.sim.flight import camera_from_json, drone_name, load_truth

    truth = load_truth(sim_dir)
    board = truth["calibration"]["board"]
    for k in range(drones):
        name = drone_name(k)
        cfg = CalibrationConfig(board_cols=board["cols"], board_rows=board["rows"], square_size_m=board["square_m"],
                                camera_name=name)
        with BagReader(bag) as reader:
            frames = ((f"{name}@{stamp}", rgb) for stamp, rgb in reader.images(f"/{name}/calibration/image_raw"))
            views = select_views(frames, cfg, min_distance=0.0)
        result = calibrate_from_chessboard(views, cfg)
        check_quality(result)
        write_calibration(result, out / name)
        true_cam = camera_from_json(truth["poses"]["cameras"][name])
        est = result.camera
        print(f"  {name}: {len(result.used_views)} views, RMS {result.rms_px:.3f} px; vs truth: fx "
              f"{100 * (est.fx / true_cam.fx - 1):+.3f} %, cx {est.cx - true_cam.cx:+.2f} px, cy "
              f"{est.cy - true_cam.cy:+.2f} px, distortion field {max_distortion_difference_px(est, true_cam):.2f} px "
              f"-> {out / name / 'camera_info.yaml'}")


def _sparse(bag: Path, sim_dir: Path, out: Path, cfg) -> None:
    import numpy as np

    from wing_inspection.core.calibration import read_camera_info_yaml
    from wing_inspection.core.evaluation import evaluate_poses
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.sparse_pipeline import PairConfig, run_sparse
    from wing_inspection.sim.flight import load_truth

    truth = load_truth(sim_dir)
    images, cams, seqs = {}, {}, {}
    with BagReader(bag) as reader:
        for k in range(cfg.drones):
            name = f"drone{k + 1}"
            cam = read_camera_info_yaml(out / "calibration" / name / "camera_info.yaml")
            for i, (_, rgb) in enumerate(reader.images(f"/{name}/camera/image_raw")):
                image_id = f"{name}/{i:06d}"
                images[image_id], cams[image_id] = rgb, cam
                seqs.setdefault(name, []).append(image_id)
    # the network sees the images at their own size (960 px): no up- or down-sampling
    model = run_sparse(images, cams, seqs, out / "sparse", FeatureConfig(resize_long_edge=0),
                       pair_cfg=PairConfig(mode="sequential", window=4, retrieval_k=2))
    true_poses = {t["image_id"]: np.array(t["cam_from_world"]) for t in truth["poses"]["images"]}
    err = evaluate_poses(model.cam_from_world, true_poses, span_m=cfg.aircraft.span_m)
    print(f"  {err.registered}/{err.total} images registered, {len(model.points)} points, reprojection "
          f"{model.mean_reproj_error_px:.2f} px; vs truth: centre error median {100 * err.center_median_frac:.2f} % of "
          f"the span, rotation {err.rotation_median_deg:.2f} deg -> {out / 'sparse' / 'poses.png'}")


def run_demo(out: Path, seed: int = 0) -> int:
    """Run the demo into ``out``; returns an exit code."""
    out = Path(out)
    sim_dir = out / "sim"
    cfg = SimConfig.from_preset("demo", seed=seed)
    bag = bag_path_for(sim_dir, cfg.bag_format)
    if not bag.exists():
        print(f"[1/3] simulating a {cfg.drones}-drone flight ({cfg.drones * cfg.images_per_drone} images) -> {sim_dir}")
        simulate_to_folder(cfg, sim_dir, progress=True)
    else:
        print(f"[1/3] simulation found in {sim_dir} (delete it to simulate again)")
    print(f"[2/4] bag summary of {bag}")
    with BagReader(bag) as reader:
        summary = bag_summary(reader)
    print(format_summary(summary))
    (out / "bag_info.json").write_text(json.dumps(summary, indent=2))
    print("[3/5] module 1: calibrating each drone's camera from its chessboard views")
    _calibrate_drones(bag, sim_dir, out / "calibration", cfg.drones)
    print("[4/5] modules 2+3: ALIKED + LightGlue features and matches, COLMAP poses with the calibrated cameras")
    _sparse(bag, sim_dir, out, cfg)
    print(f"[5/5] contact sheet: {sim_dir / 'contact_sheet.png'}; ground truth: {sim_dir / 'truth'}")
    print("later stages (segmentation, dense, mesh, report) join the demo as they land")
    return 0
