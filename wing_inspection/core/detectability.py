"""Detectability map: for each patch of the reference skin, the shallowest dent of a given radius that the
findings would have shown there, from what was measured there; ``None`` where the skin was not assessed.

The reference surface is cut into cells of ``cell_mm`` per part and facing (a wing's upper and lower skin are
different cells). Each reference vertex takes the deviation of the assessed vertex of the aligned mesh nearest
along the skin (within ``reach_mm``, facing the same way): the same field that the findings are cut from
(measured points only, local baseline removed, edges and junctions left out). Per cell:

- ``assessed_share``: area share of the cell with a deviation; under ``min_assessed_share`` the cell is not
  assessed (``None``): holes, skin no camera saw, fills without a measurement, edge zones. Within an assessed
  cell, the vertices without a deviation are not assessed either (the per-vertex map and the part summaries).
- ``noise_mm``: 1.4826 MAD of the cell's deviation, the vertices of findings and elongated regions left out
  (they are what is being looked for, not noise); never less than the whole field's.
- the minimum detectable depth for radius ``r``: the finder flags a region when its core beyond the tolerance
  ``tol`` there (the whole field's, or the local noise's where that is larger) covers ``min_area_mm2``; for the
  dent profile ``(1 - (d/r)^2)^2`` that needs a depth of ``tol / (1 - A_min / (pi r^2))^2``, plus
  ``noise_margin`` local noise sigmas so that noise does not break the core, divided by the share of the true
  depth the surface reproduces (``depth_recovery``, measured by ``bench/bench_pod.py``).

Per part, the report gives the area share assessed to 2, 3 and 5 mm and the share not assessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wing_inspection.core.mesh import LabelledMesh
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part


@dataclass(frozen=True)
class DetectabilityConfig:
    """Options of the detectability map (ROS parameters of inspection_node)."""

    cell_mm: float = field(default=40.0, metadata={"help": "size of a map cell on the reference surface (mm)"})
    radii_mm: tuple[float, ...] = field(default=(20.0, 35.0), metadata={
        "help": "dent radii the minimum detectable depth is given for (mm)"})
    reach_mm: float = field(default=4.0, metadata={
        "help": "a reference vertex takes the deviation of the mesh vertex nearest along the skin within this "
                "distance (mm; at any depth up to 12 mm below or above it)"})
    min_assessed_share: float = field(default=0.6, metadata={
        "help": "cells with a smaller assessed area share are not assessed (0..1)"})
    noise_margin: float = field(default=2.0, metadata={"help": "local noise sigmas added to the needed depth"})
    depth_recovery: float = field(default=0.8, metadata={
        "help": "share of a dent's true depth the measured surface reproduces (0..1; bench/bench_pod.py)"})
    levels_mm: tuple[float, ...] = field(default=(2.0, 3.0, 5.0), metadata={
        "help": "depths the per-part summary gives the assessed area share for (mm)"})


@dataclass
class DetectabilityMap:
    """Per reference vertex: ``cell`` index and minimum detectable depth (mm, NaN: not assessed) per radius;
    per cell: the rows of the report."""

    cell: np.ndarray
    mdd_mm: dict[float, np.ndarray]
    cells: list[dict]
    summary: dict

    def at(self, point: np.ndarray, reference: LabelledMesh, radius_mm: float, normal: np.ndarray | None = None) -> float | None:
        """The map's value (mm) nearest to ``point`` (aircraft frame) for the closest stated radius; with
        ``normal``, only reference vertices facing the same way count (a wing's upper skin, not the lower)."""
        r = min(self.mdd_mm, key=lambda x: abs(x - radius_mm))
        cand = np.arange(len(reference.vertices))
        if normal is not None:
            cand = cand[reference.vertex_normals() @ np.asarray(normal, float) > 0.5]
        if not len(cand):
            return None
        k = cand[int(np.argmin(np.linalg.norm(reference.vertices[cand] - point, axis=1)))]
        v = self.mdd_mm[r][k]
        return None if not np.isfinite(v) else float(v)


def _cells(reference: LabelledMesh, cell_m: float) -> np.ndarray:
    """Cell index per reference vertex: part x facing (the dominant normal axis and sign, and up or down) x grid
    cell."""
    n = reference.vertex_normals()
    axis = np.argmax(np.abs(n), axis=1)
    facing = (axis * 2 + (n[np.arange(len(n)), axis] > 0)) * 2 + (n[:, 2] > 0)   # upper and lower skin apart
    grid = np.floor(reference.vertices / cell_m).astype(np.int64)
    key = np.concatenate([reference.vertex_part[:, None].astype(np.int64), facing[:, None], grid], 1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.ravel()


def required_depth_mm(tol_mm: float, noise_mm: float, radius_mm: float, min_area_mm2: float, cfg: DetectabilityConfig) -> float:
    """Depth (mm) a dent of ``radius_mm`` needs to become a finding (module doc); inf when it cannot."""
    share = min_area_mm2 / (np.pi * radius_mm ** 2)
    if share >= 1:
        return float("inf")
    return (tol_mm / (1 - share) ** 2 + cfg.noise_margin * noise_mm) / max(cfg.depth_recovery, 1e-6)


def detectability_map(reference: LabelledMesh, aligned: LabelledMesh, deviation_m: np.ndarray, tol_m,
                      sigma_m: float, min_area_mm2: float, damage_vertices: np.ndarray | None = None,
                      cfg: DetectabilityConfig = DetectabilityConfig()) -> DetectabilityMap:
    """The map (module doc) of ``deviation_m`` on the ``aligned`` mesh (reference frame); ``tol_m`` the finder's
    tolerance, one value or one per aligned vertex."""
    from wing_inspection.core.deviation import vertex_areas

    have = np.isfinite(deviation_m)
    quiet = have.copy()
    if damage_vertices is not None and len(damage_vertices):
        quiet[damage_vertices] = False
    tol_all = np.broadcast_to(np.asarray(tol_m, float), (len(aligned.vertices),))
    ref_dev, ref_quiet, ref_tol = _on_reference(reference, aligned, deviation_m, quiet, tol_all, cfg)
    cell = _cells(reference, cfg.cell_mm / 1000.0)
    areas = vertex_areas(reference)
    rows, mdd = _cell_rows(reference, cell, areas, ref_dev, ref_quiet, ref_tol, sigma_m, min_area_mm2, cfg)
    for r in mdd:   # within an assessed cell, a vertex without a measurement is still not assessed
        mdd[r][~np.isfinite(ref_dev)] = np.nan
    return DetectabilityMap(cell, mdd, rows, _part_summary(reference, areas, mdd, cfg))


def _on_reference(reference: LabelledMesh, aligned: LabelledMesh, deviation_m: np.ndarray, quiet: np.ndarray,
                  tol_all: np.ndarray, cfg: DetectabilityConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per reference vertex: the deviation, quietness (no finding there) and tolerance of the nearest aligned
    vertex along the skin that faces the same way, within ``reach_mm``; NaN / False / the median where none."""
    from scipy.spatial import cKDTree

    Vr = reference.vertices
    ref_dev = np.full(len(Vr), np.nan)
    ref_quiet = np.zeros(len(Vr), bool)
    ref_tol = np.full(len(Vr), float(np.median(tol_all)) if len(tol_all) else 0.0)
    have = np.isfinite(deviation_m)
    if not have.any():
        return ref_dev, ref_quiet, ref_tol
    idx = np.flatnonzero(have)
    k = min(16, len(idx))
    reach = cfg.reach_mm / 1000.0
    # candidates within the reach along the skin plus the depth of a deep dent (the mesh lies in it)
    d, nn = cKDTree(aligned.vertices[idx]).query(Vr, k=k, distance_upper_bound=reach + 0.012)
    d, nn = d.reshape(len(Vr), k), nn.reshape(len(Vr), k)
    cand = idx[np.minimum(nn, len(idx) - 1)]
    rn = reference.vertex_normals()
    off = aligned.vertices[cand] - Vr[:, None]
    tangential = np.linalg.norm(off - np.einsum("nkd,nd->nk", off, rn)[..., None] * rn[:, None], axis=2)
    # facing the same way (a thin wing's upper skin says nothing of its lower one), near along the skin
    ok = np.isfinite(d) & (np.einsum("nkd,nd->nk", aligned.vertex_normals()[cand], rn) > 0.5) & (tangential <= reach)
    tangential = np.where(ok, tangential, np.inf)
    first = np.argmin(tangential, axis=1)
    hit = ok[np.arange(len(Vr)), first]
    pick = cand[np.arange(len(Vr)), first][hit]
    ref_dev[hit] = deviation_m[pick]
    ref_quiet[hit] = quiet[pick]
    ref_tol[hit] = tol_all[pick]
    return ref_dev, ref_quiet, ref_tol


def _cell_rows(reference: LabelledMesh, cell: np.ndarray, areas: np.ndarray, ref_dev: np.ndarray,
               ref_quiet: np.ndarray, ref_tol: np.ndarray, sigma_m: float, min_area_mm2: float,
               cfg: DetectabilityConfig) -> tuple[list[dict], dict[float, np.ndarray]]:
    """One row per cell (part, centre, area, assessed share, tolerance, noise, shallowest dent per radius) and
    the per-vertex shallowest dent per radius."""
    Vr = reference.vertices
    n_cells = int(cell.max()) + 1 if len(cell) else 0
    area_c = np.bincount(cell, areas, n_cells)
    assessed_c = np.bincount(cell, areas * np.isfinite(ref_dev), n_cells)
    share_c = assessed_c / np.maximum(area_c, 1e-18)
    floor_mm = sigma_m * 1000.0
    mdd = {float(r): np.full(len(Vr), np.nan) for r in cfg.radii_mm}
    order = np.argsort(cell, kind="stable")
    bounds = np.searchsorted(cell[order], np.arange(n_cells + 1))
    rows = []
    for c in range(n_cells):
        members = order[bounds[c]:bounds[c + 1]]
        part = Part(int(np.bincount(reference.vertex_part[members], minlength=5).argmax()))
        row = {"cell": c, "part": part.label, "center_m": [round(float(x), 4) for x in Vr[members].mean(0)],
               "area_mm2": round(float(area_c[c]) * 1e6, 1), "assessed_share": round(float(share_c[c]), 3)}
        vals = ref_dev[members][ref_quiet[members]] * 1000.0
        seen = np.isfinite(ref_dev[members])
        row["tolerance_mm"] = round(float(np.median(ref_tol[members][seen])) * 1000.0, 3) if seen.any() else None
        row["noise_mm"] = None
        if part != Part.BACKGROUND and share_c[c] >= cfg.min_assessed_share and len(vals) >= 5:
            row["noise_mm"] = round(max(1.4826 * float(np.median(np.abs(vals - np.median(vals)))), floor_mm), 3)
        rows.append((row, members, part, share_c[c] >= cfg.min_assessed_share))
    # a cell that a finding covers keeps too few quiet vertices: its part's median noise stands in
    part_noise: dict[Part, list[float]] = {}
    for row, _, part, _ in rows:
        if row["noise_mm"] is not None:
            part_noise.setdefault(part, []).append(row["noise_mm"])
    out_rows = []
    for row, members, part, assessed in rows:
        if row["noise_mm"] is None and assessed and part in part_noise:
            row["noise_mm"] = round(float(np.median(part_noise[part])), 3)
        row["mdd_mm"] = {}
        for r in cfg.radii_mm:
            need = None
            if row["noise_mm"] is not None and row["tolerance_mm"] is not None:
                need = required_depth_mm(row["tolerance_mm"], row["noise_mm"], r, min_area_mm2, cfg)
                mdd[float(r)][members] = need
            row["mdd_mm"][f"{r:g}"] = round(need, 2) if need is not None and np.isfinite(need) else None
        out_rows.append(row)
    return out_rows, mdd


def _part_summary(reference: LabelledMesh, areas: np.ndarray, mdd: dict[float, np.ndarray],
                  cfg: DetectabilityConfig) -> dict[str, dict]:
    """Per part: its area, and per radius the share assessed to each level, the share not assessed, the median."""
    summary = {}
    for part in AIRCRAFT_PARTS:
        sel = reference.vertex_part == int(part)
        total = float(areas[sel].sum())
        if total <= 0:
            continue
        entry: dict = {"area_m2": round(total, 4)}
        for r in cfg.radii_mm:
            m = mdd[float(r)][sel]
            a = areas[sel]
            entry[f"r{r:g}mm"] = {**{f"le_{lv:g}mm": round(float(a[np.nan_to_num(m, nan=np.inf) <= lv].sum() / total), 3)
                                     for lv in cfg.levels_mm},
                                  "not_assessed": round(float(a[~np.isfinite(m)].sum() / total), 3),
                                  "median_mm": round(float(np.nanmedian(m)), 2) if np.isfinite(m).any() else None}
        summary[part.label] = entry
    return summary


def mdd_colors(mdd_mm: np.ndarray, limit_mm: float = 6.0) -> np.ndarray:
    """Vertex colours of a map: green (shallow dents detectable) through yellow to red at ``limit_mm``; grey: not
    assessed."""
    t = np.clip(np.nan_to_num(mdd_mm, nan=0.0) / limit_mm, 0, 1)
    col = np.stack([np.clip(2 * t, 0, 1), np.clip(2 - 2 * t, 0, 1), np.zeros_like(t)], 1) * 230
    col[~np.isfinite(mdd_mm)] = 110
    return col.astype(np.uint8)
