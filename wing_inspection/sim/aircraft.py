"""Procedural aircraft: fuselage (nose cone, cylinder, upswept tail cone), swept wings with a NACA
4-digit airfoil, dihedral and upturned tips, horizontal and vertical tail; damage applied to it.

Aircraft frame (REP-103): x forward (nose at +x), y left, z up, metres; the floor is z = 0. Every
face carries its :class:`~wing_inspection.core.parts.Part`; every vertex a surface coordinate
``(a, b)`` in metres (spanwise/chordwise on lifting surfaces, lengthwise/around on the fuselage) that
the livery is painted in.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from wing_inspection.core.mesh import LabelledMesh, concatenate
from wing_inspection.core.parts import Part


@dataclass(frozen=True)
class AircraftParams:
    """Shape of the aircraft; lengths are fractions of the span unless named ``_m``."""

    span_m: float = field(default=1.0, metadata={"help": "wing span (paper: ~1 m scale model)"})
    fuselage_length: float = field(default=1.05, metadata={"help": "fuselage length / span"})
    fuselage_radius: float = field(default=0.055, metadata={"help": "fuselage radius / span"})
    root_chord: float = field(default=0.19, metadata={"help": "wing root chord / span"})
    taper: float = field(default=0.3, metadata={"help": "tip chord / root chord"})
    sweep_deg: float = field(default=27.0, metadata={"help": "leading-edge sweep"})
    dihedral_deg: float = field(default=5.0, metadata={"help": "wing dihedral"})
    tip_upturn_deg: float = field(default=12.0, metadata={"help": "extra dihedral of the outer 12 % (upturned tips)"})
    thickness: float = field(default=0.12, metadata={"help": "airfoil thickness / chord"})
    camber: float = field(default=0.02, metadata={"help": "airfoil max camber / chord"})
    wing_x: float = field(default=0.10, metadata={"help": "wing root leading edge x / fuselage length (0 = middle)"})
    axis_height: float = field(default=0.20, metadata={"help": "fuselage axis height above the floor / span"})
    htail_span: float = field(default=0.34, metadata={"help": "horizontal tail span / span"})
    htail_chord: float = field(default=0.10, metadata={"help": "horizontal tail root chord / span"})
    vtail_height: float = field(default=0.17, metadata={"help": "vertical tail height / span"})
    vtail_chord: float = field(default=0.14, metadata={"help": "vertical tail root chord / span"})
    edge_length: float = field(default=1 / 220, metadata={"help": "target mesh edge length / span"})

    @classmethod
    def airliner(cls) -> AircraftParams:
        """A narrow-body airliner, ~35.8 m span, 37.6 m long."""
        return cls(span_m=35.8, fuselage_length=1.05, fuselage_radius=0.055, root_chord=0.17, taper=0.24,
                   sweep_deg=27.0, dihedral_deg=5.0, tip_upturn_deg=0.0, thickness=0.11, axis_height=0.13,
                   edge_length=1 / 300)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DamageSpec:
    """One damage: ``dent``/``bump`` (geometry only) or ``paint``/``scratch`` (texture only).

    Placed at surface coordinates (``span_frac``, ``chord_frac``) of a lifting surface (upper side
    when ``upper``) or (``length_frac`` = span_frac, ``angle_deg`` = chord_frac * 360) of the fuselage.
    """

    kind: str
    part: Part
    span_frac: float
    chord_frac: float
    radius_m: float
    depth_m: float = 0.0
    upper: bool = True


@dataclass
class Damage:
    """A placed damage with its ground truth: centre and outward normal in the aircraft frame."""

    id: int
    kind: str
    part: Part
    center_m: np.ndarray
    normal: np.ndarray
    radius_m: float
    depth_m: float

    def to_json(self) -> dict:
        """Signed depth: negative into the skin (dent), positive out (bump), 0 for texture damage."""
        sign = -1.0 if self.kind == "dent" else (1.0 if self.kind == "bump" else 0.0)
        return {"id": self.id, "kind": self.kind, "part": self.part.label, "part_id": int(self.part),
                "center_m": [round(float(c), 6) for c in self.center_m],
                "normal": [round(float(c), 6) for c in self.normal], "radius_m": self.radius_m,
                "depth_m": sign * self.depth_m, "geometry": self.kind in ("dent", "bump")}


def _naca(xi: np.ndarray, t: float, m: float, p: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower z/c of a NACA 4-digit airfoil at chord fractions ``xi`` (closed trailing edge)."""
    yt = 5 * t * (0.2969 * np.sqrt(xi) - 0.1260 * xi - 0.3516 * xi**2 + 0.2843 * xi**3 - 0.1036 * xi**4)
    yc = np.where(xi < p, m / p**2 * (2 * p * xi - xi**2), m / (1 - p) ** 2 * ((1 - 2 * p) + 2 * p * xi - xi**2))
    return yc + yt, yc - yt


