"""``wing-inspect demo``: the main job with no arguments.

Simulates the demo flight (2 drones, each with a ring light at its lens; dents on the right wing, a bump on the
fuselage, paint damage on the left wing), runs every module on the bag (the dense stage's photometric step on)
and writes the inspection report, then grades each stage against the simulator's ground truth, and each damage
against the report's detectability map. The simulation is reused when it is already there.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from wing_inspection.io.bag import BagReader
from wing_inspection.io.info import bag_summary, format_summary
from wing_inspection.sim.flight import SimConfig, bag_path_for, simulate_to_folder

log = logging.getLogger(__name__)


def grade(result: dict, sim_dir: Path, cfg: SimConfig) -> dict:
    """The run against the simulator's truth: poses, masks, dense cloud, findings."""
    from wing_inspection.core.alignment import apply
    from wing_inspection.core.evaluation import (
        distance_to_mesh,
        evaluate_findings,
        evaluate_poses,
        mask_iou,
        part_label_agreement,
    )
    from wing_inspection.core.mesh import read_ply
    from wing_inspection.sim.flight import load_truth

    truth = load_truth(sim_dir)
    span = cfg.aircraft.span_m
    out: dict = {}
    true_poses = {t["image_id"]: np.array(t["cam_from_world"]) for t in truth["poses"]["images"]}
    model = result["model"]
    err = evaluate_poses(model.cam_from_world, true_poses, span_m=span)
    out["poses"] = {"registered": err.registered, "total": err.total,
                    "center_error_median_pct_span": 100 * err.center_median_frac,
                    "rotation_error_median_deg": err.rotation_median_deg}
    import cv2

    masks = result["masks"]
    tm = [cv2.imread(str(sim_dir / "truth" / t["mask"]), cv2.IMREAD_UNCHANGED) for t in truth["poses"]["images"]
          if t["image_id"] in masks]
    pm = [masks[t["image_id"]] for t in truth["poses"]["images"] if t["image_id"] in masks]
    out["segmentation_iou"] = mask_iou(pm, tm)
    damaged = read_ply(sim_dir / "truth" / "aircraft_damaged.ply")
    dev = result["inspection"]["deviation"]
    if dev is not None:
        T = dev.alignment.transform
        pts = apply(T, result["dense"].cloud.points)
        d = distance_to_mesh(pts, damaged)
        out["dense"] = {"median_pct_span": 100 * float(np.median(d)) / span,
                        "p90_pct_span": 100 * float(np.percentile(d, 90)) / span,
                        "off_aircraft_share": float(np.mean(d > 0.01 * span)),
                        "part_agreement": part_label_agreement(pts, result["dense"].cloud.parts, damaged)}
        dm = distance_to_mesh(dev.mesh.vertices, damaged)
        out["mesh"] = {"median_pct_span": 100 * float(np.median(dm)) / span}
        fm = evaluate_findings(result["inspection"]["findings"], truth["damage"]["damages"], 0.01 * span)
        out["findings"] = {"found": len(result["inspection"]["findings"]), "matched": fm.matched, "missed": fm.missed,
                           "false": len(fm.false), "center_errors_mm": [1000 * e for e in fm.position_errors_m],
                           "depth_errors_mm": fm.depth_errors_mm}
        if result["inspection"].get("detectability") is not None:
            from wing_inspection.core.evaluation import grade_against_map

            reference = read_ply(sim_dir / "truth" / "aircraft_reference.ply")
            out["detectability"] = grade_against_map(result["inspection"]["findings"], truth["damage"]["damages"],
                                                     result["inspection"]["detectability"], reference, 0.01 * span)
    return out


def lamp_overrides(cfg: SimConfig) -> tuple[str, ...]:
    """The dense stage's photometric parameters for a flight flown with the drones' lamp (none without)."""
    lamp = cfg.lamp()
    if lamp is None:
        return ()
    return ("dense_node.photometric=true", f"dense_node.lamp_offset=[{', '.join(f'{v:g}' for v in lamp.offset_m)}]")


