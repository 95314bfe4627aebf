"""Headless CPU renderer: Open3D ray casting through a distorted pinhole camera, procedural textures,
Blinn-Phong shading with a point lamp and ray-traced soft shadows, then a camera model (optical blur,
shot/read noise, JPEG).

Pixel (u, v) looks along the ray whose *distorted* projection is (u, v): distortion is applied
exactly as OpenCV's ``projectPoints`` models it (the ray is found by inverting the model per pixel),
so the truth intrinsics reproject truth 3D points onto the rendered image.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from wing_inspection.core.camera import CameraModel, look_at  # noqa: F401 - look_at is part of sim.render
from wing_inspection.core.parts import Part
from wing_inspection.sim.scene import M_BOOK, M_COIN, M_FLOOR, M_SKIN, M_STAND, M_WOOD, DroneLight, Scene, part_of_faces


@dataclass
class Render:
    """One rendered view. ``rgb [H x W x 3]`` uint8 as the camera delivers it (after JPEG when asked),
    ``depth [H x W]`` float32 z in the optical frame (m, 0 where nothing is hit), ``part [H x W]`` uint8
    (:class:`Part`), ``face [H x W]`` int64 face index (-1: no hit)."""

    rgb: np.ndarray
    depth: np.ndarray
    part: np.ndarray
    face: np.ndarray


@functools.lru_cache(maxsize=8)
def _pixel_rays_cached(key: tuple) -> np.ndarray:
    width, height, K, dist, ss = key
    K = np.array(K).reshape(3, 3)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(width)[:, None] + offs[None]).ravel()
    v = (np.arange(height)[:, None] + offs[None]).ravel()
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    xy = cv2.undistortPoints(pts, K, np.array(dist), criteria=crit).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def pixel_rays(cam: CameraModel, supersample: int = 1) -> np.ndarray:
    """Unit ray directions in the optical frame, ``[(H*ss) * (W*ss) x 3]`` row-major (sub-pixel rows)."""
    key = (cam.width, cam.height, tuple(cam.K.ravel()), tuple(cam.dist.ravel()), supersample)
    return _pixel_rays_cached(key)


class _Noise2D:
    """Smooth periodic value noise in [-1, 1] from a seeded lattice."""

    def __init__(self, seed: int, size: int = 256) -> None:
        self.size = size
        grid = np.random.default_rng(seed).uniform(-1, 1, (size, size)).astype(np.float32)
        # periodic blur: blur a 3x3 tiling and keep the middle
        tiled = cv2.GaussianBlur(np.tile(grid, (3, 3)), (0, 0), 1.0)
        self.grid = np.ascontiguousarray(tiled[size:2 * size, size:2 * size])
        self.grid /= np.abs(self.grid).max()

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        n = self.size
        x, y = np.mod(u, n), np.mod(v, n)
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        x1, y1 = (x0 + 1) % n, (y0 + 1) % n
        g = self.grid
        top = g[y0, x0] * (1 - fx) + g[y0, x1] * fx
        bot = g[y1, x0] * (1 - fx) + g[y1, x1] * fx
        return top * (1 - fy) + bot * fy


@functools.lru_cache(maxsize=4)
def _noise(seed: int) -> _Noise2D:
    return _Noise2D(seed)


@functools.lru_cache(maxsize=4)
def _marking(text: str) -> np.ndarray:
    """A registration marking as a [0, 1] ink mask, 1 = ink."""
    img = np.zeros((120, 120 * len(text) // 2 + 40), np.uint8)
    cv2.putText(img, text, (10, 100), cv2.FONT_HERSHEY_DUPLEX, 3.6, 255, 9, cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


def _sample_mask(mask: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Nearest sample of ``mask`` at normalised (u, v) in [0, 1]^2 (0 outside)."""
    h, w = mask.shape
    inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    out = np.zeros(u.shape, np.float32)
    out[inside] = mask[(v[inside] * h).astype(int), (u[inside] * w).astype(int)]
    return out


