"""Graders against ground truth, used by the demo, tests and benchmarks: poses, point clouds, masks, findings.

The pipeline never imports this module; the geometry it shares lives in :mod:`wing_inspection.core.geometry`."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from wing_inspection.core.geometry import (  # noqa: F401  (graders' geometry, named here too)
    camera_center,
    closest_face,
    distance_to_mesh,
    pose_in_frame,
    robust_similarity,
    rotation_angle_deg,
    sample_surface,
    umeyama,
)
from wing_inspection.core.mesh import LabelledMesh
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part


@dataclass
class PoseErrors:
    """Estimated poses against truth after a similarity alignment of the camera centres."""

    registered: int
    total: int
    scale: float
    center_median_m: float
    center_max_m: float
    rotation_median_deg: float
    rotation_max_deg: float
    center_median_frac: float  # of the scene span

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_poses(estimated: Mapping[str, np.ndarray], truth: Mapping[str, np.ndarray], span_m: float,
                   with_scale: bool = True) -> PoseErrors:
    """``estimated``/``truth``: image id -> 4x4 ``cam_from_world``. Unregistered images count in ``total`` only."""
    ids = sorted(set(estimated) & set(truth))
    if len(ids) < 3:
        return PoseErrors(len(ids), len(truth), float("nan"), float("inf"), float("inf"), float("inf"),
                          float("inf"), float("inf"))
    ce = np.array([camera_center(estimated[i]) for i in ids])
    ct = np.array([camera_center(truth[i]) for i in ids])
    s, R, t = umeyama(ce, ct, with_scale)
    err = np.linalg.norm((s * (R @ ce.T)).T + t - ct, axis=1)
    rot = [rotation_angle_deg(np.asarray(estimated[i])[:3, :3] @ R.T @ np.asarray(truth[i])[:3, :3].T) for i in ids]
    return PoseErrors(len(ids), len(truth), s, float(np.median(err)), float(err.max()), float(np.median(rot)),
                      float(np.max(rot)), float(np.median(err)) / span_m)



@dataclass
class CloudErrors:
    """Accuracy (cloud -> truth) and completeness (truth -> cloud) of a point cloud."""

    n_points: int
    accuracy_median_m: float
    accuracy_p90_m: float
    completeness: float
    threshold_m: float

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_cloud(points: np.ndarray, truth: LabelledMesh, threshold_m: float, *,
                   truth_samples: np.ndarray | None = None, n_samples: int = 100_000,
                   rng: np.random.Generator | None = None) -> CloudErrors:
    """Median / 90th percentile distance of ``points`` to ``truth``; share of truth samples within ``threshold_m``.

    ``truth_samples`` restricts completeness to a region (e.g. the surface seen by >= 3 views).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, float).reshape(-1, 3)
    if len(points) == 0:
        return CloudErrors(0, float("inf"), float("inf"), 0.0, threshold_m)
    d = distance_to_mesh(points, truth)
    if truth_samples is None:
        truth_samples, _ = sample_surface(truth, n_samples, rng or np.random.default_rng(0))
    nn, _ = cKDTree(points).query(truth_samples, k=1, distance_upper_bound=threshold_m)
    return CloudErrors(len(points), float(np.median(d)), float(np.percentile(d, 90)),
                       float(np.mean(np.isfinite(nn))), threshold_m)


def mask_iou(pred: np.ndarray | Iterable[np.ndarray], truth: np.ndarray | Iterable[np.ndarray]) -> dict[str, float]:
    """IoU per part over one or many label masks, plus ``mean`` over the parts present in the truth."""
    preds = [pred] if isinstance(pred, np.ndarray) else list(pred)
    truths = [truth] if isinstance(truth, np.ndarray) else list(truth)
    inter = {p: 0 for p in AIRCRAFT_PARTS}
    union = {p: 0 for p in AIRCRAFT_PARTS}
    for a, b in zip(preds, truths, strict=True):
        if a.shape != b.shape:
            raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
        for p in AIRCRAFT_PARTS:
            pa, pb = a == int(p), b == int(p)
            inter[p] += int(np.count_nonzero(pa & pb))
            union[p] += int(np.count_nonzero(pa | pb))
    out = {p.label: inter[p] / union[p] for p in AIRCRAFT_PARTS if union[p]}
    out["mean"] = float(np.mean(list(out.values()))) if out else float("nan")
    return out