def _grid_faces(ni: int, nj: int, wrap_j: bool) -> np.ndarray:
    """Two triangles per cell of an ``ni x nj`` vertex grid (row-major), optionally wrapping in j."""
    i, j = np.meshgrid(np.arange(ni - 1), np.arange(nj if wrap_j else nj - 1), indexing="ij")
    i, j = i.ravel(), j.ravel()
    j1 = (j + 1) % nj
    a, b, c, d = i * nj + j, (i + 1) * nj + j, i * nj + j1, (i + 1) * nj + j1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])


def _orient_outward(mesh: LabelledMesh) -> LabelledMesh:
    """Flip the faces when the signed volume is negative (normals then point out of the solid)."""
    v = mesh.vertices[mesh.faces]
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    if volume < 0:
        mesh.faces = mesh.faces[:, ::-1].copy()
    return mesh


def _lifting_surface(root_le: np.ndarray, span_dir: np.ndarray, thick_dir: np.ndarray, length_m: float,
                     chord_m: float, taper: float, sweep_deg: float, dihedral_deg: float, upturn_deg: float,
                     thickness: float, camber: float, h: float, part: Part) -> LabelledMesh:
    """A tapered, swept surface whose span runs along ``span_dir`` rotated by the dihedral towards ``thick_dir``."""
    n_span = max(8, math.ceil(length_m / h))
    n_half = max(12, math.ceil(1.2 * chord_m / h))
    s = np.linspace(0, length_m, n_span + 1)
    beta = np.linspace(0, 1, n_half + 1)
    xi = 0.5 * (1 - np.cos(np.pi * beta))  # cosine spacing: dense at both edges
    zu, zl = _naca(xi, thickness, camber)
    loop_xi = np.concatenate([xi[::-1], xi[1:-1]])  # TE -> LE on top, LE -> TE underneath (TE shared)
    loop_z = np.concatenate([zu[::-1], zl[1:-1]])
    # spanwise curve in the (span_dir, thick_dir) plane: dihedral, then an upturned outer part
    s_kink = 0.88 * length_m
    g0, g1 = math.radians(dihedral_deg), math.radians(dihedral_deg + upturn_deg)
    inner = np.minimum(s, s_kink)
    outer = np.maximum(s - s_kink, 0)
    along = inner * math.cos(g0) + outer * math.cos(g1)
    up = inner * math.sin(g0) + outer * math.sin(g1)
    gamma = np.where(s <= s_kink, g0, g1)
    chord = chord_m * (1 - (1 - taper) * s / length_m)
    x_le = -s * math.tan(math.radians(sweep_deg))
    xhat = np.array([1.0, 0.0, 0.0])
    le = (root_le[None] + along[:, None] * span_dir[None] + up[:, None] * thick_dir[None]
          + x_le[:, None] * xhat[None])
    # thickness direction turns with the local dihedral
    tdir = (-np.sin(gamma)[:, None] * span_dir[None] + np.cos(gamma)[:, None] * thick_dir[None])
    verts = (le[:, None, :] - (loop_xi[None, :, None] * chord[:, None, None]) * xhat[None, None]
             + (loop_z[None, :, None] * chord[:, None, None]) * tdir[:, None, :])
    nj = len(loop_xi)
    uv = np.stack([np.repeat(s, nj), (loop_xi[None] * chord[:, None]).ravel()], 1)
    faces = _grid_faces(n_span + 1, nj, wrap_j=True)
    # tip cap: a fan from the tip's mid-chord point
    tip0 = n_span * nj
    tip_center = verts[-1].mean(axis=0)
    cap = np.stack([np.full(nj, (n_span + 1) * nj), tip0 + np.arange(nj), tip0 + (np.arange(nj) + 1) % nj], 1)
    vertices = np.concatenate([verts.reshape(-1, 3), tip_center[None]])
    uv = np.concatenate([uv, [[length_m, 0.5 * chord[-1]]]])
    faces = np.concatenate([faces, cap])
    mesh = LabelledMesh(vertices, faces, np.full(len(faces), int(part)), surface_uv=uv)
    return _orient_outward(mesh)


def _mirror_y(mesh: LabelledMesh, part: Part) -> LabelledMesh:
    v = mesh.vertices * np.array([1.0, -1.0, 1.0])
    return LabelledMesh(v, mesh.faces[:, ::-1].copy(), np.full(len(mesh.faces), int(part)),
                        surface_uv=mesh.surface_uv.copy())


def fuselage_shape(p: AircraftParams) -> tuple[float, float, float]:
    """``(length_m, radius_m, axis_z_m)`` of the fuselage."""
    return p.fuselage_length * p.span_m, p.fuselage_radius * p.span_m, p.axis_height * p.span_m


