"""Headless PNG renders of meshes (Open3D ray casting) and point clouds (z-buffered splats) for reports.

No OpenGL, no display: meshes are ray cast with Open3D's CPU ``RaycastingScene`` and shaded with a
head light; clouds are projected with a pinhole camera and painted far to near.
"""

from __future__ import annotations

import numpy as np

from wing_inspection.core.camera import look_at
from wing_inspection.core.mesh import LabelledMesh


def standard_views(points: np.ndarray) -> dict[str, np.ndarray]:
    """Named viewpoints around the bounding box of ``points``: top, front-left, rear-right, left side."""
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    c = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo))
    dirs = {"top": (0.05, 0.0, 1.0), "front_left": (1.0, 0.8, 0.8), "rear_right": (-1.0, -0.8, 0.8),
            "left_side": (0.0, 1.0, 0.35)}
    out = {}
    for name, d in dirs.items():
        d = np.asarray(d, float) / np.linalg.norm(d)
        out[name] = look_at(c + 2.2 * r * d, c, up=np.array([1.0, 0, 0] if name == "top" else [0, 0, 1.0]))
    return out


def _K(width: int, height: int, fov_deg: float = 45.0) -> np.ndarray:
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])


def render_mesh(mesh: LabelledMesh, cam_from_world: np.ndarray, colors: np.ndarray | None = None,
                size: tuple[int, int] = (640, 480), background=(255, 255, 255)) -> np.ndarray:
    """RGB uint8 image of ``mesh`` with per-vertex ``colors`` (uint8 or 0..1; default the mesh's, else grey)."""
    import open3d as o3d

    w, h = size
    K = _K(w, h)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    ys, xs = np.mgrid[0:h, 0:w]
    d_cam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs, float)], -1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    origin = -R.T @ t
    d_w = d_cam.reshape(-1, 3) @ R
    rays = np.concatenate([np.broadcast_to(origin, d_w.shape), d_w], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    tt = hit["t_hit"].numpy()
    ok = np.isfinite(tt)
    img = np.empty((h * w, 3), np.float64)
    img[:] = np.asarray(background, float) / 255.0
    if ok.any():
        prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
        uv = hit["primitive_uvs"].numpy()[ok]
        n = hit["primitive_normals"].numpy()[ok]
        cols = colors if colors is not None else mesh.vertex_colors
        if cols is None:
            base = np.full((ok.sum(), 3), 0.75)
        else:
            cols = np.asarray(cols, float)
            if cols.max() > 1.0:
                cols = cols / 255.0
            f = mesh.faces[prim]
            wts = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
            base = (cols[f] * wts[:, :, None]).sum(1)
        shade = 0.35 + 0.65 * np.abs(np.sum(n * d_w[ok], 1))
        img[ok] = base * shade[:, None]
    return (img.reshape(h, w, 3).clip(0, 1) * 255).astype(np.uint8)


def render_points(points: np.ndarray, colors: np.ndarray | None, cam_from_world: np.ndarray,
                  size: tuple[int, int] = (640, 480), point_px: int = 2, background=(255, 255, 255),
                  max_points: int = 400_000) -> np.ndarray:
    """RGB uint8 splat render of a cloud (far to near, ``point_px`` squares)."""
    w, h = size
    K = _K(w, h)
    pts = np.asarray(points, float)
    cols = np.full((len(pts), 3), 90, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    if len(pts) > max_points:
        pick = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, cols = pts[pick], cols[pick]
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    if len(pts) == 0:
        return img
    pc = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    ok = pc[:, 2] > 1e-6
    pc, cols = pc[ok], cols[ok]
    u = np.round(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(np.int64)
    order = np.argsort(-pc[:, 2])
    u, v, cols = u[order], v[order], cols[order]
    for dy in range(point_px):
        for dx in range(point_px):
            uu, vv = u + dx, v + dy
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            img[vv[inside], uu[inside]] = cols[inside]
    return img


def deviation_colors(dev_mm: np.ndarray, limit_mm: float) -> np.ndarray:
    """Diverging colours: blue into the skin (dents), white on the reference, red out of it (bumps)."""
    from matplotlib import colormaps

    d = np.asarray(dev_mm, float)
    x = np.clip(np.nan_to_num(d) / max(limit_mm, 1e-9), -1, 1) * 0.5 + 0.5
    out = (colormaps["RdBu_r"](x)[:, :3] * 255).astype(np.uint8)
    out[~np.isfinite(d)] = (170, 170, 170)   # not measured
    return out


PART_COLORS = np.array([[150, 150, 150], [230, 60, 60], [60, 120, 230], [240, 200, 40], [60, 200, 90]], np.uint8)


def part_colors(parts: np.ndarray) -> np.ndarray:
    """Colour per part label (grey background, red left wing, blue right wing, yellow fuselage, green tail)."""
    return PART_COLORS[np.clip(np.asarray(parts, np.int64), 0, 4)]