def _demo_graph(bag: Path, sim_dir: Path, out: Path, board: dict, sim_cfg: SimConfig) -> int:
    """The same flight through the ROS 2 graph (one process per node); findings graded from report.json."""
    from wing_inspection.core.evaluation import evaluate_findings
    from wing_inspection.graph import GraphConfig, GraphError, run_graph
    from wing_inspection.sim.flight import load_truth

    cfg = GraphConfig(reference_path=str(sim_dir / "truth" / "aircraft_reference.ply"), board=(board["cols"], board["rows"]),
                      square_m=board["square_m"], aircraft_id="sim-demo",
                      overwrite=True, overrides=lamp_overrides(sim_cfg))
    try:
        res = run_graph(bag, out / "graph", cfg)
    except GraphError as err:
        print(f"graph failed: {err}")
        return err.code
    report = json.loads((out / "graph" / "report" / "report.json").read_text())
    fm = evaluate_findings(report["findings"], load_truth(sim_dir)["damage"]["damages"], 0.01)
    print(f"  graph: {res['registered']} poses, {len(report['findings'])} findings; truth dents/bumps matched "
          f"{len(fm.matched)}, missed {fm.missed}, false {len(fm.false)}")
    print(f"report: {res['report']}")
    return 0


def run_demo(out: Path, seed: int = 0, graph: bool = False) -> int:
    """Run the demo into ``out`` (the offline path, or the ROS 2 graph with ``graph``); returns an exit code."""
    from wing_inspection.pipeline import PipelineConfig, run_pipeline
    from wing_inspection.sim.flight import load_truth

    out = Path(out)
    sim_dir = out / "sim"
    cfg = SimConfig.from_preset("demo", seed=seed, drone_light=True)
    bag = bag_path_for(sim_dir, cfg.bag_format)
    if not bag.exists():
        print(f"[1/4] simulating a {cfg.drones}-drone flight ({cfg.drones * cfg.images_per_drone} images) -> {sim_dir}")
        simulate_to_folder(cfg, sim_dir, progress=True)
    else:
        print(f"[1/4] simulation found in {sim_dir} (delete it to simulate again)")
    print(f"[2/4] bag summary of {bag}")
    with BagReader(bag) as reader:
        summary = bag_summary(reader)
    print(format_summary(summary))
    (out / "bag_info.json").write_text(json.dumps(summary, indent=2))
    board = load_truth(sim_dir)["calibration"]["board"]
    if graph:
        print("[3/3] the six modules as ROS 2 nodes, one process each, fed by the bag player")
        return _demo_graph(bag, sim_dir, out, board, cfg)
    print("[3/4] the six modules on the bag (reference: the undamaged aircraft's surface)")
    pcfg = PipelineConfig(reference_path=str(sim_dir / "truth" / "aircraft_reference.ply"), aircraft_id="sim-demo",
                          dense_views=36, overrides=lamp_overrides(cfg))
    result = run_pipeline(bag, out / "report", pcfg, board=(board["cols"], board["rows"], board["square_m"]))
    print("[4/4] grading against the simulator's ground truth")
    g = grade(result, sim_dir, cfg)
    (out / "report" / "grading.json").write_text(json.dumps(g, indent=2, default=float))
    p = g["poses"]
    print(f"  poses: {p['registered']}/{p['total']} registered, centre error {p['center_error_median_pct_span']:.2f} % "
          f"of span, rotation {p['rotation_error_median_deg']:.2f} deg")
    print("  segmentation IoU: " + ", ".join(f"{k} {v:.3f}" for k, v in g["segmentation_iou"].items()))
    if "dense" in g:
        d = g["dense"]
        print(f"  dense: median {d['median_pct_span']:.3f} % of span, p90 {d['p90_pct_span']:.3f} %, off the "
              f"aircraft {100 * d['off_aircraft_share']:.1f} %, part labels {100 * d['part_agreement']:.1f} %")
        f = g["findings"]
        print(f"  findings: {f['found']} reported, truth dents/bumps matched {len(f['matched'])}, missed {f['missed']}, "
              f"false {f['false']}; depth errors (mm) {[round(e, 2) for e in f['depth_errors_mm']]}")
        for row in g.get("detectability", []):
            verdict = ("found" if row["found"] else "MISSED") if row["expected"] else (
                "found (below the map's value)" if row["found"] else "below detectability")
            where = "not assessed" if row["map_mm"] is None else f"map {row['map_mm']:.1f} mm"
            print(f"    {row['kind']} {row['depth_mm']:.1f} mm r {row['radius_mm']:.0f} mm on the {row['part']}: "
                  f"{where}: {verdict}")
        rows = g.get("detectability", [])
        if rows:
            exp = [r for r in rows if r["expected"]]
            print(f"  against the detectability map: {sum(r['found'] for r in exp)} of {len(exp)} damages deeper than "
                  f"their place's value found; {len(rows) - len(exp)} below detectability or not assessed")
    print(f"report: {result['paths']['html']}")
    return 0