def _fuselage(p: AircraftParams) -> LabelledMesh:
    length, radius, z0 = fuselage_shape(p)
    h = p.edge_length * p.span_m
    n_len = max(40, math.ceil(length / h))
    n_around = max(24, 4 * math.ceil(2 * math.pi * radius / h / 4))
    # stations from the nose tip (+x) to the tail (-x), denser at the nose
    u = np.linspace(0, 1, n_len + 1)[1:]
    nose_frac, tail_frac = 0.13, 0.30
    u = u**1.0
    x = length / 2 - u * length
    s_nose = np.clip(u / nose_frac, 0, 1)
    s_tail = np.clip((u - (1 - tail_frac)) / tail_frac, 0, 1)
    smooth = s_tail * s_tail * (3 - 2 * s_tail)
    r = radius * np.sqrt(np.clip(1 - (1 - s_nose) ** 2, 0, 1)) * (1 - 0.86 * smooth)
    zc = z0 - 0.15 * radius * (1 - s_nose) ** 2 + 0.55 * radius * smooth  # nose droops, tail sweeps up
    theta = np.linspace(-np.pi, np.pi, n_around, endpoint=False)
    ring = np.stack([np.cos(theta), np.sin(theta)], 1)  # (y, z) unit circle; theta 0 = left side
    verts = np.stack([np.repeat(x, n_around), (r[:, None] * ring[None, :, 0]).ravel(),
                      (zc[:, None] + r[:, None] * ring[None, :, 1]).ravel()], 1)
    uv = np.stack([np.repeat(u * length, n_around), np.tile(theta * radius, len(x))], 1)
    faces = _grid_faces(len(x), n_around, wrap_j=True)
    nose = np.array([[length / 2, 0.0, z0 - 0.15 * radius]])
    tail = np.array([[x[-1], 0.0, zc[-1]]])
    nv = len(verts)
    last = (len(x) - 1) * n_around
    j = np.arange(n_around)
    caps = np.concatenate([np.stack([np.full(n_around, nv), (j + 1) % n_around, j], 1),
                           np.stack([np.full(n_around, nv + 1), last + j, last + (j + 1) % n_around], 1)])
    mesh = LabelledMesh(np.concatenate([verts, nose, tail]), np.concatenate([faces, caps]),
                        np.full(len(faces) + len(caps), int(Part.FUSELAGE)),
                        surface_uv=np.concatenate([uv, [[0.0, 0.0], [length, 0.0]]]))
    return _orient_outward(mesh)


def build_aircraft(p: AircraftParams) -> LabelledMesh:
    """The undamaged aircraft: the reference surface."""
    length, radius, z0 = fuselage_shape(p)
    h = p.edge_length * p.span_m
    b = p.span_m
    ey, ez = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    wing_root = np.array([p.wing_x * length + 0.5 * p.root_chord * b, 0.0, z0 - 0.45 * radius])
    left = _lifting_surface(wing_root, ey, ez, b / 2, p.root_chord * b, p.taper, p.sweep_deg, p.dihedral_deg,
                            p.tip_upturn_deg, p.thickness, p.camber, h, Part.LEFT_WING)
    right = _mirror_y(left, Part.RIGHT_WING)
    ht_root = np.array([-length / 2 + 0.13 * length + p.htail_chord * b, 0.0, z0 + 0.35 * radius])
    ht_left = _lifting_surface(ht_root, ey, ez, p.htail_span * b / 2, p.htail_chord * b, 0.4, 32.0, 6.0, 0.0,
                               0.10, 0.0, h, Part.TAIL)
    ht_right = _mirror_y(ht_left, Part.TAIL)
    vt_root = np.array([-length / 2 + 0.10 * length + p.vtail_chord * b, 0.0, z0 + 0.3 * radius])
    vtail = _lifting_surface(vt_root, ez, -ey, p.vtail_height * b + 0.25 * radius, p.vtail_chord * b, 0.35, 38.0,
                             0.0, 0.0, 0.10, 0.0, h, Part.TAIL)
    return concatenate([_fuselage(p), left, right, ht_left, ht_right, vtail])


