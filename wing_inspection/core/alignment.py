"""Alignment of a reconstruction to the reference's aircraft frame (:func:`align_to_reference`).

The reconstruction (model frame, maybe up to scale) is brought into the reference's frame by a similarity: a
given 4x4 transform, or the part centroids when both carry part labels (four labelled parts fix the mirror
ambiguity that a symmetric aircraft gives global feature registration), or else FPFH + RANSAC (Open3D); then
point-to-point ICP with scale and a point-to-plane ICP with a Tukey kernel (dents must not pull the fit). The
residual RMS and the inlier share are reported; an alignment that overlaps too little is an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from wing_inspection.core.geometry import signed_distance
from wing_inspection.core.mesh import LabelledMesh
from wing_inspection.core.parts import AIRCRAFT_PARTS
from wing_inspection.errors import WingInspectionError

if TYPE_CHECKING:
    from wing_inspection.core.deviation import DeviationConfig


class DeviationError(WingInspectionError):
    """The reconstruction cannot be compared with the reference."""


@dataclass
class Alignment:
    """``reference_from_model`` similarity (4x4, scale inside) and its quality."""

    transform: np.ndarray
    scale: float
    method: str
    rms_mm: float
    overlap: float

    def to_dict(self) -> dict:
        return {"method": self.method, "scale": self.scale, "rms_mm": round(self.rms_mm, 3),
                "overlap": round(self.overlap, 4), "reference_from_model": np.round(self.transform, 8).tolist()}


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> np.ndarray:
    from wing_inspection.core.geometry import umeyama

    s, R, t = umeyama(src, dst, with_scale=with_scale)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


def _part_centroids(points: np.ndarray, parts: np.ndarray) -> dict[int, np.ndarray]:
    return {int(p): points[parts == int(p)].mean(0) for p in AIRCRAFT_PARTS if (parts == int(p)).sum() >= 20}


def _fpfh_ransac(src: np.ndarray, dst: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prep(p):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return pc, f

    ps, fs = prep(src)
    pd, fd = prep(dst)
    res = reg.registration_ransac_based_on_feature_matching(
        ps, pd, fs, fd, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(True), 4,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(res.transformation)


def align_to_reference(model_points: np.ndarray, reference: LabelledMesh, cfg: DeviationConfig | None = None,
                       model_parts: np.ndarray | None = None, given: np.ndarray | None = None,
                       seed: int = 0) -> Alignment:
    """Similarity ``reference_from_model`` (see the module doc); refuses a fit that overlaps too little.
    ``cfg``: the alignment fields of a :class:`~wing_inspection.core.deviation.DeviationConfig` (default: its
    defaults)."""
    import open3d as o3d

    from wing_inspection.core.geometry import sample_surface

    if cfg is None:
        from wing_inspection.core.deviation import DeviationConfig

        cfg = DeviationConfig()

    reg = o3d.pipelines.registration
    if len(model_points) < 10:
        raise DeviationError(f"only {len(model_points)} reconstructed points to align")
    ref_pts, ref_faces = sample_surface(reference, 60000, np.random.default_rng(seed))
    ref_parts = reference.face_part[ref_faces]
    method = cfg.alignment
    if given is not None:
        T0, method = np.asarray(given, float), "given"
    elif method == "none":
        T0 = np.eye(4)
    else:
        T0 = None
        if method in ("auto", "parts") and model_parts is not None:
            cm, cr = _part_centroids(model_points, model_parts), _part_centroids(ref_pts, ref_parts)
            common = sorted(set(cm) & set(cr))
            if len(common) >= 3:
                T0, method = _similarity(np.array([cm[p] for p in common]), np.array([cr[p] for p in common]),
                                         cfg.with_scale), "parts"
            elif method == "parts":
                raise DeviationError(f"alignment by parts needs 3 labelled parts in both, got {len(common)}")
        if T0 is None:
            ext = np.linalg.norm(ref_pts.max(0) - ref_pts.min(0))
            # bring the model to the reference size first so one voxel size serves both
            mext = np.linalg.norm(np.percentile(model_points, 99, 0) - np.percentile(model_points, 1, 0))
            S = np.eye(4)
            S[:3, :3] *= ext / max(mext, 1e-12)
            T0 = _fpfh_ransac(apply(S, model_points), ref_pts, ext / 60) @ S
            method = "fpfh"
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model_points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref_pts))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    max_d = cfg.icp_max_mm / 1000.0
    T = T0
    if method != "none":
        for dist in (4 * max_d, 2 * max_d, max_d):
            T = np.asarray(reg.registration_icp(src, dst, dist, T, reg.TransformationEstimationPointToPoint(
                cfg.with_scale), reg.ICPConvergenceCriteria(max_iteration=40)).transformation)
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        # point-to-plane with a robust kernel for the last metre of accuracy (scale fixed)
        scaled = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model_points * s))
        Ts = T.copy()
        Ts[:3, :3] /= s
        Ts = np.asarray(reg.registration_icp(scaled, dst, max_d, Ts, reg.TransformationEstimationPointToPlane(
            reg.TukeyLoss(k=max_d / 3)), reg.ICPConvergenceCriteria(max_iteration=40)).transformation)
        T = Ts.copy()
        T[:3, :3] *= s
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    d = np.abs(signed_distance(apply(T, model_points), reference)[0])   # to the surface, not to its samples
    inl = d <= max_d
    overlap = float(inl.mean())
    rms = float(np.sqrt(np.mean(d[inl] ** 2)) * 1000) if inl.any() else float("inf")
    if overlap < cfg.min_overlap:
        raise DeviationError(f"the reconstruction does not overlap the reference: {100 * overlap:.0f} % of its "
                             f"points lie within {cfg.icp_max_mm:g} mm after {method} alignment + ICP "
                             f"(min_overlap {100 * cfg.min_overlap:.0f} %); wrong reference or wrong scale?")
    return Alignment(T, scale, method, rms, overlap)
