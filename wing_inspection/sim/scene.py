"""The inspection scene: aircraft on a stand, a textured hangar floor, clutter, one lamp.

Materials are per face: the aircraft's faces carry their part; floor, stand and clutter objects
are background (part 0) with their own material and base colour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from wing_inspection.core.mesh import LabelledMesh, concatenate
from wing_inspection.core.parts import Part
from wing_inspection.sim.aircraft import AircraftParams, Damage, fuselage_shape

# material ids
M_SKIN, M_FLOOR, M_STAND, M_BOOK, M_WOOD, M_COIN = 0, 1, 2, 3, 4, 5


@dataclass
class Light:
    """Point lamp plus ambient fill; ``intensity`` is the irradiance factor at the aircraft centre."""

    position: np.ndarray
    intensity: float = 1.0
    ambient: float = 0.22
    radius_m: float = 0.0  # soft-shadow radius (0: hard shadows)


@dataclass(frozen=True)
class DroneLight:
    """A lamp carried by the drone, fixed in its camera's optical frame (an inspection drone's ring light or
    floodlight). ``intensity`` is the irradiance factor at ``reference_distance_m`` from the lamp; it falls off
    with the inverse square of the distance. While it is on, the hangar lamp shines at ``hangar_share`` of its
    intensity (the ambient fill stays as it is)."""

    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # lamp position in the optical frame (m)
    intensity: float = 0.75
    reference_distance_m: float = 1.0
    hangar_share: float = 0.3


@dataclass
class Scene:
    """Everything the renderer needs; ``mesh`` holds all faces (aircraft first)."""

    mesh: LabelledMesh
    face_material: np.ndarray
    face_color: np.ndarray          # [F x 3] linear base colour of background objects
    n_aircraft_faces: int
    damages: list[Damage]
    light: Light
    span_m: float
    texture_seed: int
    floor_tint: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0, 1.0]))
    _raycaster: o3d.t.geometry.RaycastingScene | None = None
    _vertex_normals: np.ndarray | None = None

    @property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        if self._raycaster is None:
            rc = o3d.t.geometry.RaycastingScene(nthreads=0)
            rc.add_triangles(o3d.core.Tensor(self.mesh.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.mesh.faces.astype(np.uint32)))
            self._raycaster = rc
        return self._raycaster

    @property
    def vertex_normals(self) -> np.ndarray:
        if self._vertex_normals is None:
            self._vertex_normals = self.mesh.vertex_normals()
        return self._vertex_normals

    @property
    def aircraft_center(self) -> np.ndarray:
        v = self.mesh.vertices[self.mesh.faces[: self.n_aircraft_faces].ravel()]
        return 0.5 * (v.min(0) + v.max(0))


def _box(center: np.ndarray, size: np.ndarray, yaw: float) -> LabelledMesh:
    """Axis box (``size`` = dx dy dz) standing on ``center``'s z, turned by ``yaw`` about z."""
    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices) - np.array([size[0] / 2, size[1] / 2, 0.0])
    c, s = math.cos(yaw), math.sin(yaw)
    v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + center
    f = np.asarray(m.triangles)
    return LabelledMesh(v, f, np.zeros(len(f)))


def _cylinder(center: np.ndarray, radius: float, height: float, n: int = 48) -> LabelledMesh:
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=n, split=1)
    v = np.asarray(m.vertices) + center + np.array([0, 0, height / 2])
    f = np.asarray(m.triangles)
    return LabelledMesh(v, f, np.zeros(len(f)))


def _floor(half: float) -> LabelledMesh:
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return LabelledMesh(v, np.array([[0, 1, 2], [0, 2, 3]]), np.zeros(2))


