"""Shared geometry: similarities between point sets (Umeyama, robust refits), camera centres and poses in a
mapped frame, rotation angles, and points against a mesh (surface samples, distances, nearest faces)."""

from __future__ import annotations

import numpy as np

from wing_inspection.core.mesh import LabelledMesh


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``dst ~ s * R @ src + t`` minimising squared error (Umeyama 1991); src, dst ``[N x 3]``."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if len(src) < 3:
        raise ValueError(f"need at least 3 point pairs for a similarity, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """Centre of a camera in the world frame (m)."""
    T = np.asarray(cam_from_world, float)
    return -T[:3, :3].T @ T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def robust_similarity(src: np.ndarray, dst: np.ndarray, min_inlier: float = 0.0,
                      rounds: int = 3) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`umeyama` refitted without the pairs beyond ``max(3 x median residual, min_inlier)`` (points that
    really moved, not just with the frame); stops when the inliers settle or fewer than 3 remain."""
    keep = np.ones(len(src), bool)
    sim = umeyama(src, dst)
    for _ in range(rounds):
        sim = umeyama(src[keep], dst[keep])
        res = np.linalg.norm(dst - (sim[0] * src @ sim[1].T + sim[2]), axis=1)
        nxt = res <= max(3 * float(np.median(res)), min_inlier)
        if nxt.sum() < 3 or np.array_equal(nxt, keep):
            break
        keep = nxt
    return sim


def pose_in_frame(cam_from_world: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The same camera once the world is mapped by ``x' = s R x + t`` (lengths, and so translations, scale by s)."""
    T = np.asarray(cam_from_world, float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ R.T
    out[:3, 3] = s * T[:3, 3] - out[:3, :3] @ t
    return out


def sample_surface(mesh: LabelledMesh, n: int, rng: np.random.Generator,
                   face_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly by area on the faces in ``face_mask`` -> (points ``[n x 3]``, face ids ``[n]``)."""
    faces = np.flatnonzero(face_mask) if face_mask is not None else np.arange(len(mesh.faces))
    area = mesh.face_areas()[faces]
    chosen = faces[rng.choice(len(faces), size=n, p=area / area.sum())]
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    w = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], 1)
    v = mesh.vertices[mesh.faces[chosen]]
    return np.einsum("nk,nkd->nd", w, v), chosen


def distance_to_mesh(points: np.ndarray, mesh: LabelledMesh) -> np.ndarray:
    """Unsigned distance ``[N]`` (m) of each point to the mesh surface (Open3D ray-casting scene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def closest_face(points: np.ndarray, mesh: LabelledMesh) -> np.ndarray:
    """Index ``[N]`` of the face nearest each point."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    out = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    return out["primitive_ids"].numpy().astype(np.int64)


def signed_distance(points: np.ndarray, reference: LabelledMesh) -> tuple[np.ndarray, np.ndarray]:
    """``(signed distance [N] m, closest reference face [N])``; negative: inside (into the skin)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(reference.vertices.astype(np.float32)),
                        o3d.core.Tensor(reference.faces.astype(np.uint32)))
    res = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    q = res["points"].numpy().astype(np.float64)
    face = res["primitive_ids"].numpy().astype(np.int64)
    n = reference.face_normals()[face]
    diff = np.asarray(points) - q
    dist = np.linalg.norm(diff, axis=1)
    sign = np.sign(np.sum(diff * n, axis=1))
    sign[sign == 0] = 1
    return dist * sign, face
