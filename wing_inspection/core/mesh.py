"""Triangle meshes with a part label per face, and their PLY files.

The PLY carries per-vertex ``part`` (and colour) and per-face ``part``, so the reference and
reconstructed surfaces keep their :class:`~wing_inspection.core.parts.Part` labels across tools;
Open3D, MeshLab and trimesh read it (they ignore the extra properties).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wing_inspection.errors import WingInspectionError


class MeshError(WingInspectionError):
    """A mesh file cannot be read or written."""


@dataclass
class LabelledMesh:
    """``vertices [V x 3]`` (m, aircraft frame), ``faces [F x 3]`` int, ``face_part [F]`` uint8.

    ``vertex_colors [V x 3]`` uint8 and ``surface_uv [V x 2]`` (m, texture coordinates along the
    part's surface) are optional.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    vertex_colors: np.ndarray | None = None
    surface_uv: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.face_part = np.asarray(self.face_part, dtype=np.uint8).reshape(-1)
        if len(self.face_part) != len(self.faces):
            raise MeshError(f"{len(self.face_part)} face labels for {len(self.faces)} faces")

    @property
    def vertex_part(self) -> np.ndarray:
        """``[V]`` part of each vertex (the largest label of the faces around it)."""
        out = np.zeros(len(self.vertices), np.uint8)
        for k in range(3):
            np.maximum.at(out, self.faces[:, k], self.face_part)
        return out

    def face_normals(self) -> np.ndarray:
        """``[F x 3]`` unit normals (right-hand rule on the vertex order)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def face_areas(self) -> np.ndarray:
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def vertex_normals(self) -> np.ndarray:
        """``[V x 3]`` area-weighted unit normals."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        out = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(out, self.faces[:, k], n)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)

    def select(self, face_mask: np.ndarray) -> LabelledMesh:
        """Sub-mesh of the faces in ``face_mask`` (vertices re-indexed)."""
        faces = self.faces[face_mask]
        used, inverse = np.unique(faces, return_inverse=True)
        return LabelledMesh(self.vertices[used], inverse.reshape(-1, 3), self.face_part[face_mask],
                            None if self.vertex_colors is None else self.vertex_colors[used],
                            None if self.surface_uv is None else self.surface_uv[used])

    def to_open3d(self):
        """``open3d.geometry.TriangleMesh`` (labels dropped)."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.faces.astype(np.int32)))
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors / 255.0)
        m.compute_vertex_normals()
        return m


def concatenate(meshes: list[LabelledMesh]) -> LabelledMesh:
    """One mesh of several (colours kept only when every mesh has them)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    colors = None
    if all(m.vertex_colors is not None for m in meshes):
        colors = np.concatenate([m.vertex_colors for m in meshes])
    uv = None
    if any(m.surface_uv is not None for m in meshes):  # zeros where a mesh has none
        uv = np.concatenate([m.surface_uv if m.surface_uv is not None else np.zeros((len(m.vertices), 2))
                             for m in meshes])
    return LabelledMesh(np.concatenate([m.vertices for m in meshes]),
                        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
                        np.concatenate([m.face_part for m in meshes]), colors, uv)


def write_ply(path: str | Path, mesh: LabelledMesh) -> None:
    """Binary little-endian PLY with vertex ``x y z nx ny nz [red green blue] part`` and face ``vertex_indices part``."""
    path = Path(path)
    normals = mesh.vertex_normals().astype(np.float32)
    vpart = mesh.vertex_part
    vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.vertex_colors is not None:
        vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vfields.append(("part", "u1"))
    vert = np.empty(len(mesh.vertices), dtype=vfields)
    vert["x"], vert["y"], vert["z"] = mesh.vertices.T.astype(np.float32)
    vert["nx"], vert["ny"], vert["nz"] = normals.T
    if mesh.vertex_colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(mesh.vertex_colors, np.uint8).T
    vert["part"] = vpart
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("part", "u1")])
    face["n"] = 3
    face["i"] = mesh.faces.astype(np.int32)
    face["part"] = mesh.face_part
    ply_types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment wing_inspection labelled mesh (part: 0 background,"
              " 1 left wing, 2 right wing, 3 fuselage, 4 tail)", f"element vertex {len(vert)}"]
    header += [f"property {ply_types[t]} {n}" for n, t in vfields]
    header += [f"element face {len(face)}", "property list uchar int vertex_indices", "property uchar part",
               "end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vert.tobytes())
        f.write(face.tobytes())


def read_ply(path: str | Path) -> LabelledMesh:
    """Read a PLY written by :func:`write_ply`; other triangle PLY/OBJ/STL files go through Open3D (part 0)."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(4096)
    if not head.startswith(b"ply") or b"property uchar part" not in head or b"binary_little_endian" not in head:
        return _read_open3d(path)
    with open(path, "rb") as f:
        header_lines = []
        while True:
            line = f.readline().decode("ascii").strip()
            header_lines.append(line)
            if line == "end_header":
                break
        body = f.read()
    nvert = nface = 0
    vfields: list[tuple[str, str]] = []
    element = None
    for line in header_lines:
        tok = line.split()
        if tok[:2] == ["element", "vertex"]:
            nvert, element = int(tok[2]), "vertex"
        elif tok[:2] == ["element", "face"]:
            nface, element = int(tok[2]), "face"
        elif tok[0] == "property" and element == "vertex":
            vfields.append((tok[2], {"float": "<f4", "uchar": "u1"}[tok[1]]))
    vert = np.frombuffer(body, dtype=vfields, count=nvert)
    face = np.frombuffer(body, dtype=[("n", "u1"), ("i", "<i4", (3,)), ("part", "u1")], count=nface,
                         offset=vert.nbytes)
    colors = np.stack([vert["red"], vert["green"], vert["blue"]], 1) if "red" in vert.dtype.names else None
    return LabelledMesh(np.stack([vert["x"], vert["y"], vert["z"]], 1).astype(np.float64), face["i"].astype(np.int64),
                        face["part"].copy(), colors)


def _read_open3d(path: Path) -> LabelledMesh:
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        raise MeshError(f"{path} holds no triangles (expected a PLY/OBJ/STL triangle mesh)")
    colors = (np.asarray(m.vertex_colors) * 255).round().astype(np.uint8) if m.has_vertex_colors() else None
    return LabelledMesh(np.asarray(m.vertices), np.asarray(m.triangles), np.zeros(len(m.triangles), np.uint8), colors)