def build_scene(aircraft: LabelledMesh, params: AircraftParams, damages: list[Damage], rng: np.random.Generator,
                n_clutter: int = 14, light: Light | None = None) -> Scene:
    """Aircraft on a stand over a floor with ``n_clutter`` books, wooden blocks and coins around it."""
    b = params.span_m
    length, radius, z0 = fuselage_shape(params)
    parts: list[LabelledMesh] = [aircraft]
    mats = [np.full(len(aircraft.faces), M_SKIN)]
    cols = [np.zeros((len(aircraft.faces), 3))]

    def add(mesh: LabelledMesh, mat: int, color) -> None:
        parts.append(mesh)
        mats.append(np.full(len(mesh.faces), mat))
        cols.append(np.tile(np.asarray(color, float), (len(mesh.faces), 1)))

    add(_floor(4.0 * b), M_FLOOR, [0.42, 0.41, 0.39])
    stand_h = z0 - 0.9 * radius
    add(_cylinder(np.array([0.02 * b, 0, 0]), 0.012 * b, stand_h), M_STAND, [0.08, 0.08, 0.09])
    add(_cylinder(np.array([0.02 * b, 0, 0]), 0.09 * b, 0.006 * b), M_STAND, [0.1, 0.1, 0.11])
    book_colors = [[0.45, 0.05, 0.04], [0.05, 0.12, 0.35], [0.06, 0.25, 0.08], [0.5, 0.35, 0.05],
                   [0.25, 0.05, 0.3], [0.6, 0.6, 0.55]]
    placed: list[tuple[float, float, float]] = []
    tries = 0
    while len(placed) < n_clutter and tries < 500:
        tries += 1
        # a ring around the aircraft footprint, some objects under the wings
        r = b * rng.uniform(0.25, 1.05)
        a = rng.uniform(0, 2 * math.pi)
        x, y = r * math.cos(a), r * math.sin(a)
        size = b * rng.uniform(0.05, 0.12)
        if any(math.hypot(x - px, y - py) < (size + ps) * 0.6 for px, py, ps in placed):
            continue
        if abs(y) < 0.08 * b and abs(x) < 0.6 * length:  # keep the stand's footprint clear
            continue
        kind = rng.choice(["book", "book", "wood", "coin"])
        yaw = rng.uniform(0, math.pi)
        base = np.array([x, y, 0.0])
        if kind == "book":
            dims = np.array([size, size * rng.uniform(0.65, 0.8), b * rng.uniform(0.012, 0.03)])
            stack = int(rng.integers(1, 4))
            z = 0.0
            for _ in range(stack):
                add(_box(base + [0, 0, z], dims, yaw + rng.normal(0, 0.15)), M_BOOK,
                    book_colors[int(rng.integers(len(book_colors)))])
                z += dims[2]
        elif kind == "wood":
            dims = np.array([size, size * rng.uniform(0.3, 0.6), size * rng.uniform(0.3, 0.6)])
            add(_box(base, dims, yaw), M_WOOD, np.array([0.55, 0.36, 0.18]) * rng.uniform(0.8, 1.1))
        else:
            add(_cylinder(base, size * 0.2, b * 0.003, n=32), M_COIN,
                [0.75, 0.55, 0.2] if rng.random() < 0.5 else [0.6, 0.6, 0.62])
        placed.append((x, y, size))
    mesh = concatenate(parts)
    if light is None:
        light = Light(position=np.array([0.35 * b, 0.55 * b, 1.6 * b]), intensity=1.0, ambient=0.22,
                      radius_m=0.04 * b)
    return Scene(mesh=mesh, face_material=np.concatenate(mats), face_color=np.concatenate(cols),
                 n_aircraft_faces=len(aircraft.faces), damages=damages, light=light, span_m=b,
                 texture_seed=int(rng.integers(2**31)))


def part_of_faces(scene: Scene, face_ids: np.ndarray) -> np.ndarray:
    """Part label of each hit face (0 for background and misses)."""
    out = np.zeros(face_ids.shape, np.uint8)
    hit = face_ids < scene.n_aircraft_faces
    out[hit] = scene.mesh.face_part[face_ids[hit]]
    return out


__all__ = ["DroneLight", "Light", "Scene", "build_scene", "part_of_faces", "Part"]
