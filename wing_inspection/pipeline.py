"""The offline path through the core functions: a flight bag in, a report folder out.

Stages, each writing under ``out/`` and each a section of the report:

1. calibration: chessboard topics (``/<drone>/calibration/image_raw``) calibrated per drone, else the bag's
   ``camera_info``, else a camera_info YAML given per drone;
2. features + poses (modules 2 + 3): ALIKED + LightGlue, COLMAP incremental mapping, ``sparse/``;
3. segmentation (module 4): the part segmenter on every flight image, overlays (Fig. 15);
4. dense (module 5): masked plane-sweep MVS + fusion, ``dense/dense_points.ply``; an unmasked run on a few
   views for Fig. 17;
5. inspection (module 6): Poisson mesh, alignment to the reference, deviation, findings;
6. ``report.html`` + ``report.json``.

The graph (:mod:`wing_inspection.graph`) runs the same stages as ROS nodes, and both read their stages'
parameters the same way (:class:`wing_inspection.config.StageParams`: ``config/<node>.yaml``, a user's parameter
file, ``node.param=value`` overrides): ``feature_node`` for modules 2's features and pairs, ``pose_node`` for
module 3, ``segmentation_node`` for module 4, ``dense_node`` for module 5, ``inspection_node`` for module 6.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wing_inspection.errors import WingInspectionError


@dataclass(frozen=True)
class PipelineConfig:
    """Options of ``wing-inspect inspect`` (the offline pipeline)."""

    reference_path: str = field(default="", metadata={"help": "reference mesh (PLY/OBJ/STL); empty: no deviation"})
    segmenter_path: str = field(default="", metadata={"help": "part segmenter .pt (empty: the shipped one)"})
    max_images: int = field(default=500, metadata={"help": "images per camera at most"})
    dense_views: int = field(default=0, metadata={"help": "views used by the dense stage (0: all registered)"})
    fig17_views: int = field(default=8, metadata={"help": "views of the unmasked dense run for Fig. 17 (0: skip)"})
    aircraft_id: str = field(default="aircraft", metadata={"help": "name in the report"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: default)"})
    feature_study_images: int = field(default=4, metadata={
        "help": "consecutive images of one drone, from the middle of its flight, in the report's feature study "
                "(the paper's Table 1 and Fig. 13 with the pipeline's extractor; 0: skip)"})
    use_masks: bool = field(default=True, metadata={
        "help": "segment the parts and densify inside them; off: no segmentation, dense on whole images "
                "(scenes that are not aircraft, Fig. 17a)"})
    params_file: str = field(default="", metadata={
        "help": "ROS 2 parameter YAML with sections per node (feature_node, pose_node, segmentation_node, "
                "dense_node, inspection_node); empty: the shipped config/*.yaml"})
    overrides: tuple[str, ...] = field(default=(), metadata={
        "help": "parameters 'node.param=value' (YAML value) over the file, e.g. feature_node.max_keypoints=1024"})
    workers: int = field(default=0, metadata={
        "help": "Ray actors for the per-image and per-pair work (features, matches, segmentation); 0: in this process"})
    ray_address: str = field(default="", metadata={
        "help": "Ray cluster to run that work on ('auto', 'ray://HOST:10001'); empty: a local Ray when workers > 0"})


def _stage(report, name: str, fn, *args, **kw):
    t0 = time.perf_counter()
    try:
        out = fn(*args, **kw)
    except WingInspectionError as err:
        report.add_error(name, str(err))
        print(f"  {name}: ERROR {err}")
        return None
    report.add_section(name, {"seconds": round(time.perf_counter() - t0, 1)})
    return out


def load_flight(bag: Path, max_images: int = 500) -> dict[str, Any]:
    """Images per drone (time order), camera_info per drone and chessboard topics of a flight bag."""
    from wing_inspection.io.bag import BagReader
    from wing_inspection.io.convert import camera_info_to_model
    from wing_inspection.io.info import camera_info_topic_for, drone_of

    images, cams, seqs, stamps, calib = {}, {}, {}, {}, {}
    with BagReader(bag) as reader:
        topics = reader.image_topics()
        have = {t.name for t in reader.topics()}
        for topic in topics:
            drone = drone_of(topic)
            if "calibration" in topic:
                calib[drone] = topic
                continue
            info_topic = camera_info_topic_for(topic)
            if info_topic in have:
                cams[drone] = camera_info_to_model(next(reader.messages([info_topic])).msg, drone)
            for k, (stamp, rgb) in enumerate(reader.images(topic)):
                if k >= max_images:
                    break
                image_id = f"{drone}/{k:06d}"
                images[image_id] = rgb
                stamps[image_id] = stamp
                seqs.setdefault(drone, []).append(image_id)
    if not images:
        raise WingInspectionError(f"{bag} has no flight image topic (camera/image_raw)")
    return {"images": images, "cameras": cams, "sequences": seqs, "stamps": stamps, "calibration_topics": calib}


def calibrate_from_bag(bag: Path, topics: dict[str, str], out: Path, board: tuple[int, int, float]) -> dict:
    """Module 1 per drone from its chessboard topic; returns {drone: CameraModel}."""
    from wing_inspection.core.calibration import (
        CalibrationConfig,
        calibrate_from_chessboard,
        check_quality,
        select_views,
    )
    from wing_inspection.core.calibration_output import write_calibration
    from wing_inspection.io.bag import BagReader

    cams = {}
    for drone, topic in sorted(topics.items()):
        cfg = CalibrationConfig(board_cols=board[0], board_rows=board[1], square_size_m=board[2], camera_name=drone)
        with BagReader(bag) as reader:
            frames = ((f"{drone}@{stamp}", rgb) for stamp, rgb in reader.images(topic))
            views = select_views(frames, cfg, min_distance=0.0)
        result = calibrate_from_chessboard(views, cfg)
        check_quality(result)
        write_calibration(result, out / drone)
        cams[drone] = result.camera
        print(f"  {drone}: {len(result.used_views)} views, RMS {result.rms_px:.3f} px")
    return cams


def _feature_study(report, images: dict, stamps: dict, feature_cfg, n: int, out: Path) -> None:
    """Module 2's figures in the report: the paper's Table 1 (keypoints against the confidence threshold v1) and
    Fig. 13 (cumulative share of mutual nearest-neighbour matches under the distance v2) on ``n`` consecutive
    images of one drone from the middle of its flight (adjacent images form the pairs, as in the paper), and
    Fig. 11c (the first pair's matches traced)."""
    from wing_inspection.core.feature_study import study_features, write_study

    t0 = time.perf_counter()
    drones: dict[str, list[str]] = {}
    for i in sorted(images, key=lambda i: (stamps[i], i)):
        drones.setdefault(i.split("/")[0], []).append(i)
    seq = max(drones.values(), key=len)
    start = max(0, (len(seq) - n) // 2)
    names = seq[start:start + n]
    chosen = [(i, images[i]) for i in names]
    try:
        study = study_features(chosen, feature_cfg)
    except WingInspectionError as err:
        report.add_error("features", str(err))
        return
    paths = write_study(study, chosen, out)
    report.add_section("features", {
        "extractor": study["extractor"], "images": names, "pairs": study["pairs"],
        "table1": [{k: r[k] for k in ("v1", "keypoints_mean", "matches", "share_nnd_below_0.5")}
                   for r in study["table1"]],
        "fig13_share_below_v2": {str(c["v2"]): round(c["share"], 4) for c in study["fig13"]},
        "seconds": round(time.perf_counter() - t0, 1)})
    report.add_figure("features", "keypoints against v1 (Table 1) and the cumulative NN-distance distribution "
                                  "(Fig. 13)", paths["plot"])
    if paths["trace"].exists():
        report.add_figure("features", f"{names[0]}: mutual-NN matches to {names[1]}, blue close, red far "
                                      "(Fig. 11c)", paths["trace"])


@dataclass
class _Run:
    """What the stages of one run share: the output folder, the stage parameters, the report, the flight read,
    the cameras, and the wall time and peak memory of each stage."""

    out: Path
    params: Any
    report: Any
    meter: Any
    flight: dict[str, Any] = field(default_factory=dict)
    cams: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    memory: dict[str, float] = field(default_factory=dict)
    workers: Any = None   # RayWorkers when the per-image and per-pair work runs on Ray

    def done(self, stage: str, t0: float) -> None:
        """Record ``stage``'s wall time since ``t0`` and the peak memory since the last stage."""
        self.timings[stage] = time.perf_counter() - t0
        self.memory[stage] = self.meter.take()


def _calibration(run: _Run, bag: Path, board: tuple[int, int, float] | None) -> None:
    """Module 1: each drone's camera from its chessboard topic when ``board`` is given, else the bag's
    camera_info; a drone with neither is an error."""
    t0 = time.perf_counter()
    flight, report, out = run.flight, run.report, run.out
    run.cams = dict(flight["cameras"])
    if flight["calibration_topics"] and board is not None:
        print("[pipeline] module 1: chessboard calibration per drone")
        got = _stage(report, "calibration", calibrate_from_bag, bag, flight["calibration_topics"], out / "calibration",
                     board)
        if got:
            run.cams.update(got)
            calib = {}
            for d in got:
                cj = json.loads((out / "calibration" / d / "calibration.json").read_text())
                calib[d] = {"rms_px": cj.get("rms_px"), "views": len(cj.get("views", []))}
                for png in ("per_view_errors.png", "board_poses.png"):
                    report.add_figure("calibration", f"{d}: {png[:-4].replace('_', ' ')} (Fig. 10)",
                                      out / "calibration" / d / png)
            report.add_section("calibration", calib)
    missing = [d for d in flight["sequences"] if d not in run.cams]
    if missing:
        raise WingInspectionError(f"no camera_info and no chessboard topic for {', '.join(missing)}: "
                                  "calibrate first (wing-inspect calibrate)")
    run.done("calibration", t0)


def _poses(run: _Run, cfg: PipelineConfig):
    """Modules 2 + 3 (and module 2's study for the report): the sparse model."""
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.pairs import StreamPairConfig
    from wing_inspection.core.poses import PoseConfig
    from wing_inspection.core.sparse_pipeline import PairConfig, run_sparse

    images, stamps, params = run.flight["images"], run.flight["stamps"], run.params
    feature_cfg = params.config(FeatureConfig, "feature_node")
    if cfg.feature_study_images > 1:   # timed apart: the poses' time stays the mapping's own
        print("[pipeline] module 2: feature study (Table 1, Fig. 13)")
        t0 = time.perf_counter()
        _feature_study(run.report, images, stamps, feature_cfg, cfg.feature_study_images, run.out / "features")
        run.timings["features"] = time.perf_counter() - t0
    print("[pipeline] modules 2+3: features, matches, poses")
    t0 = time.perf_counter()
    per_image_cam = {i: run.cams[i.split("/")[0]] for i in images}
    # one time-ordered stream, paired as the feature node pairs it: drones flying together interleave, so
    # neighbours in time are cross-drone pairs
    stream = {"flight": sorted(images, key=lambda i: (stamps[i], i))}
    model = run_sparse(images, per_image_cam, stream, run.out / "sparse", feature_cfg,
                       params.config(PoseConfig, "pose_node"),
                       pair_cfg=PairConfig.stream(params.config(StreamPairConfig, "feature_node")),
                       workers=run.workers)
    run.done("poses", t0)
    run.report.add_section("poses", {"registered": len(model.registered), "images": len(images),
                                     "points": int(len(model.points)),
                                     "mean_reprojection_px": round(model.mean_reproj_error_px, 3),
                                     "seconds": round(run.timings["poses"], 1),
                                     **{("pairs" if k == "pairs" else f"seconds_{k}"): round(v, 1)
                                        for k, v in model.timings.items()}})
    run.report.add_figure("poses", "camera poses around the sparse cloud (Fig. 14)", run.out / "sparse" / "poses.png")
    print(f"  registered {len(model.registered)}/{len(images)}, {len(model.points)} points")
    return model


def _segmentation(run: _Run, cfg: PipelineConfig) -> dict[str, np.ndarray]:
    """Module 4: a part label mask per image (none with ``use_masks`` off), overlays in the report."""
    import cv2

    print("[pipeline] module 4: part segmentation")
    t0 = time.perf_counter()
    images, out, report = run.flight["images"], run.out, run.report
    masks = {}
    if not cfg.use_masks:
        print("  skipped (use_masks off): dense on whole images")
    else:
        from tqdm import tqdm

        from wing_inspection.core.segmentation import PartSegmenter, SegmentationConfig, overlay

        seg_cfg = run.params.config(SegmentationConfig, "segmentation_node")
        if cfg.segmenter_path:
            seg_cfg = dataclasses.replace(seg_cfg, model_path=cfg.segmenter_path)
        if run.workers is not None:
            ids = sorted(images)
            masks = dict(zip(ids, run.workers.segment([images[i] for i in ids]), strict=True))
        else:
            seg = PartSegmenter(seg_cfg)
            for i in tqdm(sorted(images), desc="segment", unit="img"):
                masks[i] = seg.segment(images[i]).label
        (out / "masks").mkdir(exist_ok=True)
        for i in sorted(masks)[:: max(1, len(masks) // 4)][:4]:
            report.add_figure("segmentation", f"{i}: parts (Fig. 15)", overlay(images[i], masks[i]))
        for i, m in masks.items():
            cv2.imwrite(str(out / "masks" / (i.replace("/", "_") + ".png")), m)
    run.done("segmentation", t0)
    report.add_section("segmentation", {"images": len(masks), "seconds": round(run.timings["segmentation"], 1),
                                        "source": "none (use_masks off)" if not cfg.use_masks else "Mask R-CNN"})
    return masks


def _dense(run: _Run, cfg: PipelineConfig, model, masks: dict[str, np.ndarray]):
    """Module 5 on the registered views (``dense_views`` of them), then the masked / unmasked comparison of
    Fig. 17 on a few consecutive views."""
    from wing_inspection.core.cloud import write_cloud_ply
    from wing_inspection.core.dense import DenseConfig, PhotometricConfig, dense_reconstruct, prepare_view

    images, report = run.flight["images"], run.report
    print(f"[pipeline] module 5: dense MVS {'inside the part masks' if cfg.use_masks else 'on whole images'}")
    t0 = time.perf_counter()

    def view(i: str):
        return prepare_view(i, images[i], run.cams[i.split("/")[0]], model.cam_from_world[i], masks.get(i))

    ids = sorted(model.cam_from_world)
    if cfg.dense_views and len(ids) > cfg.dense_views:
        ids = [ids[int(k)] for k in np.linspace(0, len(ids) - 1, cfg.dense_views).round()]
    views = [view(i) for i in ids]
    dense_cfg = run.params.config(DenseConfig, "dense_node", use_masks=cfg.use_masks)
    photometric = run.params.config(PhotometricConfig, "dense_node")
    dense = dense_reconstruct(views, model.points, dense_cfg, progress=True, photometric=photometric)
    run.done("dense", t0)
    write_cloud_ply(run.out / "dense" / "dense_points.ply", dense.cloud)
    report.add_section("dense", {"points": len(dense.cloud), "views": len(views), "skipped": dense.skipped,
                                 "voxel_m": dense.voxel_m, "seconds": round(run.timings["dense"], 1)})
    if photometric.photometric:
        report.add_section("dense", {"photometric": dense.photometric})
    print(f"  {len(dense.cloud)} points from {len(views)} views")
    t0 = time.perf_counter()
    if cfg.fig17_views > 0 and cfg.use_masks:
        # consecutive images in time (neighbouring viewpoints), so each has sources for the sweep
        near = sorted(model.cam_from_world, key=lambda i: (run.flight["stamps"][i], i))[: cfg.fig17_views]
        sub = [view(i) for i in near]
        sub_masked = dense_reconstruct(sub, model.points, dataclasses.replace(dense_cfg, use_masks=True)).cloud
        unmasked = dense_reconstruct(sub, model.points, dataclasses.replace(dense_cfg, use_masks=False)).cloud
        report.add_section("dense", {"fig17_views": len(sub), "fig17_points_with_masks": len(sub_masked),
                                     "fig17_points_without_masks": len(unmasked)})
        from wing_inspection.core.inspection import cloud_figures

        cloud_figures(sub_masked, unmasked, report)
        run.done("fig17", t0)
    return dense


def _inspection(run: _Run, cfg: PipelineConfig, dense) -> dict[str, Any]:
    """Module 6: mesh, alignment to the reference, deviation, findings."""
    from wing_inspection.core.detectability import DetectabilityConfig
    from wing_inspection.core.deviation import DeviationConfig
    from wing_inspection.core.inspection import InspectionConfig, inspect_cloud, load_reference
    from wing_inspection.core.surface import MeshConfig

    print("[pipeline] module 6: mesh, deviation, findings")
    t0 = time.perf_counter()
    reference = None
    if cfg.reference_path:
        reference = _stage(run.report, "reference", load_reference, cfg.reference_path)
    p = run.params
    res = inspect_cloud(dense.cloud, run.out, run.report, reference, p.config(InspectionConfig, "inspection_node"),
                        p.config(MeshConfig, "inspection_node"), p.config(DeviationConfig, "inspection_node"),
                        p.config(DetectabilityConfig, "inspection_node"))
    run.done("inspection", t0)
    return res


def _ray_workers(run: _Run, cfg: PipelineConfig):
    """The Ray actors of modules 2 and 4 (per image and per pair), with the stages' own configs."""
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.segmentation import SegmentationConfig
    from wing_inspection.core.workers import RayWorkers, WorkersConfig

    seg_cfg = run.params.config(SegmentationConfig, "segmentation_node")
    if cfg.segmenter_path:
        seg_cfg = dataclasses.replace(seg_cfg, model_path=cfg.segmenter_path)
    t0 = time.perf_counter()
    workers = RayWorkers(WorkersConfig(cfg.workers, cfg.ray_address), run.params.config(FeatureConfig, "feature_node"),
                         seg_cfg)
    where = cfg.ray_address or "local"
    print(f"[pipeline] Ray ({where}): {workers.size} workers in {time.perf_counter() - t0:.0f} s")
    run.report.add_section("workers", {"backend": "ray", "address": where, "workers": workers.size})
    return workers


def run_pipeline(bag: str | Path, out: str | Path, cfg: PipelineConfig = PipelineConfig(),
                 board: tuple[int, int, float] | None = None) -> dict[str, Any]:
    """All stages on ``bag`` into ``out`` (see the module doc); returns the report paths and results."""
    import torch

    from wing_inspection.config import StageParams
    from wing_inspection.core.report import Report
    from wing_inspection.profiling import PeakMemory

    params = StageParams(cfg.params_file or None, cfg.overrides)
    params.check()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    bag, out = Path(bag), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(out, params, Report(cfg.aircraft_id), PeakMemory())
    t_all = time.perf_counter()
    print(f"[pipeline] reading {bag}")
    run.flight = load_flight(bag, cfg.max_images)
    run.done("read", t_all)
    _calibration(run, bag, board)
    try:
        if cfg.workers > 0 or cfg.ray_address:
            run.workers = _ray_workers(run, cfg)
        model = _poses(run, cfg)
        masks = _segmentation(run, cfg)
    finally:
        if run.workers is not None:
            run.workers.close()
    dense = _dense(run, cfg, model, masks)
    res = _inspection(run, cfg, dense)
    run.timings["total"] = time.perf_counter() - t_all
    run.report.add_section("timings_s", {k: round(v, 1) for k, v in run.timings.items()})
    run.memory["total"] = max(run.memory.values())
    run.report.add_section("peak_rss_mib", run.memory)
    run.meter.close()
    paths = run.report.write(out)
    print(f"[pipeline] {len(res['findings'])} findings; report {paths['html']} ({run.timings['total']:.0f} s)")
    return {"paths": paths, "model": model, "dense": dense, "inspection": res, "report": run.report, "masks": masks,
            "timings": run.timings, "memory": run.memory}
