"""Module 6 as one call: dense cloud -> Poisson mesh -> alignment to the reference -> deviation -> findings,
with the report's figures (mesh renders, deviation heatmaps from several viewpoints, findings marked).

Failures of a stage (too few points, a reference that does not overlap) become errors in the report;
the stages before them still report what they have.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.detectability import DetectabilityConfig
from wing_inspection.core.deviation import DeviationConfig, DeviationError, compare_to_reference
from wing_inspection.core.mesh import LabelledMesh, MeshError, read_ply
from wing_inspection.core.render_views import deviation_colors, part_colors, render_mesh, render_points, standard_views
from wing_inspection.core.report import Report
from wing_inspection.core.surface import MeshConfig, SurfaceError, poisson_mesh, write_meshes


@dataclass(frozen=True)
class InspectionConfig:
    """Options of the inspection stage besides :class:`MeshConfig` and :class:`DeviationConfig`."""

    reference_path: str = field(default="", metadata={
        "help": "reference surface (PLY/OBJ/STL: CAD, the undamaged aircraft or an earlier inspection's mesh.ply)"})
    reference_transform: tuple[float, ...] = field(default=(), metadata={
        "help": "16 numbers, row-major reference_from_model; empty: estimate (parts, else FPFH) + ICP"})
    aircraft_id: str = field(default="aircraft", metadata={"help": "name in the report"})
    heatmap_limit_mm: float = field(default=4.0, metadata={"help": "colour scale of the deviation heatmaps (+-mm)"})
    render_width: int = field(default=640, metadata={"help": "width of the report's renders (px)"})


def load_reference(path: str | Path) -> LabelledMesh:
    """A reference mesh file; errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"reference mesh {p} not found (parameter reference_path)")
    mesh = read_ply(p)
    if len(mesh.faces) == 0:
        raise MeshError(f"reference {p} has no triangles: give a surface mesh (PLY/OBJ/STL)")
    return mesh


