"""Photometric refinement: the skin's shape where stereo saw no texture, from its shading under the drones' lamp.

An inspection drone carries its own light, fixed to its camera. As the drone moves, the lamp lights each patch
of skin from another direction and distance, and the patch's brightness follows its normal (Lambert). Per surface
sample ``p`` seen in views ``k``, with the lamp at ``L_k`` (known in each camera's frame):

    I_k = b + E_k * (g . l_k),   l_k = (L_k - p) / |L_k - p|,   E_k = |L_k - p|^-2,   g = albedo * normal

``I_k`` the linearised grey value, ``b`` what does not move with the lamp (ambient, the hangar's lamps; one offset
per sample). Four unknowns per sample from every view that sees it, by iteratively reweighted least squares
(Huber), with the lamp's highlight (the mirror direction near the camera) and saturated pixels left out.

The normals then bend the stereo surface: each sample moves by ``h`` along the stereo surface's normal so that
the step to each neighbour is perpendicular to the mean of their photometric normals (a screened Poisson
problem per part, solved sparse), held near stereo by a weight that is strong where stereo measured texture and
weak on fills, so a dent that stereo carried over from the panel lines comes back, and slow bias of the shading
model does not bend the part. Samples that the fit measured count as measured points (confidence
``photometric_confidence``) where their neighbourhood is measured too (``photometric_min_coverage``: a shaded
patch amid unfitted samples gets its heights from the fills around it, such as a hole fill cutting under a nose
cone's curve) and not on the masks' visual hull alone (it lies outside the skin, and shading sampled there
agrees with it); the rest of the cloud is unchanged. Flights without a lamp skip this stage
(``photometric`` off).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.dense.hull import HULL_CONFIDENCE


@dataclass(frozen=True)
class PhotometricConfig:
    """Options of the photometric step (ROS parameters of dense_node, ``config/dense_node.yaml``)."""

    photometric: bool = field(default=False, metadata={
        "help": "refine the skin's shape from its shading under the drones' own lamp (flights with a drone light; "
                "see core/dense/photometric.py)"})
    lamp_offset: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={
        "help": "the lamp's position in the camera optical frame, in the poses' units (0 0 0: a ring light at the lens)"})
    photometric_gamma: float = field(default=2.2, metadata={"help": "camera response: linear = (value / 255)^gamma"})
    photometric_spacing: float = field(default=2.0, metadata={"help": "photometric samples: one per this many fusion voxels"})
    photometric_min_views: int = field(default=8, metadata={"help": "fewest views a photometric sample is fitted from"})
    photometric_max_incidence_deg: float = field(default=75.0, metadata={
        "help": "views that see the skin more obliquely than this are left out (deg from the normal)"})
    photometric_highlight_deg: float = field(default=15.0, metadata={
        "help": "views whose lamp-camera half vector lies within this angle of the normal see the lamp's highlight "
                "and are left out (deg)"})
    photometric_min_spread: float = field(default=0.08, metadata={
        "help": "least spread of a sample's lamp directions (standard deviation of the unit vectors, second axis)"})
    photometric_max_tilt_deg: float = field(default=45.0, metadata={
        "help": "a fitted normal further than this from the stereo surface's is refused (deg)"})
    photometric_max_residual: float = field(default=0.08, metadata={
        "help": "largest RMS shading residual of a good fit, relative to the albedo"})
    photometric_stereo_weight: float = field(default=0.1, metadata={
        "help": "how strongly the refined surface keeps to stereo where stereo measured texture (per neighbour step)"})
    photometric_fill_weight: float = field(default=0.01, metadata={
        "help": "the same on stereo's fills of textureless skin: lower lets the shading shape wider dents"})
    photometric_confidence: float = field(default=0.6, metadata={
        "help": "confidence given to the points the shading measured (0..1)"})
    photometric_min_coverage: float = field(default=0.85, metadata={
        "help": "a shaded sample counts as measured only where this share of the samples within "
                "photometric_coverage_radius is measured (by the shading or by stereo): heights integrated over a "
                "patch with gaps rest on the fills in the gaps (0: off)"})
    photometric_coverage_radius: float = field(default=9.0, metadata={
        "help": "radius of the coverage share above, in photometric samples (spacing)"})


_CHUNK = 20000   # samples fitted at a time (memory ~ views x chunk x 40 bytes)


@dataclass
class PhotometricFit:
    """Per sample: photometric ``normal [N x 3]`` (NaN where not fitted), ``albedo``, ``offset`` (b), views used,
    RMS residual relative to the albedo, and whether the fit is good enough to measure with (``ok``)."""

    normal: np.ndarray
    albedo: np.ndarray
    offset: np.ndarray
    views: np.ndarray
    residual: np.ndarray
    ok: np.ndarray


def _grid_samples(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(sample index of each point, sample centres): one sample per occupied cell of ``spacing``."""
    keys = np.floor(points / spacing).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = int(inv.max()) + 1 if len(inv) else 0
    cnt = np.bincount(inv, minlength=n).astype(float)
    centres = np.stack([np.bincount(inv, points[:, d], n) for d in range(3)], 1) / cnt[:, None]
    return inv, centres