def _fade(scale_m: float, footprint_m: np.ndarray) -> np.ndarray:
    """Weight of a texture detail of size ``scale_m`` seen through a pixel of ``footprint_m``: a camera
    integrates over the pixel, so detail finer than ~2 px fades instead of aliasing."""
    return np.clip((scale_m / footprint_m - 1.0) / 1.5, 0.0, 1.0)


def _box_line(dist_m: np.ndarray, width_m: float, footprint_m: np.ndarray) -> np.ndarray:
    """Share of a pixel footprint covered by a line of ``width_m`` whose centre is ``dist_m`` away (box filter)."""
    lo = np.maximum(dist_m - footprint_m / 2, -width_m / 2)
    hi = np.minimum(dist_m + footprint_m / 2, width_m / 2)
    return np.clip((hi - lo) / footprint_m, 0.0, 1.0)


def _periodic_dist(x: np.ndarray, period: float, offset: float = 0.0) -> np.ndarray:
    m = np.mod(x - offset, period)
    return np.minimum(m, period - m)


def skin_albedo(scene: Scene, part: np.ndarray, uv: np.ndarray, pos: np.ndarray, normal: np.ndarray,
                fuselage_radius_m: float, footprint_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Linear albedo ``[N x 3]`` and specular weight ``[N]`` of the painted skin (livery, panel lines,
    rivets, registration marking, grime, and the texture-only damage), filtered over each pixel's
    ``footprint_m`` on the surface."""
    fp = np.full(len(part), 1e-6) if footprint_m is None else np.maximum(footprint_m, 1e-9)
    b = scene.span_m
    n = len(part)
    noise = _noise(scene.texture_seed)
    a_m, b_m = uv[:, 0], uv[:, 1]
    alb = np.empty((n, 3))
    fus = part == Part.FUSELAGE
    wing = (part == Part.LEFT_WING) | (part == Part.RIGHT_WING)
    tail = part == Part.TAIL
    alb[fus] = [0.80, 0.81, 0.82]
    alb[wing] = [0.60, 0.62, 0.64]
    alb[tail] = [0.78, 0.79, 0.80]
    spec = np.full(n, 0.30)
    # fuselage livery: cheatline, grey belly, cabin windows, registration marking on both sides
    if fus.any():
        theta = b_m[fus] / fuselage_radius_m
        side = np.sin(theta)
        sub = alb[fus]
        sub[(side > -0.28) & (side < -0.10)] = [0.04, 0.10, 0.35]
        sub[side < -0.72] = [0.52, 0.53, 0.55]
        a_f = a_m[fus]
        length = b * 1.05
        win = (_box_line(_periodic_dist(a_f, 0.022 * b, 0.0045 * b), 0.009 * b, fp[fus])
               * ((side > 0.12) & (side < 0.26) & (a_f > 0.17 * length) & (a_f < 0.68 * length)))
        sub = sub * (1 - win[:, None]) + win[:, None] * np.array([0.03, 0.035, 0.05])
        ink = _marking("WI-AEC")
        cos_side = np.cos(theta)
        for sgn in (1.0, -1.0):  # left side reads nose-to-tail, right side tail-to-nose
            vv = (side - 0.32) / -0.33
            uu = (a_f - 0.42 * length) / (0.30 * length)
            uu = uu if sgn > 0 else 1 - uu
            m = _sample_mask(ink, uu, vv) * ((cos_side * sgn) > 0)
            sub = sub * (1 - m[:, None]) + m[:, None] * np.array([0.05, 0.06, 0.12])
        alb[fus] = sub
    if tail.any():  # a red logo band on the fin
        t_pos = pos[tail]
        fin = (np.abs(t_pos[:, 1]) < 0.02 * b) & (t_pos[:, 2] > (scene.aircraft_center[2] + 0.09 * b))
        alb[np.flatnonzero(tail)[fin]] = [0.55, 0.04, 0.05]
    # panel lines and rivet rows, in surface coordinates
    pa, pb, lw = 0.085 * b, 0.055 * b, 0.0011 * b
    da, db = _periodic_dist(a_m, pa), _periodic_dist(b_m, pb)
    line = np.maximum(_box_line(da, lw, fp), _box_line(db, lw, fp))
    rivet_pitch, rivet_r = 0.0065 * b, 0.0007 * b
    ra = np.minimum(np.abs(da - 4 * lw), np.abs(db - 4 * lw))
    rb = np.where(np.abs(da - 4 * lw) < np.abs(db - 4 * lw), _periodic_dist(b_m, rivet_pitch), _periodic_dist(a_m, rivet_pitch))
    rivet = _box_line(np.hypot(ra, rb), 2 * rivet_r, fp) * np.minimum(1.0, 2 * rivet_r / fp)
    shade = (1 - 0.32 * line) * (1 - 0.14 * rivet)
    # grime: low-frequency blotches and streaks, a few percent
    grime = (1 + 0.045 * noise(a_m / (0.05 * b), b_m / (0.05 * b))
             + 0.02 * _fade(0.006 * b, fp) * noise(a_m / (0.006 * b) + 77, b_m / (0.03 * b)))
    alb *= (shade * grime)[:, None]
    # texture-only damage
    for dmg in scene.damages:
        if dmg.kind not in ("paint", "scratch"):
            continue
        rel = pos - dmg.center_m
        dist = np.linalg.norm(rel, axis=1)
        near = (dist < 1.3 * dmg.radius_m) & (part == int(dmg.part)) & (normal @ dmg.normal > 0.3)
        if not near.any():
            continue
        t1 = np.cross(dmg.normal, [0.0, 0.0, 1.0] if abs(dmg.normal[2]) < 0.9 else [1.0, 0.0, 0.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(dmg.normal, t1)
        x1, x2 = rel[near] @ t1, rel[near] @ t2
        idx = np.flatnonzero(near)
        if dmg.kind == "paint":
            ang = np.arctan2(x2, x1)
            edge = dmg.radius_m * (1 + 0.22 * noise(np.cos(ang) * 6 + 11, np.sin(ang) * 6 + 3))
            inside = dist[near] < edge
            grain = 0.08 * _fade(0.003 * b, fp[idx[inside]])
            speck = noise(x1[inside] / (0.003 * b), x2[inside] / (0.003 * b))
            primer = np.array([0.50, 0.52, 0.22]) * (1 + grain * speck)[:, None]
            alb[idx[inside]] = primer
            spec[idx[inside]] = 0.08
        else:
            cover = np.zeros(len(idx))
            for k, off in enumerate((-0.35, -0.05, 0.2, 0.4)):
                along = x1 * math.cos(0.3 * k) + x2 * math.sin(0.3 * k)
                across = -x1 * math.sin(0.3 * k) + x2 * math.cos(0.3 * k)
                c = _box_line(np.abs(across - off * dmg.radius_m), 0.0018 * b, fp[idx]) * (np.abs(along) < dmg.radius_m)
                cover = np.maximum(cover, c)
            alb[idx] = alb[idx] * (1 - cover[:, None]) + cover[:, None] * np.array([0.25, 0.25, 0.27])
            spec[idx] = spec[idx] * (1 - cover) + 0.7 * cover
    return np.clip(alb, 0, 1), spec


def background_albedo(scene: Scene, material: np.ndarray, face: np.ndarray, pos: np.ndarray,
                      footprint_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Linear albedo and specular weight of floor, stand and clutter, filtered over ``footprint_m``."""
    fp = np.full(len(face), 1e-6) if footprint_m is None else np.maximum(footprint_m, 1e-9)
    b = scene.span_m
    noise = _noise(scene.texture_seed + 1)
    x, y, z = pos[:, 0], pos[:, 1], pos[:, 2]
    alb = scene.face_color[face].copy()
    spec = np.zeros(len(face))
    fl = material == M_FLOOR
    if fl.any():
        fx, fy, f = x[fl], y[fl], fp[fl]
        concrete = (1 + 0.22 * _fade(0.09 * b, f) * noise(fx / (0.09 * b), fy / (0.09 * b))
                    + 0.12 * _fade(0.012 * b, f) * noise(fx / (0.012 * b) + 40, fy / (0.012 * b))
                    + 0.08 * _fade(0.004 * b, f) * noise(fx / (0.004 * b) + 90, fy / (0.004 * b)))
        joint = np.maximum(_box_line(_periodic_dist(fx, 0.6 * b), 0.004 * b, f),
                           _box_line(_periodic_dist(fy, 0.6 * b), 0.004 * b, f))
        sub = alb[fl] * concrete[:, None] * scene.floor_tint
        sub *= (1 - 0.55 * joint)[:, None]
        safety = _box_line(np.abs(fy - 0.95 * b), 0.04 * b, f)
        sub = sub * (1 - safety[:, None]) + safety[:, None] * np.array([0.65, 0.5, 0.02])
        alb[fl] = sub
        spec[fl] = 0.04
    wd = material == M_WOOD
    if wd.any():
        amp = 0.18 * _fade(0.004 * b, fp[wd])
        wobble = 3 * noise(x[wd] / (0.02 * b), z[wd] / (0.02 * b))
        grain = 1 - amp + amp * np.sin(2 * np.pi * ((x[wd] + 0.5 * y[wd]) / (0.004 * b) + wobble))
        alb[wd] *= grain[:, None]
    bk = material == M_BOOK
    if bk.any():
        print_ = 1 + 0.25 * _fade(0.004 * b, fp[bk]) * noise(x[bk] / (0.004 * b) + 5, y[bk] / (0.004 * b) + z[bk] / (0.004 * b))
        alb[bk] *= print_[:, None]
        spec[bk] = 0.1
    cn = material == M_COIN
    spec[cn] = 0.8
    st = material == M_STAND
    spec[st] = 0.2
    return np.clip(alb, 0, 1), spec


def _drone_lamp(scene: Scene, lamp: DroneLight, R: np.ndarray, t: np.ndarray, pos: np.ndarray, normal: np.ndarray,
               view: np.ndarray, albedo: np.ndarray, spec_w: np.ndarray, eps: float) -> np.ndarray:
    """Linear radiance that the camera's own lamp adds (Blinn-Phong, inverse-square falloff, hard shadows)."""
    lamp_w = R.T @ (np.asarray(lamp.offset_m, float) - t)
    to_l = lamp_w - pos
    dist_l = np.linalg.norm(to_l, axis=1)
    ldir = to_l / dist_l[:, None]
    rays = np.concatenate([pos + normal * eps, ldir], 1).astype(np.float32)
    lit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() >= dist_l - eps
    irr = lit * lamp.intensity * (lamp.reference_distance_m / dist_l) ** 2
    ndl = np.clip(np.einsum("nd,nd->n", normal, ldir), 0, None)
    half = ldir - view
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    ndh = np.clip(np.einsum("nd,nd->n", normal, half), 0, None)
    return albedo * (0.85 * ndl * irr)[:, None] + (spec_w * ndh**60 * irr * 0.9)[:, None]


def render(scene: Scene, cam: CameraModel, cam_from_world: np.ndarray, rng: np.random.Generator, *,
           fuselage_radius_m: float, sensor_noise: bool = True, jpeg_quality: int | None = 92,
           blur_sigma_px: float = 0.6, exposure: float = 1.0, drone_light: DroneLight | None = None) -> Render:
    """Render ``scene`` seen by ``cam`` at ``cam_from_world`` (4x4), lit by the hangar lamp and, when given, the
    ``drone_light`` that the camera carries."""
    H, W = cam.height, cam.width
    dirs_cam = pixel_rays(cam)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    center = -R.T @ t
    dirs = dirs_cam @ R
    rays = np.concatenate([np.broadcast_to(center, dirs.shape), dirs], 1).astype(np.float32)
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t_hit)
    prim[~ok] = -1
    idx = np.flatnonzero(ok)
    face = prim[idx]
    bary = hit["primitive_uvs"].numpy()[idx].astype(np.float64)
    w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)
    tri = scene.mesh.faces[face]
    pos = center + dirs[idx] * t_hit[idx, None].astype(np.float64)
    normal = np.einsum("nk,nkd->nd", w, scene.vertex_normals[tri])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    view = dirs[idx]
    flip = np.einsum("nd,nd->n", normal, view) > 0
    normal[flip] *= -1
    material = scene.face_material[face]
    # size of the pixel on the surface (m): range / focal length, stretched by the incidence angle
    incidence = np.abs(np.einsum("nd,nd->n", normal, view))
    footprint = t_hit[idx].astype(np.float64) / cam.fx / np.maximum(incidence, 0.3)
    albedo = np.zeros((len(idx), 3))
    spec_w = np.zeros(len(idx))
    skin = material == M_SKIN
    if skin.any():
        uv = np.einsum("nk,nkd->nd", w[skin], scene.mesh.surface_uv[tri[skin]])
        a, s = skin_albedo(scene, scene.mesh.face_part[face[skin]], uv, pos[skin], normal[skin], fuselage_radius_m,
                           footprint[skin])
        albedo[skin], spec_w[skin] = a, s
    if (~skin).any():
        a, s = background_albedo(scene, material[~skin], face[~skin], pos[~skin], footprint[~skin])
        albedo[~skin], spec_w[~skin] = a, s
    # lamp: inverse-square falloff normalised at the aircraft; soft shadows from a few fixed points on
    # the lamp's disc (the same for every pixel, so a penumbra sits at the same place in every view)
    light = scene.light
    eps = 1e-4 * scene.span_m
    offsets = [np.zeros(3)]
    if light.radius_m:
        offsets = [light.radius_m * np.array([math.cos(a), math.sin(a), 0.3 * math.sin(2 * a)])
                   for a in np.linspace(0, 2 * math.pi, 5, endpoint=False)]
    vis = np.zeros(len(idx))
    for off in offsets:
        to_s = light.position + off - pos
        dist_s = np.linalg.norm(to_s, axis=1)
        srays = np.concatenate([pos + normal * eps, to_s / dist_s[:, None]], 1).astype(np.float32)
        th = scene.raycaster.cast_rays(o3d.core.Tensor(srays))["t_hit"].numpy()
        vis += th >= dist_s - eps  # blockers beyond the lamp do not count
    vis /= len(offsets)
    to_l = light.position - pos
    dist_l = np.linalg.norm(to_l, axis=1)
    ldir = to_l / dist_l[:, None]
    ref = np.linalg.norm(light.position - scene.aircraft_center)
    atten = light.intensity * (ref / dist_l) ** 2
    ndl = np.clip(np.einsum("nd,nd->n", normal, ldir), 0, None)
    half = ldir - view
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    ndh = np.clip(np.einsum("nd,nd->n", normal, half), 0, None)
    direct = vis * atten * (drone_light.hangar_share if drone_light is not None else 1.0)
    color = albedo * (light.ambient + 0.85 * ndl * direct)[:, None] + (spec_w * ndh**60 * direct * 0.9)[:, None]
    if drone_light is not None:
        color += _drone_lamp(scene, drone_light, R, t, pos, normal, view, albedo, spec_w, eps)
    img = np.zeros((H * W, 3))
    img[:] = [0.05, 0.055, 0.06]  # hangar walls far away
    wall = np.flatnonzero(~ok)
    if len(wall):
        img[wall] *= (1 + 0.6 * np.clip(dirs[wall, 2], 0, 1))[:, None]
    img[idx] = color * exposure
    srgb = np.clip(img, 0, 1) ** (1 / 2.2)
    srgb = srgb.reshape(H, W, 3).astype(np.float32)
    if blur_sigma_px > 0:
        srgb = cv2.GaussianBlur(srgb, (0, 0), blur_sigma_px)
    dn = srgb * 255.0
    if sensor_noise:
        dn = dn + rng.normal(0, 1, dn.shape) * np.sqrt(0.8 + 0.03 * dn)
    rgb = np.clip(np.round(dn), 0, 255).astype(np.uint8)
    if jpeg_quality:
        ok_enc, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = np.zeros(H * W, np.float32)
    depth[idx] = (t_hit[idx] * dirs_cam[idx, 2]).astype(np.float32)
    part = part_of_faces(scene, prim).reshape(H, W)
    part[~ok.reshape(H, W)] = 0
    return Render(rgb=rgb, depth=depth.reshape(H, W), part=part, face=prim.reshape(H, W))
