"""Module 6: screened Poisson surface from the dense cloud, trimmed, labelled by part, coloured.

Open3D's screened Poisson reconstruction closes every surface, so the drones' one-sided view of a wing
(top skin only) would grow a balloon underneath. Two trims remove it: vertices of low Poisson density
(the ``density_quantile`` lowest) and vertices farther than ``max_gap_voxels`` fusion voxels from any
dense point. Each vertex takes the colour and part label of its nearest dense points; a face takes the
majority part of its vertices, so per-part meshes are selections of one labelled mesh.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.mesh import LabelledMesh, write_ply
from wing_inspection.core.parts import AIRCRAFT_PARTS
from wing_inspection.errors import WingInspectionError


class SurfaceError(WingInspectionError):
    """The dense cloud cannot be meshed."""


@dataclass(frozen=True)
class MeshConfig:
    """Options of the meshing stage (ROS parameters of inspection_node, CLI options)."""

    poisson_depth: int = field(default=9, metadata={"help": "octree depth of screened Poisson (detail vs noise)"})
    poisson_scale: float = field(default=1.1, metadata={"help": "Poisson bounding-box scale"})
    density_quantile: float = field(default=0.03, metadata={"help": "trim vertices of the lowest Poisson density"})
    max_gap_voxels: float = field(default=4.0, metadata={
        "help": "trim vertices farther than this many fusion voxels from the dense cloud (no balloons)"})
    min_points: int = field(default=500, metadata={"help": "refuse to mesh a cloud with fewer points"})
    normal_neighbors: int = field(default=20, metadata={"help": "neighbours for normals when the cloud has none"})


def cloud_spacing(points: np.ndarray, k: int = 6) -> float:
    """Median distance to the ``k``-th neighbour / sqrt(k): the cloud's point spacing."""
    from scipy.spatial import cKDTree

    sample = points if len(points) <= 20000 else points[np.random.default_rng(0).choice(len(points), 20000, False)]
    d, _ = cKDTree(points).query(sample, k=k + 1)
    return float(np.median(d[:, -1]) / np.sqrt(k / 2))


def poisson_mesh(cloud: LabelledCloud, cfg: MeshConfig = MeshConfig()) -> tuple[LabelledMesh, dict]:
    """Trimmed, labelled, coloured Poisson mesh of ``cloud`` and its statistics."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    if len(cloud) < cfg.min_points:
        raise SurfaceError(f"dense cloud has {len(cloud)} points; meshing needs at least {cfg.min_points} "
                           "(min_points): check the dense stage's log for skipped views")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    if cloud.normals is not None and np.isfinite(cloud.normals).all() and \
            np.median(np.linalg.norm(cloud.normals, axis=1)) > 0.5:
        pcd.normals = o3d.utility.Vector3dVector(cloud.normals)
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_neighbors))
        pcd.orient_normals_consistent_tangent_plane(cfg.normal_neighbors)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            # one thread: the multi-threaded solve differs run to run (a face or two, enough to move findings on a
            # curved panel); single-threaded it is the same mesh every time, at the same speed on 2 cores (7 s)
            pcd, depth=cfg.poisson_depth, scale=cfg.poisson_scale, linear_fit=False, n_threads=1)
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    dens = np.asarray(dens)
    if len(F) == 0:
        raise SurfaceError("Poisson reconstruction returned no triangles")
    spacing = cloud_spacing(cloud.points)
    tree = cKDTree(cloud.points)
    gap, nn = tree.query(V, k=1)
    keep_v = (dens >= np.quantile(dens, cfg.density_quantile)) & (gap <= cfg.max_gap_voxels * spacing)
    keep_f = keep_v[F].all(axis=1)
    used = np.unique(F[keep_f])
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(len(used))
    V2, F2 = V[used], remap[F[keep_f]]
    # colour and part from the nearest dense points (3 neighbours: majority part, mean colour)
    _, nn3 = tree.query(V2, k=3)
    vpart = np.zeros(len(V2), np.uint8)
    if cloud.parts is not None:
        votes = np.zeros((len(V2), 256), np.int32)
        for j in range(3):
            np.add.at(votes, (np.arange(len(V2)), cloud.parts[nn3[:, j]].astype(np.int64)), 1)
        vpart = votes.argmax(1).astype(np.uint8)
    colors = cloud.colors[nn3].mean(axis=1).round().astype(np.uint8) if cloud.colors is not None else None
    fvotes = np.zeros((len(F2), 256), np.int32)
    for j in range(3):
        np.add.at(fvotes, (np.arange(len(F2)), vpart[F2[:, j]].astype(np.int64)), 1)
    face_part = fvotes.argmax(1).astype(np.uint8)
    out = LabelledMesh(V2, F2, face_part, colors)
    stats = {"vertices": int(len(V2)), "faces": int(len(F2)), "poisson_vertices": int(len(V)),
             "trimmed_share": round(1 - len(F2) / max(len(F), 1), 4), "spacing_m": spacing,
             "area_m2": float(out.face_areas().sum()),
             "faces_per_part": {p.label: int((face_part == int(p)).sum()) for p in AIRCRAFT_PARTS}}
    return out, stats


def per_part_meshes(mesh: LabelledMesh) -> dict[str, LabelledMesh]:
    """One mesh per aircraft part present (faces of that label)."""
    return {p.label: mesh.select(mesh.face_part == int(p)) for p in AIRCRAFT_PARTS
            if (mesh.face_part == int(p)).any()}


def write_gltf(path: str | Path, mesh: LabelledMesh) -> Path:
    """glTF binary (.glb) or text (.gltf) with vertex colours, through Open3D."""
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = mesh.to_open3d()
    m.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), m, write_vertex_colors=True):
        raise SurfaceError(f"Open3D could not write {path}")
    return path


def write_meshes(mesh: LabelledMesh, out_dir: str | Path) -> dict[str, Path]:
    """``mesh.ply`` (labelled), ``mesh.glb`` and ``parts/<part>.ply``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {"ply": out / "mesh.ply", "glb": out / "mesh.glb"}
    write_ply(written["ply"], mesh)
    write_gltf(written["glb"], mesh)
    for name, part in per_part_meshes(mesh).items():
        written[name] = out / "parts" / f"{name}.ply"
        write_ply(written[name], part)
    return written