def place_damage(mesh: LabelledMesh, specs: list[DamageSpec]) -> list[Damage]:
    """Centres of ``specs`` on ``mesh``: the vertex of the part nearest the requested surface coordinates."""
    vpart = mesh.vertex_part
    normals = mesh.vertex_normals()
    out = []
    for k, spec in enumerate(specs):
        sel = np.flatnonzero(vpart == int(spec.part))
        uv = mesh.surface_uv[sel]
        if spec.part == Part.FUSELAGE:
            length = uv[:, 0].max()
            radius = np.abs(uv[:, 1]).max() / math.pi
            target = np.array([spec.span_frac * length, math.radians(spec.chord_frac * 360 - 180) * radius])
            d = np.linalg.norm(uv - target, axis=1)
        else:
            span = uv[:, 0].max()
            side = normals[sel, 2] > 0 if spec.upper else normals[sel, 2] < 0
            if spec.part == Part.TAIL:
                side = np.ones(len(sel), bool)
            # chord fraction: b over the local chord (estimated from the vertices of the same station)
            d = np.abs(uv[:, 0] - spec.span_frac * span) / span
            near = d < d.min() + 1e-9 + 0.02
            local_chord = uv[near, 1].max() if near.any() else 1.0
            d = d + np.abs(uv[:, 1] / local_chord - spec.chord_frac) + (~side) * 10.0
            if spec.part in (Part.LEFT_WING, Part.RIGHT_WING):
                y_sign = 1 if spec.part == Part.LEFT_WING else -1
                d = d + (np.sign(mesh.vertices[sel, 1]) != y_sign) * 10.0
        i = sel[int(np.argmin(d))]
        out.append(Damage(k, spec.kind, spec.part, mesh.vertices[i].copy(), normals[i].copy(), spec.radius_m,
                          spec.depth_m))
    return out


def dent_profile(dist_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Smooth (C1) bump of height 1 at the centre falling to 0 at ``radius_m``: ``(1 - (d/R)^2)^2``."""
    q = np.clip(1 - (dist_m / radius_m) ** 2, 0, None)
    return q * q


def apply_geometric_damage(mesh: LabelledMesh, damages: list[Damage]) -> LabelledMesh:
    """A copy of ``mesh`` with dents pushed in and bumps pushed out along the vertex normals.

    Only vertices of the damaged part whose normal faces the same way as the centre's move, so a dent
    in a thin wing's upper skin leaves the lower skin alone.
    """
    out = replace(mesh, vertices=mesh.vertices.copy())
    normals = mesh.vertex_normals()
    vpart = mesh.vertex_part
    for dmg in damages:
        if dmg.kind not in ("dent", "bump"):
            continue
        dist = np.linalg.norm(mesh.vertices - dmg.center_m, axis=1)
        sel = (dist < dmg.radius_m) & (vpart == int(dmg.part)) & (normals @ dmg.normal > 0.5)
        sign = -1.0 if dmg.kind == "dent" else 1.0
        out.vertices[sel] += sign * dmg.depth_m * dent_profile(dist[sel], dmg.radius_m)[:, None] * normals[sel]
    return out


def random_damage(rng: np.random.Generator, p: AircraftParams, n: int, depth_m: tuple[float, float] = (0.001, 0.008),
                  radius_m: tuple[float, float] = (0.015, 0.05), parts=None) -> list[DamageSpec]:
    """``n`` dents and bumps at random places (any part, either side of a wing, any angle of the fuselage),
    depth and radius uniform in the given ranges (scaled with the span of ``p`` against a 1 m aircraft)."""
    parts = list(parts or (Part.LEFT_WING, Part.RIGHT_WING, Part.FUSELAGE, Part.TAIL))
    b = p.span_m
    out = []
    for _ in range(n):
        part = parts[int(rng.integers(len(parts)))]
        kind = "dent" if rng.random() < 0.6 else "bump"
        span = rng.uniform(0.12, 0.85) if part != Part.FUSELAGE else rng.uniform(0.15, 0.8)
        chord = rng.uniform(0.2, 0.75) if part != Part.FUSELAGE else rng.uniform(0.0, 1.0)
        out.append(DamageSpec(kind, part, float(span), float(chord), radius_m=float(rng.uniform(*radius_m)) * b,
                              depth_m=float(rng.uniform(*depth_m)) * b, upper=bool(rng.random() < 0.7)))
    return out


def default_damage(p: AircraftParams) -> list[DamageSpec]:
    """The demo's damage: geometry-only on the right wing and fuselage, texture-only on the left wing."""
    b = p.span_m
    return [
        DamageSpec("dent", Part.RIGHT_WING, 0.45, 0.35, radius_m=0.035 * b, depth_m=0.004 * b),
        DamageSpec("dent", Part.RIGHT_WING, 0.75, 0.45, radius_m=0.025 * b, depth_m=0.003 * b),
        DamageSpec("bump", Part.FUSELAGE, 0.62, 0.62, radius_m=0.02 * b, depth_m=0.0025 * b),
        DamageSpec("paint", Part.LEFT_WING, 0.5, 0.4, radius_m=0.03 * b),
        DamageSpec("scratch", Part.LEFT_WING, 0.78, 0.3, radius_m=0.025 * b),
    ]