def _mark_findings(img: np.ndarray, findings: list[dict], T: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    from wing_inspection.core.render_views import _K

    K = _K(*size)
    out = img.copy()
    for i, f in enumerate(findings):
        c = T[:3, :3] @ np.asarray(f["center_m"]) + T[:3, 3]
        if c[2] <= 0:
            continue
        u, v = int(K[0, 0] * c[0] / c[2] + K[0, 2]), int(K[1, 1] * c[1] / c[2] + K[1, 2])
        cv2.circle(out, (u, v), 14, (0, 0, 0), 2)
        cv2.putText(out, str(i + 1), (u + 14, v - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 2)
    return out


def inspect_cloud(cloud: LabelledCloud, out_dir: str | Path, report: Report, reference: LabelledMesh | None = None,
                  cfg: InspectionConfig = InspectionConfig(), mesh_cfg: MeshConfig = MeshConfig(),
                  dev_cfg: DeviationConfig = DeviationConfig(),
                  det_cfg: DetectabilityConfig = DetectabilityConfig()) -> dict[str, Any]:
    """Mesh, deviation and findings of ``cloud`` into ``report`` (and ``out_dir/mesh``); returns the results."""
    out = Path(out_dir)
    size = (cfg.render_width, cfg.render_width * 3 // 4)
    result: dict[str, Any] = {"mesh": None, "deviation": None, "findings": []}
    if len(cloud) == 0:
        report.add_error("mesh", "the dense cloud is empty: nothing to mesh (see the dense stage's skipped views)")
        return result
    try:
        mesh, stats = poisson_mesh(cloud, mesh_cfg)
    except SurfaceError as err:
        report.add_error("mesh", str(err))
        return result
    files = write_meshes(mesh, out / "mesh")
    result["mesh"] = mesh
    report.add_section("mesh", {**stats, "files": {k: str(v.relative_to(out)) for k, v in files.items()}})
    views = standard_views(mesh.vertices)
    for name in ("front_left", "top"):
        report.add_figure("mesh", f"Poisson mesh, image colours ({name.replace('_', ' ')})",
                          render_mesh(mesh, views[name], size=size))
    report.add_figure("mesh", "Poisson mesh by part (red left wing, blue right wing, yellow fuselage, green tail)",
                      render_mesh(mesh, views["front_left"], part_colors(mesh.vertex_part), size=size))
    if reference is None:
        report.add_error("deviation", "no reference surface given (parameter reference_path): the mesh is "
                                      "reported without deviation or findings")
        return result
    given = None
    if cfg.reference_transform:
        if len(cfg.reference_transform) != 16:
            report.add_error("alignment", f"reference_transform needs 16 numbers, got {len(cfg.reference_transform)}")
            return result
        given = np.asarray(cfg.reference_transform, float).reshape(4, 4)
    try:
        dev = compare_to_reference(mesh, reference, dev_cfg, cloud, given)
    except DeviationError as err:
        report.add_error("alignment", str(err))
        return result
    result["deviation"] = dev
    result["findings"] = dev.findings
    report.findings = dev.findings
    report.add_section("alignment", dev.alignment.to_dict())
    report.add_section("deviation", dev.stats)
    if dev.stats.get("edge_zone_share"):
        report.add_section("not assessed", {
            "note": f"{100 * dev.stats['edge_zone_share']:.0f} % of the mesh vertices lie within "
                    f"{dev.stats['edge_margin_mm']:g} mm of an edge of the reference (wing tips, leading and "
                    "trailing edges, the fin's top) or of a junction of two parts (edge_margin_mm): stereo sees "
                    "them at its silhouettes and is not trusted there, so they get no deviation; inspect them by "
                    "eye", "share": dev.stats["edge_zone_share"]})
    if dev.elongated:
        # kept in the report for the inspector, not counted as damage: most are stereo errors along lines
        report.add_section("elongated deviations", {
            "note": f"regions beyond tolerance whose compactness is under {dev_cfg.min_compactness:g} "
                    "(min_compactness): stereo errors lie along silhouettes, the fuselage spine and highlight "
                    "stripes; a crease would too, so look at them",
            "regions": [{k: f[k] for k in ("kind", "part", "center_m", "depth_mm", "area_mm2", "extent_mm",
                                           "compactness", "confidence")} for f in dev.elongated]})
    result["detectability"] = _detectability(dev, reference, dev_cfg, det_cfg, report, out, size)
    cols = deviation_colors(dev.deviation_m * 1000, cfg.heatmap_limit_mm)
    aviews = standard_views(dev.mesh.vertices)
    for name, T in aviews.items():
        img = render_mesh(dev.mesh, T, cols, size=size)
        report.add_figure("deviation", f"deviation heatmap ({name.replace('_', ' ')}): blue into the skin, red out, "
                                       f"+-{cfg.heatmap_limit_mm:g} mm; circles: findings",
                          _mark_findings(img, dev.findings, T, size))
    return result


def _detectability(dev, reference: LabelledMesh, dev_cfg: DeviationConfig, det_cfg: DetectabilityConfig,
                   report: Report, out: Path, size: tuple[int, int]):
    """The detectability map of ``dev`` (core/detectability.py) into the report, a figure and a per-vertex PLY."""
    from wing_inspection.core.detectability import detectability_map, mdd_colors
    from wing_inspection.core.mesh import write_ply

    tol = dev.tolerance_m if dev.tolerance_m is not None else dev.stats["effective_tolerance_mm"] / 1000.0
    dmap = detectability_map(reference, dev.mesh, dev.deviation_m, tol,
                             dev.stats["noise_sigma_mm"] / 1000.0, dev_cfg.min_area_mm2, dev.flagged, det_cfg)
    r0 = float(det_cfg.radii_mm[0])
    cols = mdd_colors(dmap.mdd_mm[r0])
    folder = out / "mesh"
    folder.mkdir(parents=True, exist_ok=True)
    ply = folder / "detectability.ply"
    write_ply(ply, LabelledMesh(reference.vertices, reference.faces, reference.face_part, cols))
    report.add_section("detectability", {
        "note": "per cell of the reference skin, the shallowest dent of each radius that the findings would show "
                "there (mm; null: not assessed); per part, the area share assessed to each depth",
        "cell_mm": det_cfg.cell_mm, "radii_mm": list(det_cfg.radii_mm), "depth_recovery": det_cfg.depth_recovery,
        "parts": dmap.summary, "cells": dmap.cells, "file": str(ply.relative_to(out))})
    views = standard_views(reference.vertices)
    for name in ("top", "front_left"):
        report.add_figure("detectability", f"minimum detectable depth, dents of radius {r0:g} mm ({name.replace('_', ' ')}): "
                                           "green 0, yellow 3, red 6 mm or more; grey: not assessed",
                          render_mesh(LabelledMesh(reference.vertices, reference.faces, reference.face_part, cols),
                                      views[name], cols, size=size))
    return dmap


def cloud_figures(with_masks: LabelledCloud, without_masks: LabelledCloud | None, report: Report,
                  width: int = 640) -> None:
    """Paper Fig. 17: the dense cloud with and without the part masks, from the same viewpoint."""
    size = (width, width * 3 // 4)
    base = with_masks.points if len(with_masks) else (without_masks.points if without_masks is not None else None)
    if base is None or len(base) == 0:
        return
    T = standard_views(base)["front_left"]
    # pull the camera back so the unmasked cloud (floor, clutter) is in the picture too
    T2 = T.copy()
    T2[:3, 3] += np.array([0, 0, 0.6 * float(np.linalg.norm(np.ptp(base, axis=0)))])
    report.add_figure("dense", f"dense cloud inside the part masks: {len(with_masks)} points (Fig. 17b)",
                      render_points(with_masks.points, with_masks.colors, T2, size))
    if without_masks is not None:
        report.add_figure("dense", f"dense cloud without masks: {len(without_masks)} points (Fig. 17a)",
                          render_points(without_masks.points, without_masks.colors, T2, size))
