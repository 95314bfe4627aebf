"""Deviation of the reconstructed surface from a reference, and damage findings sized in mm.

1. **Alignment** (:func:`~wing_inspection.core.alignment.align_to_reference`): the reconstruction is brought
   into the reference's aircraft frame by a similarity (given, from the part centroids, or FPFH + RANSAC, then
   ICP); an alignment that overlaps too little is an error.
2. **Signed distance** of every reconstructed vertex to the reference surface (closest point, signed by
   the reference face normal: negative is into the skin).
3. **Findings**: vertices beyond ``tolerance_mm`` form connected regions over the mesh; regions of at
   least ``min_area_mm2`` become findings with part, centre (aircraft frame), extent, area, signed max
   depth and a confidence from point density, view count and the share of the region that stereo measured
   (the rest of a textureless skin is hole fills, which interpolate; with ``measured_only``, the default, a
   vertex's deviation comes from the measured points alone and a vertex without enough is not assessed).
   Regions much longer than wide (``min_compactness``) are listed apart as ``elongated``: that is how stereo
   errors lie on an aircraft. Vertices near the reference's edges and part junctions (``edge_margin_mm``) are
   not assessed, and a finding is judged against the surrounding skin (``baseline_radius_mm``: the deviation
   less its local median), as a dent gauge measures a dent, so a slow bend of the reconstruction (pose drift)
   or of the aircraft (a wing's flex) is no finding and does not size one. With a reference that has colours
   (an earlier inspection), colour residuals flag texture-only damage (``kind: paint``) the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wing_inspection.core.alignment import Alignment, DeviationError, align_to_reference, apply
from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.geometry import signed_distance
from wing_inspection.core.mesh import LabelledMesh
from wing_inspection.core.parts import Part


@dataclass(frozen=True)
class DeviationConfig:
    """Options of alignment, deviation and findings (ROS parameters of inspection_node, CLI options)."""

    tolerance_mm: float = field(default=1.2, metadata={"help": "departures beyond this are damage candidates"})
    noise_factor: float = field(default=3.0, metadata={
        "help": "... and beyond this many robust standard deviations (1.4826 MAD) of the measured deviation"})
    min_area_mm2: float = field(default=150.0, metadata={"help": "smallest finding (area beyond tolerance)"})
    min_vertices: int = field(default=12, metadata={"help": "smallest finding (mesh vertices)"})
    min_compactness: float = field(default=0.35, metadata={
        "help": "least compactness of a finding (0..1; 1 round, ~width / length); longer regions are reported as "
                "elongated deviations (0: every region is a finding)"})
    smooth_iterations: int = field(default=2, metadata={"help": "neighbour averaging of the deviation field"})
    edge_margin_mm: float = field(default=10.0, metadata={
        "help": "vertices this close (mm) to an edge of the reference or a junction of two parts are not assessed "
                "(0: off)"})
    baseline_radius_mm: float = field(default=80.0, metadata={
        "help": "findings are judged against the skin around them: each vertex's deviation less the median of its "
                "part's assessed vertices facing the same way within this radius (mm; keep it several times the "
                "largest dent radius; 0: off)"})
    baseline_passes: int = field(default=1, metadata={
        "help": "passes of the local baseline (>= 1): later passes leave candidate damage out of the median, for "
                "damage wider than half the baseline radius"})
    local_noise_radius_mm: float = field(default=80.0, metadata={
        "help": "the noise is measured within this radius (mm) of each vertex and a candidate must clear a tolerance "
                "raised by it (local_noise_rings), as well as the whole field's: skin measured worse than the rest (a "
                "marking, a wing tip, a nose cone) needs a deeper departure (0: the whole field's tolerance only)"})
    local_noise_rings: int = field(default=4, metadata={
        "help": "the local noise is the spread of the deviation less its average over this many rings of mesh "
                "neighbours (what varies from point to point; a dent's smooth shape does not); a candidate clears "
                "noise_factor times the field's noise sigma scaled by that noise over its median across the field "
                "(0: noise_factor times the deviation's own spread, departures beyond twice the tolerance left out)"})
    support_radius_mm: float = field(default=5.0, metadata={
        "help": "a vertex's deviation is the median signed distance of the dense points within this radius"})
    min_support: int = field(default=4, metadata={
        "help": "vertices with fewer dense points around them get no deviation (holes, trimmed borders)"})
    measured_confidence: float = field(default=0.3, metadata={
        "help": "dense points of lower confidence are interpolated (hole fills of textureless skin): they shape "
                "the mesh, but a vertex's deviation comes from the measured points when it has min_measured of "
                "them, and a finding's confidence scales with the share of it so measured"})
    min_measured: int = field(default=3, metadata={"help": "measured dense points a vertex needs (see above)"})
    measured_only: bool = field(default=True, metadata={
        "help": "a vertex's deviation comes from the measured dense points alone: the fills shape the mesh but "
                "are not measurements, so a vertex with fewer than min_support measured points within "
                "support_radius_mm is not assessed (see the stats' measured_vertices)"})
    icp_max_mm: float = field(default=15.0, metadata={"help": "ICP correspondence distance (reference units: mm)"})
    min_overlap: float = field(default=0.5, metadata={"help": "least share of vertices within icp_max_mm after ICP"})
    alignment: str = field(default="auto", metadata={"help": "auto (parts, else FPFH), parts, fpfh, given, none"})
    with_scale: bool = field(default=True, metadata={"help": "estimate scale (the reconstruction is up to scale)"})
    color_tolerance: float = field(default=25.0, metadata={"help": "colour residual (RGB distance) of paint damage"})


def _vertex_adjacency(mesh: LabelledMesh):
    from scipy.sparse import coo_matrix

    f = mesh.faces
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    n = len(mesh.vertices)
    return coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()


def vertex_areas(mesh: LabelledMesh) -> np.ndarray:
    a = mesh.face_areas() / 3.0
    out = np.zeros(len(mesh.vertices))
    for k in range(3):
        np.add.at(out, mesh.faces[:, k], a)
    return out


@dataclass
class DeviationResult:
    """Per-vertex signed deviation (m) of the aligned mesh and the findings."""

    mesh: LabelledMesh               # in the reference (aircraft) frame
    deviation_m: np.ndarray
    findings: list[dict]
    alignment: Alignment
    stats: dict[str, Any]
    elongated: list[dict] = field(default_factory=list)   # regions beyond tolerance too long for a finding
    flagged: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))   # vertices of every region
    tolerance_m: np.ndarray | None = None   # per vertex: the departure a candidate needs (whole field and local noise)


def find_regions(mesh: LabelledMesh, flag: np.ndarray, adjacency=None) -> list[np.ndarray]:
    """Connected components (over mesh edges) of the flagged vertices."""
    from scipy.sparse.csgraph import connected_components

    adj = adjacency if adjacency is not None else _vertex_adjacency(mesh)
    idx = np.nonzero(flag)[0]
    if len(idx) == 0:
        return []
    sub = adj[idx][:, idx]
    n, lab = connected_components(sub, directed=False)
    return [idx[lab == k] for k in range(n)]


def edge_zone(reference: LabelledMesh, points: np.ndarray, margin: float, radius: float = 0.01,
              turn_deg: float = 60.0) -> np.ndarray:
    """Which ``points`` lie within ``margin`` of an edge of ``reference`` (a vertex whose neighbours within about
    ``radius`` along the mesh, as many edge rings as its median edge length takes, hold normals turned by over
    ``turn_deg`` from its own: along the surface, so a thin wing's other skin does not count) or of a junction (a
    vertex with another part's vertex within ``radius``)."""
    from scipy.sparse import identity
    from scipy.spatial import cKDTree

    V, N, part = reference.vertices, reference.vertex_normals(), reference.vertex_part
    f = reference.faces
    edge_len = float(np.median(np.linalg.norm(V[f[:, 0]] - V[f[:, 1]], axis=1)))
    rings = int(np.clip(round(radius / max(edge_len, 1e-12)), 1, 6))
    A = (_vertex_adjacency(reference) + identity(len(V), format="csr")).tocsr()
    R = A
    for _ in range(rings - 1):
        R = (R @ A).tocsr()
    R = R.tocoo()
    low = np.ones(len(V))
    np.minimum.at(low, R.row, np.sum(N[R.row] * N[R.col], axis=1))
    edge = low < np.cos(np.radians(turn_deg))
    for p in np.unique(part):   # junctions: another part within radius
        mine = part == p
        if (~mine).any():
            d, _ = cKDTree(V[~mine]).query(V[mine], k=1, distance_upper_bound=radius)
            edge[np.nonzero(mine)[0][np.isfinite(d)]] = True
    if not edge.any():
        return np.zeros(len(points), bool)
    d, _ = cKDTree(V[edge]).query(points, k=1, distance_upper_bound=margin)
    return np.isfinite(d)


def local_baseline(mesh: LabelledMesh, dev: np.ndarray, radius: float, min_vertices: int = 30,
                   spread: bool = False) -> np.ndarray:
    """The slowly varying part of the deviation field ``dev`` (NaN: unassessed) at every vertex: on anchors a
    third of ``radius`` apart, the median of the assessed deviations of the same part within ``radius`` whose
    normals face within 60 degrees of the anchor's (a wing's other skin, the fin beside the fuselage stay apart);
    at each vertex the inverse-distance mean of the nearest such anchors (NaN where none reaches). With
    ``spread``, the robust standard deviation (1.4826 MAD) there instead of the median: the local noise."""
    from scipy.spatial import cKDTree

    V = mesh.vertices
    N = mesh.vertex_normals()
    part = mesh.vertex_part
    ok = np.isfinite(dev)
    out = np.full(len(V), np.nan)
    if ok.sum() < min_vertices:
        return out
    idx_ok = np.nonzero(ok)[0]
    keys = np.c_[np.floor(V[ok] / (radius / 3.0)).astype(np.int64), part[ok],
                 np.round(N[ok] * 1.5).astype(np.int64)]   # anchors: one per cell, part and facing
    _, first = np.unique(keys, axis=0, return_index=True)
    anchors = idx_ok[first]
    aval = np.full(len(anchors), np.nan)
    for k, (a, nb) in enumerate(zip(anchors, cKDTree(V[ok]).query_ball_point(V[anchors], radius))):
        j = idx_ok[np.asarray(nb, int)]
        j = j[(part[j] == part[a]) & (N[j] @ N[a] > 0.5)]
        if len(j) >= min_vertices:
            med = np.median(dev[j])
            aval[k] = 1.4826 * np.median(np.abs(dev[j] - med)) if spread else med
    good = np.isfinite(aval)
    anchors, aval = anchors[good], aval[good]
    if not len(anchors):
        return out
    dist, nn = cKDTree(V[anchors]).query(V, k=min(8, len(anchors)), distance_upper_bound=1.5 * radius)
    if dist.ndim == 1:
        dist, nn = dist[:, None], nn[:, None]
    nn = np.minimum(nn, len(anchors) - 1)
    same = (np.isfinite(dist) & (part[anchors][nn] == part[:, None])
            & (np.einsum("nkj,nj->nk", N[anchors][nn], N) > 0.5))
    w = np.where(same, 1.0 / np.maximum(dist, 1e-3 * radius), 0.0)
    wsum = w.sum(1)
    out[wsum > 0] = (w * aval[nn]).sum(1)[wsum > 0] / wsum[wsum > 0]
    return out


def _tolerance(dev: np.ndarray, cfg: DeviationConfig) -> tuple[float, float]:
    """(noise sigma, effective tolerance) in metres of a deviation field: 1.4826 MAD of its assessed values."""
    fin = dev[np.isfinite(dev)]
    sigma = 1.4826 * float(np.median(np.abs(fin - np.median(fin)))) if len(fin) else 0.0
    return sigma, max(cfg.tolerance_mm / 1000.0, cfg.noise_factor * sigma)


def _relative_noise(mesh: LabelledMesh, dev: np.ndarray, adj, cfg: DeviationConfig) -> np.ndarray:
    """Per vertex (>= 1): the point-to-point noise of ``dev`` within ``local_noise_radius_mm`` (1.4826 MAD of the
    deviation less its average over ``local_noise_rings`` rings of neighbours) over the median of that noise
    across the field. A dent is smooth on the scale of a few rings, so it barely raises its own noise."""
    rough = dev - _smooth_field(dev, adj, cfg.local_noise_rings)
    local = local_baseline(mesh, rough, cfg.local_noise_radius_mm / 1000.0, spread=True)
    typical = np.nanmedian(local) if np.isfinite(local).any() else np.nan
    if not np.isfinite(typical) or typical <= 0:
        return np.ones(len(dev))
    return np.maximum(np.nan_to_num(local / typical, nan=1.0), 1.0)


def _robust_baseline(mesh: LabelledMesh, dev: np.ndarray, cfg: DeviationConfig) -> np.ndarray:
    """:func:`local_baseline` over ``cfg.baseline_passes`` passes, each leaving out the vertices beyond half the
    tolerance from the previous one: the damage itself no longer lifts the median it is judged against, while the
    noise, cut on both sides alike, leaves the median where it was."""
    radius = cfg.baseline_radius_mm / 1000.0
    base = local_baseline(mesh, dev, radius)
    for _ in range(max(cfg.baseline_passes, 1) - 1):
        resid = dev - np.where(np.isfinite(base), base, 0.0)
        _, tol = _tolerance(resid, cfg)
        keep = np.abs(np.nan_to_num(resid, nan=np.inf)) <= 0.5 * tol
        nxt = local_baseline(mesh, np.where(keep, dev, np.nan), radius)
        base = np.where(np.isfinite(nxt), nxt, base)   # where the candidates leave too few, the last pass
    return base


def _compactness(mesh: LabelledMesh, region: np.ndarray, areas: np.ndarray, center: np.ndarray,
                 adjacency=None) -> float:
    """How round a region is *on the surface*: ``0.9 A / (pi r90^2)``, with ``r90`` the geodesic radius (along
    mesh edges, from the vertex nearest the centre) that holds 90 % of its area ``A``. 1 for a disc, about
    1.4 width / length for a strip; a dent wrapped over a leading edge stays round, as it should."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    if len(region) < 3:
        return 1.0
    adj = adjacency if adjacency is not None else _vertex_adjacency(mesh)
    sub = adj[region][:, region].tocoo()
    V = mesh.vertices[region]
    w = np.linalg.norm(V[sub.row] - V[sub.col], axis=1)
    graph = csr_matrix((np.maximum(w, 1e-12), (sub.row, sub.col)), shape=(len(region), len(region)))
    src = int(np.argmin(np.linalg.norm(V - center, axis=1)))
    d = dijkstra(graph, directed=False, indices=src)   # a region is one connected component: all finite
    order = np.argsort(d)
    cum = np.cumsum(areas[region][order])
    r90 = float(d[order][np.searchsorted(cum, 0.9 * cum[-1])])
    return float(min(1.0, 0.9 * cum[-1] / (np.pi * r90 ** 2))) if r90 > 0 else 1.0


def _finding(mesh: LabelledMesh, region: np.ndarray, dev: np.ndarray, areas: np.ndarray, kind: str,
             support: np.ndarray | None, views: np.ndarray | None, measured: np.ndarray | None = None,
             adjacency=None) -> dict:
    pts = mesh.vertices[region]
    w = np.abs(dev[region]) * areas[region]
    center = (pts * w[:, None]).sum(0) / max(w.sum(), 1e-18)
    c = pts - pts.mean(0)
    if len(pts) >= 3:
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        proj = c @ vt[:2].T
        extent = float(np.max(proj.max(0) - proj.min(0)))
        # width / length from the second moments of the area in the region's plane (1: round)
        wa = areas[region] / max(float(areas[region].sum()), 1e-18)
        ev = np.linalg.eigvalsh((proj * wa[:, None]).T @ proj)
        in_plane = float(np.sqrt(max(ev[0], 0.0) / ev[1])) if ev[1] > 0 else 1.0
    else:
        extent, in_plane = 0.0, 1.0
    # each measure only underestimates roundness: the projection squashes a dent wrapped over a leading edge, a
    # ragged outline stretches the geodesic radius; a region is elongated when it is so by both
    compact = max(in_plane, _compactness(mesh, region, areas, center, adjacency))
    k = int(np.argmax(np.abs(dev[region])))
    parts = mesh.vertex_part[region] if kind != "paint" else mesh.vertex_part[region]
    part = Part(int(np.bincount(parts, minlength=5)[1:].argmax() + 1)) if parts.any() else Part.BACKGROUND
    dens = float(np.clip(np.median(support[region]) / 4.0, 0, 1)) if support is not None else 0.5
    vc = float(np.clip(np.median(views[region]) / 5.0, 0, 1)) if views is not None else 0.5
    # the share of the region measured by stereo (the rest rests on hole fills of textureless skin)
    meas = float(np.mean(measured[region])) if measured is not None else 1.0
    area = float(areas[region].sum())
    return {"part": part.label, "center_m": [round(float(v), 5) for v in center],
            "depth_mm": round(float(dev[region][k]) * 1000, 3) if kind != "paint" else 0.0,
            "area_mm2": round(area * 1e6, 1), "extent_mm": round(extent * 1000, 2),
            "compactness": round(compact, 3),
            "confidence": round(float(np.sqrt(dens * vc) * meas), 3), "measured_share": round(meas, 3), "kind": kind,
            "vertices": int(len(region))}


def _vertex_deviation(V: np.ndarray, reference: LabelledMesh, cfg: DeviationConfig, al: Alignment,
                      cloud: LabelledCloud | None):
    """Per vertex of the aligned mesh ``V``: the signed deviation (m, NaN: not assessed), the dense points
    around it (None without a cloud), the views of the nearest point, and whether stereo measured it (not only
    hole fills). With a cloud the deviation is the median signed distance of its measured points around the
    vertex, so Poisson's interpolation over holes and single outliers never make a finding."""
    import warnings

    from scipy.spatial import cKDTree

    support = views = None
    measured = np.ones(len(V), bool)
    if cloud is not None and len(cloud) and cfg.measured_only and cloud.confidence is not None:
        cloud = cloud.select(cloud.confidence >= cfg.measured_confidence)
        if not len(cloud):
            raise DeviationError("the dense cloud holds no measured point (only fills): nothing to assess")
    if cloud is None or not len(cloud):
        return signed_distance(V, reference)[0], support, views, measured
    cp = apply(al.transform, cloud.points)
    sd, _ = signed_distance(cp, reference)
    dist, nn = cKDTree(cp).query(V, k=48, distance_upper_bound=cfg.support_radius_mm / 1000.0)
    ok = np.isfinite(dist)
    vals = np.where(ok, sd[np.minimum(nn, len(sd) - 1)], np.nan)
    support = ok.sum(1).astype(float)
    with warnings.catch_warnings():  # all-NaN rows: vertices without support
        warnings.simplefilter("ignore", RuntimeWarning)
        dev = np.nanmedian(vals, axis=1)
        dev[support < cfg.min_support] = np.nan
        if cloud.confidence is not None:
            meas = ok & (cloud.confidence[np.minimum(nn, len(sd) - 1)] >= cfg.measured_confidence)
            # min_support holds for every vertex: a few measured points at a trimmed border are no support
            measured = (meas.sum(1) >= cfg.min_measured) & (support >= cfg.min_support)
            dev[measured] = np.nanmedian(np.where(meas, vals, np.nan)[measured], axis=1)
    if cloud.views is not None:
        views = cloud.views[np.minimum(nn[:, 0], len(cp) - 1)].astype(float)
    return dev, support, views, measured


def _smooth_field(dev: np.ndarray, adj, iterations: int) -> np.ndarray:
    """``iterations`` rounds of averaging each assessed vertex with its assessed neighbours."""
    for _ in range(iterations):
        fin = np.isfinite(dev)
        num = adj @ np.where(fin, dev, 0) + np.where(fin, dev, 0)
        cnt = adj @ fin.astype(float) + fin
        dev = np.where(fin, num / np.maximum(cnt, 1), np.nan)
    return dev


def _departures(aligned: LabelledMesh, dev: np.ndarray, tol: np.ndarray, cfg: DeviationConfig, areas, support, views,
                measured, adj) -> tuple[list[dict], list[dict], np.ndarray]:
    """Dents and bumps beyond ``tol`` (per vertex): (compact ones, the findings; elongated ones; the vertices of
    both)."""
    findings, elongated, flagged = [], [], []
    for sign, kind in ((-1, "dent"), (1, "bump")):
        signed = np.nan_to_num(sign * dev, nan=0.0)
        # hysteresis: regions grow over everything beyond half the tolerance, and count when their core
        # (beyond the tolerance) is big enough; one damage stays one finding instead of fragments
        for region in find_regions(aligned, signed > 0.5 * tol, adj):
            core = region[signed[region] > tol[region]]
            if len(core) < cfg.min_vertices or areas[core].sum() * 1e6 < cfg.min_area_mm2:
                continue
            f = _finding(aligned, region, dev, areas, kind, support, views, measured, adj)
            (findings if f["compactness"] >= cfg.min_compactness else elongated).append(f)
            flagged.append(region)
    return findings, elongated, (np.concatenate(flagged) if flagged else np.zeros(0, np.int64))


def _paint_findings(aligned: LabelledMesh, mesh: LabelledMesh, reference: LabelledMesh, cfg: DeviationConfig, areas,
                    support, views, adj) -> list[dict]:
    """Regions whose colour departs from the reference's by more than ``color_tolerance``."""
    from scipy.spatial import cKDTree

    _, nn = cKDTree(reference.vertices).query(aligned.vertices, k=1)
    res = np.linalg.norm(mesh.vertex_colors.astype(float) - reference.vertex_colors[nn].astype(float), axis=1)
    return [_finding(aligned, region, res / 1000.0, areas, "paint", support, views, adjacency=adj)
            for region in find_regions(aligned, res > cfg.color_tolerance, adj)
            if len(region) >= cfg.min_vertices and areas[region].sum() * 1e6 >= cfg.min_area_mm2]


def compare_to_reference(mesh: LabelledMesh, reference: LabelledMesh, cfg: DeviationConfig = DeviationConfig(),
                         cloud: LabelledCloud | None = None, given: np.ndarray | None = None) -> DeviationResult:
    """Align ``mesh`` (and ``cloud``) to ``reference``, signed deviation per vertex, findings (module doc)."""
    if len(mesh.vertices) == 0:
        raise DeviationError("the reconstructed mesh is empty")
    if len(reference.faces) == 0:
        raise DeviationError("the reference mesh has no faces")
    al = align_to_reference(mesh.vertices, reference, cfg, mesh.vertex_part, given)
    V = apply(al.transform, mesh.vertices)
    aligned = LabelledMesh(V, mesh.faces, mesh.face_part, mesh.vertex_colors)
    adj = _vertex_adjacency(aligned)
    areas = vertex_areas(aligned)
    dev, support, views, measured = _vertex_deviation(V, reference, cfg, al, cloud)
    dev = _smooth_field(dev, adj, cfg.smooth_iterations)
    edge_share = 0.0
    if cfg.edge_margin_mm > 0:
        near_edge = edge_zone(reference, V, cfg.edge_margin_mm / 1000.0)
        edge_share = float(np.mean(near_edge))
        dev = np.where(near_edge, np.nan, dev)
    baseline_abs = None
    if cfg.baseline_radius_mm > 0:
        base = _robust_baseline(aligned, dev, cfg)
        have = np.isfinite(base)
        baseline_abs = np.abs(base[have & np.isfinite(dev)]) * 1000
        dev = np.where(have, dev - np.where(have, base, 0.0), dev)
    sigma, tol = _tolerance(dev, cfg)
    tol_v = np.full(len(V), tol)
    if cfg.local_noise_radius_mm > 0 and cfg.local_noise_rings > 0:
        tol_v = np.maximum(tol_v, cfg.noise_factor * sigma * _relative_noise(aligned, dev, adj, cfg))
    elif cfg.local_noise_radius_mm > 0:
        # the noise around a vertex, departures beyond twice the tolerance left out (damage is not noise)
        quiet = np.where(np.abs(np.nan_to_num(dev, nan=np.inf)) <= 2 * tol, dev, np.nan)
        local = local_baseline(aligned, quiet, cfg.local_noise_radius_mm / 1000.0, spread=True)
        tol_v = np.maximum(tol_v, cfg.noise_factor * np.nan_to_num(local, nan=0.0))
    findings, elongated, flagged = _departures(aligned, dev, tol_v, cfg, areas, support, views, measured, adj)
    if reference.vertex_colors is not None and mesh.vertex_colors is not None:
        findings += _paint_findings(aligned, mesh, reference, cfg, areas, support, views, adj)
    findings.sort(key=lambda f: -abs(f["depth_mm"]))
    absd = np.abs(dev[np.isfinite(dev)]) * 1000
    if len(absd) == 0:
        raise DeviationError("no mesh vertex has enough dense points around it to measure a deviation")
    stats = {"vertices": int(len(V)), "measured_vertices": int(len(absd)), "median_abs_mm": float(np.median(absd)),
             "p90_abs_mm": float(np.percentile(absd, 90)),
             "p99_abs_mm": float(np.percentile(absd, 99)), "beyond_tolerance": float(np.mean(absd > cfg.tolerance_mm)),
             "tolerance_mm": cfg.tolerance_mm, "noise_sigma_mm": sigma * 1000, "effective_tolerance_mm": tol * 1000,
             "elongated_regions": len(elongated), "min_compactness": cfg.min_compactness,
             "edge_margin_mm": cfg.edge_margin_mm, "edge_zone_share": edge_share}
    if baseline_abs is not None and len(baseline_abs):
        stats.update({"baseline_radius_mm": cfg.baseline_radius_mm,
                      "baseline_median_abs_mm": float(np.median(baseline_abs)),
                      "baseline_p90_abs_mm": float(np.percentile(baseline_abs, 90))})
    elongated.sort(key=lambda f: -abs(f["depth_mm"]))
    stats["local_tolerance_median_mm"] = float(np.median(tol_v[np.isfinite(dev)]) * 1000) if np.isfinite(dev).any() else None
    return DeviationResult(aligned, dev, findings, al, stats, elongated, flagged, tol_v)