@dataclass
class FindingMatch:
    """Findings against the truth damage list."""

    matched: list[tuple[int, int]]          # (finding index, damage id)
    missed: list[int]                       # damage ids
    false: list[int]                        # finding indices
    position_errors_m: list[float]
    depth_errors_mm: list[float]

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_findings(findings: list[Mapping], damages: list[Mapping], match_radius_m: float,
                      kinds: Iterable[str] = ("dent", "bump")) -> FindingMatch:
    """Greedy nearest matching of findings (``center_m``, ``depth_mm``) to damages of ``kinds``.

    A damage is matched by the closest unmatched finding within ``match_radius_m`` (plus its radius).
    Depth error compares ``depth_mm`` with the truth's signed ``depth_m``.
    """
    wanted = [d for d in damages if d["kind"] in set(kinds)]
    pairs = []
    for fi, f in enumerate(findings):
        for d in wanted:
            dist = float(np.linalg.norm(np.asarray(f["center_m"]) - np.asarray(d["center_m"])))
            if dist <= match_radius_m + d.get("radius_m", 0.0):
                pairs.append((dist, fi, d["id"]))
    pairs.sort()
    used_f, used_d, matched, pos, depth = set(), set(), [], [], []
    by_id = {d["id"]: d for d in wanted}
    for dist, fi, did in pairs:
        if fi in used_f or did in used_d:
            continue
        used_f.add(fi)
        used_d.add(did)
        matched.append((fi, did))
        pos.append(dist)
        if "depth_mm" in findings[fi]:
            depth.append(float(findings[fi]["depth_mm"]) - 1000.0 * float(by_id[did]["depth_m"]))
    return FindingMatch(matched, [d["id"] for d in wanted if d["id"] not in used_d],
                        [i for i in range(len(findings)) if i not in used_f], pos, depth)


