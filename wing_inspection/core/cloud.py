"""Labelled point clouds (x y z, colour, normal, part, view count) and their PLY files."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wing_inspection.errors import WingInspectionError


class CloudError(WingInspectionError):
    """A point cloud file cannot be read or written."""


@dataclass
class LabelledCloud:
    """``points [N x 3]`` m; optional ``colors [N x 3]`` uint8, ``normals [N x 3]``, ``parts [N]`` uint8,
    ``views [N]`` (how many views saw the point), ``confidence [N]`` in 0..1."""

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    parts: np.ndarray | None = None
    views: np.ndarray | None = None
    confidence: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, np.float64).reshape(-1, 3)
        n = len(self.points)
        for name in ("colors", "normals", "parts", "views", "confidence"):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise CloudError(f"{name} has {len(v)} rows for {n} points")

    def __len__(self) -> int:
        return len(self.points)

    def select(self, keep: np.ndarray) -> LabelledCloud:
        pick = (lambda a: None if a is None else a[keep])
        return LabelledCloud(self.points[keep], pick(self.colors), pick(self.normals), pick(self.parts),
                             pick(self.views), pick(self.confidence), dict(self.extra))

    @staticmethod
    def concatenate(clouds: list[LabelledCloud]) -> LabelledCloud:
        clouds = [c for c in clouds if len(c)]
        if not clouds:
            return LabelledCloud(np.zeros((0, 3)))

        def cat(name):
            vals = [getattr(c, name) for c in clouds]
            return None if any(v is None for v in vals) else np.concatenate(vals)

        return LabelledCloud(np.concatenate([c.points for c in clouds]), cat("colors"), cat("normals"), cat("parts"),
                             cat("views"), cat("confidence"))


_FIELDS = {"normals": [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")],
           "colors": [("red", "u1"), ("green", "u1"), ("blue", "u1")],
           "parts": [("part", "u1")], "views": [("views", "<u2")], "confidence": [("confidence", "<f4")]}
_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<u2": "ushort"}


def write_cloud_ply(path: str | Path, cloud: LabelledCloud) -> Path:
    """Binary PLY with ``x y z [nx ny nz] [red green blue] [part] [views] [confidence]`` (Open3D/MeshLab read it)."""
    path = Path(path)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    for name, fs in _FIELDS.items():
        if getattr(cloud, name) is not None:
            fields += fs
    v = np.empty(len(cloud), dtype=fields)
    v["x"], v["y"], v["z"] = cloud.points.T.astype(np.float32)
    for name, fs in _FIELDS.items():
        a = getattr(cloud, name)
        if a is None:
            continue
        a = np.asarray(a).reshape(len(cloud), -1)
        for j, (fname, t) in enumerate(fs):
            v[fname] = a[:, j].astype(np.dtype(t))
    header = ["ply", "format binary_little_endian 1.0",
              "comment wing_inspection cloud (part: 0 background, 1 left wing, 2 right wing, 3 fuselage, 4 tail)",
              f"element vertex {len(v)}"] + [f"property {_PLY_TYPES[t]} {n}" for n, t in fields] + ["end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + v.tobytes())
    return path


def read_cloud_ply(path: str | Path) -> LabelledCloud:
    """Read a PLY written by :func:`write_cloud_ply` (binary little endian, vertex element only)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CloudError(f"cloud file {path} not found") from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise CloudError(f"{path} is not a PLY file")
    lines = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise CloudError(f"{path}: only binary little-endian PLY clouds are read here (use Open3D for others)")
    inv = {v: k for k, v in _PLY_TYPES.items()}
    fields, n = [], 0
    for ln in lines:
        parts = ln.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["element"] and parts[1] != "vertex":
            raise CloudError(f"{path} has a {parts[1]} element: a mesh, not a cloud")
        elif parts[:1] == ["property"]:
            if parts[1] not in inv:
                raise CloudError(f"{path}: property type {parts[1]} not supported")
            fields.append((parts[2], inv[parts[1]]))
    arr = np.frombuffer(data, dtype=fields, count=n, offset=end + len(b"end_header\n"))
    names = set(arr.dtype.names or ())
    get = (lambda keys, t: np.stack([arr[k] for k in keys], 1).astype(t) if set(keys) <= names else None)
    one = (lambda k, t: arr[k].astype(t) if k in names else None)
    return LabelledCloud(get(["x", "y", "z"], np.float64), get(["red", "green", "blue"], np.uint8),
                         get(["nx", "ny", "nz"], np.float64), one("part", np.uint8), one("views", np.int32),
                         one("confidence", np.float32))


def voxel_fuse(cloud: LabelledCloud, voxel_m: float, prefer_confidence: float | None = None) -> LabelledCloud:
    """One point per occupied voxel: mean position, colour and normal, majority part, summed views.

    ``prefer_confidence``: in a voxel that holds points of at least this confidence (measured depths), only those
    are averaged; the others (hole fills, interpolated) make a voxel's point only where nothing was measured. A
    fill is a smooth guess across a hole: averaged in, it pulls a measurement towards itself and, by the mean
    confidence, turns a measured voxel into an interpolated one, most where the skin departs from the fill's model
    (a bump in a plain panel, seen measured by a few views and filled flat by the others)."""
    if len(cloud) == 0 or voxel_m <= 0:
        return cloud
    keys = np.floor(cloud.points / voxel_m).astype(np.int64)
    keys -= keys.min(0)
    ext = keys.max(0) + 1
    if float(ext[0]) * float(ext[1]) * float(ext[2]) < 2.0 ** 62:
        # one integer per voxel, ordered as the rows (x, y, z) are; a 1-D unique and the bincounts below take
        # 0.35 s for 700k points, against 1.5 s for unique(axis=0) and np.add.at
        _, inv, counts = np.unique((keys[:, 0] * ext[1] + keys[:, 1]) * ext[2] + keys[:, 2],
                                   return_inverse=True, return_counts=True)
    else:
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(counts)
    if prefer_confidence is not None and cloud.confidence is not None:
        strong = cloud.confidence >= prefer_confidence
        if strong.any() and not strong.all():
            # every voxel keeps a point, so the voxel indices stay as they are
            keep = strong | ~(np.bincount(inv, weights=strong, minlength=m) > 0)[inv]
            cloud, inv = cloud.select(keep), inv[keep]
            counts = np.bincount(inv, minlength=m)

    def mean(a):
        a = np.asarray(a, np.float64).reshape(len(inv), -1)
        return np.stack([np.bincount(inv, weights=a[:, c], minlength=m) for c in range(a.shape[1])], 1) / counts[:, None]

    pts = mean(cloud.points)
    cols = mean(cloud.colors).round().clip(0, 255).astype(np.uint8) if cloud.colors is not None else None
    nrm = None
    if cloud.normals is not None:
        nrm = mean(cloud.normals)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    parts = None
    if cloud.parts is not None:
        p = cloud.parts.astype(np.int64)
        nl = int(p.max()) + 1
        parts = np.bincount(inv * nl + p, minlength=m * nl).reshape(m, nl).argmax(axis=1).astype(np.uint8)
    views = None
    if cloud.views is not None:
        order = np.argsort(inv, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        views = np.maximum.reduceat(cloud.views.astype(np.int64)[order], starts).astype(np.int32)
    conf = mean(cloud.confidence)[:, 0].astype(np.float32) if cloud.confidence is not None else None
    return LabelledCloud(pts, cols, nrm, parts, views, conf, dict(cloud.extra))