def _pca_normals(points: np.ndarray, orient: np.ndarray, k: int = 16) -> np.ndarray:
    from scipy.spatial import cKDTree

    k = min(k, len(points))
    _, nn = cKDTree(points).query(points, k=k, workers=-1)
    nb = points[nn] - points[nn].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    n *= np.where(np.einsum("nd,nd->n", n, orient) < 0, -1.0, 1.0)[:, None]
    return n


def linear_greys(views, gamma: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per view name: its grey image (uint8) and the same linearised by the camera response (float32)."""
    lut = ((np.arange(256) / 255.0) ** gamma).astype(np.float32)
    out = {}
    for v in views:
        grey = cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY)
        out[v.name] = (grey, lut[grey])
    return out


def sample_shading(points: np.ndarray, normals: np.ndarray, views, depth_maps: dict, lamp_offset: np.ndarray,
                   gamma: float, depth_tol: float, max_incidence_deg: float = 75.0, greys: dict | None = None):
    """Linearised grey value ``I [V x N]`` (NaN: not seen), lamp direction ``l [V x N x 3]``, inverse-square
    irradiance ``E [V x N]`` and view direction ``v [V x N x 3]`` of every sample in every view whose depth map
    (the stereo surface, fills included) puts the sample in front. ``greys``: :func:`linear_greys` of the views
    (computed here when not given)."""
    V, N = len(views), len(points)
    I = np.full((V, N), np.nan, np.float32)
    Ldir = np.zeros((V, N, 3), np.float32)
    Vdir = np.zeros((V, N, 3), np.float32)
    E = np.zeros((V, N), np.float32)
    cos_max = np.cos(np.radians(max_incidence_deg))
    greys = greys if greys is not None else linear_greys(views, gamma)
    for k, v in enumerate(views):
        dm = depth_maps.get(v.name)
        if dm is None:
            continue
        uv, z = v.project(points)
        h, w = v.shape
        ok = (z > 0) & np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        ui = np.clip(np.round(np.nan_to_num(uv)).astype(int), 0, [w - 1, h - 1])
        d = np.asarray(dm.depth)[ui[:, 1], ui[:, 0]]
        ok &= np.isfinite(d) & (np.abs(d - z) < depth_tol + 0.004 * z)
        C = v.center
        to_c = C - points
        dist_c = np.linalg.norm(to_c, axis=1)
        vd = to_c / dist_c[:, None]
        ok &= np.einsum("nd,nd->n", vd, normals) > cos_max
        lamp = v.R.T @ (lamp_offset - v.t)
        to_l = lamp - points
        dist_l = np.linalg.norm(to_l, axis=1)
        grey, lin = greys[v.name]
        ok &= grey[ui[:, 1], ui[:, 0]] < 250
        m = np.flatnonzero(ok)
        if not len(m):
            continue
        val = cv2.remap(lin, uv[m, 0].astype(np.float32).reshape(-1, 1), uv[m, 1].astype(np.float32).reshape(-1, 1),
                        cv2.INTER_LINEAR).ravel()
        I[k, m] = val
        Ldir[k, m] = to_l[m] / dist_l[m, None]
        Vdir[k, m] = vd[m]
        E[k, m] = 1.0 / dist_l[m] ** 2
    return I, Ldir, E, Vdir


def fit_shading(I: np.ndarray, Ldir: np.ndarray, E: np.ndarray, Vdir: np.ndarray, prior_normals: np.ndarray,
                min_views: int, highlight_deg: float, max_residual: float, iterations: int = 5,
                min_spread: float = 0.08, max_tilt_deg: float = 45.0) -> PhotometricFit:
    """Per sample, ``I = b + E (g . l)`` by IRLS (Huber at 1.5 robust sigma), highlights left out (see the module
    doc). ``ok``: at least ``min_views`` samples kept, lamp directions spread by at least ``min_spread`` (the
    standard deviation of their unit vectors across the second axis), a normal within ``max_tilt_deg`` of the
    prior, and an RMS residual below ``max_residual`` of the albedo."""
    V, N = I.shape
    seen = np.isfinite(I)
    scale = np.nanmedian(np.where(seen, E, np.nan)) if seen.any() else 1.0
    En = np.where(seen, E / max(float(scale), 1e-30), 0.0)
    A = np.concatenate([seen[..., None].astype(np.float32), (En[..., None] * Ldir)], 2)   # V x N x 4
    y = np.where(seen, I, 0.0)
    w = seen.astype(np.float64)
    n_est = prior_normals.copy()
    cos_hl = np.cos(np.radians(highlight_deg))
    x = np.zeros((N, 4))
    for _ in range(iterations):
        half = Ldir + Vdir
        half /= np.maximum(np.linalg.norm(half, axis=2, keepdims=True), 1e-9)
        hl = np.einsum("vnd,nd->vn", half, n_est) > cos_hl
        ww = w * ~hl
        M = np.einsum("vn,vni,vnj->nij", ww, A, A) + 1e-9 * np.eye(4)
        r = np.einsum("vn,vni,vn->ni", ww, A, y)
        x = np.linalg.solve(M, r[..., None])[..., 0]
        res = np.where(seen, y - np.einsum("vni,ni->vn", A, x), np.nan)
        sig = 1.4826 * np.nanmedian(np.abs(np.where(ww > 0, res, np.nan)), axis=0) + 1e-6
        w = np.where(seen, 1.0 / np.maximum(1.0, np.abs(res) / (1.5 * sig)), 0.0)
        g = x[:, 1:]
        gn = np.linalg.norm(g, axis=1)
        n_new = g / np.maximum(gn, 1e-12)[:, None]
        n_est = np.where((gn > 0)[:, None], n_new, n_est)
    used = (ww > 0).sum(0)
    albedo = np.linalg.norm(x[:, 1:], axis=1)
    rms = np.sqrt(np.nansum(np.where(ww > 0, res, 0.0) ** 2, axis=0) / np.maximum(used, 1))
    rel = rms / np.maximum(albedo * np.median(En[En > 0]) if (En > 0).any() else albedo, 1e-9)
    # spread of the lamp directions actually used: the smallest eigenvalue of their scatter
    Lw = Ldir * (ww > 0)[..., None]
    cov = np.einsum("vni,vnj->nij", Lw, Lw) / np.maximum(used, 1)[:, None, None]
    mean = Lw.sum(0) / np.maximum(used, 1)[:, None]
    cov -= np.einsum("ni,nj->nij", mean, mean)
    spread = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, 1], 0, None))   # second-smallest: two tilt axes
    ok = ((used >= min_views) & (albedo > 0) & (rel < max_residual) & (spread > min_spread)
          & (np.einsum("nd,nd->n", n_est, prior_normals) > np.cos(np.radians(max_tilt_deg))))
    n_out = np.where(ok[:, None], n_est, np.nan)
    return PhotometricFit(n_out, albedo, x[:, 0], used, rel, ok)


def integrate_normals(points: np.ndarray, stereo_normals: np.ndarray, photo_normals: np.ndarray, ok: np.ndarray,
                      anchor: np.ndarray, k: int = 8, max_edge: float = np.inf) -> np.ndarray:
    """Heights ``h`` along ``stereo_normals`` that make the surface's steps perpendicular to the photometric
    normals (where ``ok``; elsewhere the steps keep the stereo shape), with ``anchor`` weights pulling h to 0:
    least squares over a k-nearest-neighbour graph (sparse, direct)."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve
    from scipy.spatial import cKDTree

    N = len(points)
    if N < 3:
        return np.zeros(N)
    d, nn = cKDTree(points).query(points, k=min(k + 1, N), workers=-1)
    i = np.repeat(np.arange(N), nn.shape[1] - 1)
    j = nn[:, 1:].ravel()
    dd = d[:, 1:].ravel()
    keep = (i < j) & np.isfinite(dd) & (dd <= max_edge)
    i, j = i[keep], j[keep]
    both = ok[i] & ok[j]
    nbar = np.where(both[:, None], np.nan_to_num(photo_normals[i]) + np.nan_to_num(photo_normals[j]),
                    stereo_normals[i] + stereo_normals[j])
    nbar /= np.maximum(np.linalg.norm(nbar, axis=1, keepdims=True), 1e-12)
    step = np.einsum("nd,nd->n", points[j] - points[i], nbar)
    ci = -np.einsum("nd,nd->n", stereo_normals[i], nbar)
    cj = np.einsum("nd,nd->n", stereo_normals[j], nbar)
    we = np.where(both, 1.0, 0.3)
    rows = np.arange(len(i))
    A = coo_matrix((np.concatenate([we * ci, we * cj]), (np.concatenate([rows, rows]), np.concatenate([i, j]))),
                   shape=(len(i), N)).tocsr()
    rhs = -we * step
    M = (A.T @ A + diags(anchor ** 2)).tocsc()
    return np.asarray(spsolve(M, A.T @ rhs))


def coverage_share(points: np.ndarray, covered: np.ndarray, radius: float) -> np.ndarray:
    """Per point: the share of the points within ``radius`` (itself included) that are ``covered``."""
    from scipy.spatial import cKDTree

    if not covered.any():
        return np.zeros(len(points))
    if radius <= 0:
        return covered.astype(float)
    everyone = cKDTree(points).query_ball_point(points, radius, return_length=True, workers=-1)
    mine = cKDTree(points[covered]).query_ball_point(points, radius, return_length=True, workers=-1)
    return mine / np.maximum(everyone, 1)


def refine_with_lamp(cloud: LabelledCloud, views, depth_maps: dict, cfg: PhotometricConfig, voxel: float,
                     min_ncc: float = 0.5, log=print) -> tuple[LabelledCloud, dict]:
    """The photometric step on a fused ``cloud`` (see the module doc); points of confidence ``min_ncc`` or more
    are stereo's measurements. Returns the refined cloud and its figures."""
    stats = {"samples": 0, "measured": 0}
    if not len(cloud) or cloud.parts is None or voxel <= 0:
        return cloud, stats
    skin = np.flatnonzero(cloud.parts > 0)
    if len(skin) < 50:
        return cloud, stats
    spacing = cfg.photometric_spacing * voxel
    inv, centres = _grid_samples(cloud.points[skin], spacing)
    part_of = np.zeros(len(centres), np.int64)
    np.maximum.at(part_of, inv, cloud.parts[skin].astype(np.int64))
    orient = np.zeros_like(centres)
    np.add.at(orient, inv, np.nan_to_num(cloud.normals[skin]) if cloud.normals is not None else 0.0)
    conf = np.zeros(len(centres))
    if cloud.confidence is not None:
        np.maximum.at(conf, inv, cloud.confidence[skin].astype(float))
    m = _pca_normals(centres, orient)
    fits = []
    greys = linear_greys(views, cfg.photometric_gamma)   # once, not once per chunk
    for c0 in range(0, len(centres), _CHUNK):
        sl = slice(c0, c0 + _CHUNK)
        I, Ldir, E, Vdir = sample_shading(centres[sl], m[sl], views, depth_maps, np.asarray(cfg.lamp_offset, float),
                                          cfg.photometric_gamma, 3.0 * spacing, cfg.photometric_max_incidence_deg,
                                          greys)
        fits.append(fit_shading(I, Ldir, E, Vdir, m[sl], cfg.photometric_min_views, cfg.photometric_highlight_deg,
                                cfg.photometric_max_residual, min_spread=cfg.photometric_min_spread,
                                max_tilt_deg=cfg.photometric_max_tilt_deg))
    fit = PhotometricFit(*[np.concatenate([getattr(f, k) for f in fits]) for k in PhotometricFit.__dataclass_fields__])
    measured = conf >= min_ncc
    h = np.zeros(len(centres))
    # the anchor: strong where stereo measured texture, weak on fills; in units of one edge's weight
    anchor = np.where(measured, cfg.photometric_stereo_weight, cfg.photometric_fill_weight)
    anchor = np.where(fit.ok, anchor, np.maximum(anchor, cfg.photometric_stereo_weight))
    for part in np.unique(part_of):
        sel = np.flatnonzero(part_of == part)
        if len(sel) < 10:
            continue
        h[sel] = integrate_normals(centres[sel], m[sel], fit.normal[sel], fit.ok[sel], anchor[sel],
                                   max_edge=3.0 * spacing)
    # integrated heights rest on what surrounds them: a shaded sample beside gaps of the fit sits on the fills;
    # on the masks' visual hull (which lies outside the skin) the shading is sampled off the skin and agrees
    # with where it was sampled, so it measures nothing there
    on_hull = 1.02 * HULL_CONFIDENCE * min_ncc
    shaded = fit.ok & (conf > on_hull)
    good_sample = shaded & (coverage_share(centres, shaded | measured, cfg.photometric_coverage_radius * spacing)
                            >= cfg.photometric_min_coverage)
    # each skin point moves with its own sample
    pts = cloud.points.copy()
    pts[skin] += h[inv, None] * m[inv]
    good = good_sample[inv]
    if cloud.confidence is not None:
        good &= cloud.confidence[skin] > on_hull
    normals = None if cloud.normals is None else cloud.normals.copy()
    if normals is not None:
        normals[skin[good]] = fit.normal[inv[good]].astype(normals.dtype)
    confidence = None if cloud.confidence is None else cloud.confidence.copy()
    if confidence is not None:
        confidence[skin[good]] = np.maximum(confidence[skin[good]], cfg.photometric_confidence).astype(confidence.dtype)
    out = LabelledCloud(pts, cloud.colors, normals, cloud.parts, cloud.views, confidence, dict(cloud.extra))
    stats = {"samples": int(len(centres)), "measured": int(good_sample.sum()), "fitted": int(fit.ok.sum()),
             "measured_share": round(float(good_sample.mean()), 3),
             "median_views": float(np.median(fit.views[fit.ok])) if fit.ok.any() else 0.0,
             "median_shift_voxels": round(float(np.median(np.abs(h[fit.ok]))) / voxel, 3) if fit.ok.any() else 0.0,
             "p99_shift_voxels": round(float(np.percentile(np.abs(h), 99)) / voxel, 3)}
    log(f"photometric: {stats['measured']} of {stats['samples']} samples measured from the lamp's shading")
    return out, stats