def correspondence_errors(kp0: np.ndarray, kp1: np.ndarray, indices: np.ndarray, cam0, T0: np.ndarray,
                          depth0: np.ndarray, cam1, T1: np.ndarray, depth1: np.ndarray | None = None,
                          edge_rel: float = 0.02, occlusion_rel: float = 0.01) -> np.ndarray:
    """Pixel error ``[M]`` of matches against the truth: keypoint 0 lifted with its true depth (z, m) and
    pose, reprojected into image 1 with the true camera.

    NaN marks matches the truth cannot judge: no depth at keypoint 0, a depth discontinuity within
    2 px of it (silhouettes and object edges, where the 3D point is not fixed to one surface), or, with
    ``depth1``, a point hidden in image 1.
    """
    import cv2

    p0 = kp0[indices[:, 0]].astype(np.float64)
    p1 = kp1[indices[:, 1]].astype(np.float64)
    h, w = depth0.shape
    u = np.clip(np.round(p0[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(p0[:, 1]).astype(int), 0, h - 1)
    # inverse depth is linear across the image of a plane: interpolate it at the sub-pixel keypoint
    x0 = np.clip(np.floor(p0[:, 0]).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(p0[:, 1]).astype(int), 0, h - 2)
    fx = np.clip(p0[:, 0] - x0, 0, 1)
    fy = np.clip(p0[:, 1] - y0, 0, 1)
    with np.errstate(divide="ignore"):
        inv = np.where(depth0 > 0, 1.0 / depth0.astype(np.float64), 0.0)
    inv_z = ((1 - fy) * ((1 - fx) * inv[y0, x0] + fx * inv[y0, x0 + 1])
             + fy * ((1 - fx) * inv[y0 + 1, x0] + fx * inv[y0 + 1, x0 + 1]))
    with np.errstate(divide="ignore"):
        z = np.where(inv_z > 0, 1.0 / np.maximum(inv_z, 1e-12), 0.0)
    pad = np.pad(depth0, 2, mode="edge")
    nb = np.stack([pad[v + 2 + dy, u + 2 + dx] for dy in range(-2, 3) for dx in range(-2, 3)], 1)
    edge = (nb.min(1) <= 0) | (nb.max(1) - nb.min(1) > edge_rel * np.maximum(z, 1e-9))
    xy = cv2.undistortPoints(p0.reshape(-1, 1, 2), cam0.K, cam0.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
    X0 = np.concatenate([xy, np.ones((len(xy), 1))], 1) * z[:, None]
    Xw = (X0 - T0[:3, 3]) @ T0[:3, :3]
    X1 = Xw @ T1[:3, :3].T + T1[:3, 3]
    proj = cam1.project(X1)
    err = np.linalg.norm(proj - p1, axis=1)
    bad = (z <= 0) | edge | ~np.isfinite(err)
    if depth1 is not None:
        h1, w1 = depth1.shape
        ok = np.isfinite(proj).all(1)
        ui = np.clip(np.round(np.nan_to_num(proj[:, 0])).astype(int), 0, w1 - 1)
        vi = np.clip(np.round(np.nan_to_num(proj[:, 1])).astype(int), 0, h1 - 1)
        inside = ok & (proj[:, 0] >= 0) & (proj[:, 0] < w1) & (proj[:, 1] >= 0) & (proj[:, 1] < h1)
        seen = inside & (np.abs(depth1[vi, ui] - X1[:, 2]) < occlusion_rel * np.maximum(X1[:, 2], 1e-9))
        bad |= ~seen
    err[bad] = np.nan
    return err


def part_label_agreement(points: np.ndarray, labels: np.ndarray, truth: LabelledMesh) -> float:
    """Share of points whose label equals the part of the nearest truth face."""
    faces = closest_face(points, truth)
    return float(np.mean(truth.face_part[faces] == np.asarray(labels)))


__all__ = ["Part", "umeyama", "evaluate_poses", "evaluate_cloud", "mask_iou", "evaluate_findings",
           "sample_surface", "distance_to_mesh", "part_label_agreement", "camera_center"]


def views_seeing(points: np.ndarray, cameras: Iterable, cam_from_world: Iterable[np.ndarray],
                 depth_maps: Iterable[np.ndarray], rel_tol: float = 0.01, normals: np.ndarray | None = None,
                 max_incidence_deg: float = 90.0) -> np.ndarray:
    """``[N]`` number of views in which each point is visible (projects inside and matches the truth depth).

    With ``normals`` ``[N x 3]`` (outward), a view counts only where the point faces it and its ray meets the
    surface within ``max_incidence_deg`` of the normal. Without them, the depth test alone cannot tell a thin
    part's far skin from its near one: the underside of a wing lies within ``rel_tol`` of its top (15 mm at
    1.5 m), so every view of the top would count it (on the demo flight 13 % of the "seen" surface faced no view).
    A skin seen edge-on fills a pixel or two that no stereo method measures: ``max_incidence_deg`` < 90 drops it.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    count = np.zeros(len(points), np.int32)
    if normals is not None:
        normals = np.asarray(normals, float).reshape(-1, 3)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        min_cos = np.cos(np.radians(max_incidence_deg))
    for cam, T, depth in zip(cameras, cam_from_world, depth_maps, strict=True):
        T = np.asarray(T, float)
        pc = points @ T[:3, :3].T + T[:3, 3]
        uv = cam.project(pc)
        ok = np.all(np.isfinite(uv), 1)
        ui = np.round(np.nan_to_num(uv[:, 0], nan=-1)).astype(np.int64)
        vi = np.round(np.nan_to_num(uv[:, 1], nan=-1)).astype(np.int64)
        ok &= (ui >= 0) & (ui < depth.shape[1]) & (vi >= 0) & (vi < depth.shape[0])
        dz = np.full(len(points), np.inf)
        dz[ok] = np.abs(depth[vi[ok], ui[ok]] - pc[ok, 2])
        vis = ok & (dz < rel_tol * np.maximum(pc[:, 2], 1e-9))
        if normals is not None:
            ray = (-T[:3, :3].T @ T[:3, 3]) - points
            cos = np.sum(ray * normals, 1) / np.maximum(np.linalg.norm(ray, axis=1), 1e-12)
            vis &= (cos > 0) & (cos >= min_cos - 1e-12)
        count += vis
    return count


def grade_against_map(findings: list[Mapping], damages: list[Mapping], dmap, reference, match_radius_m: float) -> list[dict]:
    """Per geometric damage of the truth: its depth and radius, the detectability map's value at its place (for
    the nearest stated radius, the skin facing its way; None: not assessed), whether a finding matched it, and
    whether the map said it should (``expected``: deeper than the map's value)."""
    fm = evaluate_findings(findings, damages, match_radius_m)
    found = {did: findings[fi] for fi, did in fm.matched}
    rows = []
    for d in damages:
        if d["kind"] not in ("dent", "bump"):
            continue
        depth_mm = abs(1000.0 * float(d["depth_m"]))
        value = dmap.at(np.asarray(d["center_m"], float), reference, 1000.0 * float(d["radius_m"]),
                        np.asarray(d["normal"], float))
        rows.append({"id": d["id"], "kind": d["kind"], "part": d["part"], "depth_mm": round(depth_mm, 2),
                     "radius_mm": round(1000.0 * float(d["radius_m"]), 1),
                     "map_mm": None if value is None else round(value, 2), "found": d["id"] in found,
                     "finding_depth_mm": abs(float(found[d["id"]]["depth_mm"])) if d["id"] in found else None,
                     "expected": value is not None and depth_mm > value})
    return rows
