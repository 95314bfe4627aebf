"""Hull fills: what holes stay after the hole fills take the depth where the ray enters the visual hull of every
view's mask (Laurentini 1994), for a hole whose rim of confirmed depths the hull meets (silhouette and stereo
together: Esteban and Schmitt 2004). :func:`hull_depth` searches the hull; :class:`HullFilling` is the
reconstructor's part."""

from __future__ import annotations

import cv2
import numpy as np

from wing_inspection.core.dense.views import DenseView, normals_from_depth

HULL_CONFIDENCE = 0.1   # the confidence of a hull fill, as a share of min_ncc (below any other fill's)


def hole_components(holes: np.ndarray, known: np.ndarray, label: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Connected holes of one part each (>= 30 px; 0: none) and their rims (the part's ``known`` pixels within
    3 px of a hole, labelled with its number), and how many holes were numbered."""
    comp = np.zeros(holes.shape, np.int32)
    rim = np.zeros(holes.shape, np.int32)
    n_comp = 0
    for k in np.unique(label[holes]):
        n, cc, stats, _ = cv2.connectedComponentsWithStats((holes & (label == k)).astype(np.uint8),
                                                           connectivity=8)
        big = stats[:, cv2.CC_STAT_AREA] >= 30                                 # not the scattered pixels
        big[0] = False
        cc = np.where(big[cc], cc + n_comp, 0).astype(np.int32)
        grown = cv2.dilate(cc.astype(np.float32), np.ones((7, 7), np.uint8)).astype(np.int32)
        comp += cc
        rim += np.where(known & (label == k), grown, 0)
        n_comp += n - 1
    return comp, rim, n_comp


class HullFilling:
    """Hull fills (needs ``views``, ``cfg``, ``depth_maps``, ``device``, ``_roi``, ``_inner_dist``, ``_sil_stack``)."""

    def _inner(self, j: int) -> np.ndarray:
        """View ``j``'s mask pixels' distance (px) to the nearest pixel outside the mask (0 outside), cached."""
        if j not in self._inner_dist:
            m = np.pad(self.views[j].label > 0, 1).astype(np.uint8)             # the image border bounds it
            self._inner_dist[j] = cv2.distanceTransform(m, cv2.DIST_L2, 5)[1:-1, 1:-1]
        return self._inner_dist[j]

    def _silhouettes(self) -> tuple:
        """The views with masks and :func:`silhouette_stack` of their :meth:`_inner` maps, cached until a view
        with a mask is added."""
        sil = tuple(j for j, w in enumerate(self.views) if w.label is not None)
        if self._sil_stack is None or self._sil_stack[0] != sil:
            self._sil_stack = (sil, silhouette_stack([self._inner(j) for j in sil], self.device))
        return self._sil_stack

    def _hull_fill(self, i: int, support: np.ndarray) -> None:
        """Fill view ``i``'s remaining holes (after :meth:`_fill_holes`) from the visual hull of the masks.

        A skin with no texture and no measured depth nearby (the grey belly under the cheat line, which the
        orbits see only from above and at 50-80 deg) still has a silhouette in every view: the hull of the masks
        touches a convex skin along each view's contour, so with views all around it lies within about a
        millimetre of it. Over a concavity or a flat skin seen from one side it does not (a roof over the
        wing), so a hole takes the hull's depths only where they meet the hole's rim of confirmed measured depths
        (``support``) within ``hull_rim_rel``."""
        dm, v, cfg = self.depth_maps[i], self.views[i], self.cfg
        roi = self._roi(v)
        if not roi.any():
            return
        # everything on the ROI's bounding box (+ the rims' reach)
        rows, cols = np.nonzero(roi.any(1))[0], np.nonzero(roi.any(0))[0]
        y0, y1 = max(rows[0] - 4, 0), min(rows[-1] + 5, v.shape[0])
        x0, x1 = max(cols[0] - 4, 0), min(cols[-1] + 5, v.shape[1])
        crop = np.s_[y0:y1, x0:x1]
        roi, sup = roi[crop], support[crop]
        label = v.label[crop] if v.label is not None else roi.astype(np.uint8)
        # every pixel without a confirmed depth or a fill from one: a measured depth that no other view confirms is
        # most likely a wrong match (on the belly nine in ten are), and the final check would drop it
        known = np.isfinite(sup)
        filled = (np.isfinite(dm.depth[crop]) & ~dm.measured[crop] if dm.measured is not None
                  else np.zeros_like(known))
        holes = roi & ~known & ~filled
        if holes.sum() < 10 or not known.any():
            return
        # the nearest confirmed depth (OpenCV labels each zero pixel in raster order: 5x faster than scipy's)
        _, nearest = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        prior = sup[known][np.maximum(nearest, 1) - 1]
        comp, rim, n_comp = hole_components(holes, known, label)
        sil, stack = self._silhouettes()

        def hull_at(ys, xs, p):
            return hull_depth(v, ys + y0, xs + x0, [self.views[j] for j in sil], stack,
                              (1 - cfg.hull_search_rel) * p, (1 + cfg.hull_search_rel) * p, cfg.hull_max_outside,
                              self.device)

        # a hole takes the hull where at least half of its rim agrees with it (every sixth rim pixel is asked)
        yy, xx = np.ogrid[:roi.shape[0], :roi.shape[1]]
        ry, rx = np.nonzero((rim > 0) & ((yy + xx) % 3 == 0) & (yy % 2 == 0))
        ids = rim[ry, rx]
        gap = np.abs(hull_at(ry, rx, sup[ry, rx]) - sup[ry, rx])
        n_rim = np.bincount(ids, minlength=n_comp + 1)
        good = (n_rim >= 4) & (np.bincount(ids, gap <= cfg.hull_rim_rel * sup[ry, rx], minlength=n_comp + 1)
                               >= 0.5 * n_rim)                                   # NaN: no agreement
        good[0] = False
        got = _hull_on_holes(good[comp], prior, hull_at, cfg.hull_rim_rel)
        if got is None:
            return
        add, hull = got
        full = np.zeros(v.shape, bool)
        full[crop] = add
        self._apply_hull(i, full, hull[add])
        self.log(f"hull {v.name}: {int(full.sum())} of {int(holes.sum())} px without a confirmed depth")

    def _apply_hull(self, i: int, full: np.ndarray, depths: np.ndarray) -> None:
        """View ``i`` takes the hull's ``depths`` at the pixels ``full``; its normals follow there."""
        dm, v = self.depth_maps[i], self.views[i]
        dm.depth = dm.depth.copy()
        dm.depth[full] = depths
        if dm.measured is not None:
            dm.measured = dm.measured & ~full
        # normals where the depths changed (and their neighbours), from the box around them
        ay, ax = np.nonzero(full)
        by0, by1, bx0, bx1 = max(ay.min() - 2, 0), ay.max() + 3, max(ax.min() - 2, 0), ax.max() + 3
        part = np.full(v.shape, np.nan, np.float32)
        part[by0:by1, bx0:bx1] = dm.depth[by0:by1, bx0:bx1]
        near = cv2.dilate(full.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        dm.normal = dm.normal.copy()
        dm.normal[near] = normals_from_depth(part, v)[near]
        dm.confidence = np.where(full, HULL_CONFIDENCE * self.cfg.min_ncc, dm.confidence).astype(np.float32)


def _hull_on_holes(take: np.ndarray, prior: np.ndarray, hull_at, rim_rel: float):
    """The hull's depths on the pixels ``take`` (the holes whose rims agree with it): searched on every third
    pixel (it is smooth) around the ``prior`` depths, bilinear between, and searched per pixel where the
    interpolation may err by more than a tenth of ``rim_rel``. Returns (the pixels that got one, the depths) or
    None."""
    yy, xx = np.ogrid[:take.shape[0], :take.shape[1]]
    grid = take & (yy % 3 == 0) & (xx % 3 == 0)
    ys, xs = np.nonzero(grid)
    if not len(ys):
        return None
    g = np.full(take.shape, np.nan, np.float32)
    g[ys, xs] = hull_at(ys, xs, prior[ys, xs])
    have = np.isfinite(g)
    tent = np.array([1 / 3, 2 / 3, 1.0, 2 / 3, 1 / 3], np.float32)
    w = cv2.sepFilter2D(have.astype(np.float32), -1, tent, tent, borderType=cv2.BORDER_CONSTANT)
    num = cv2.sepFilter2D(np.where(have, g, 0), -1, tent, tent, borderType=cv2.BORDER_CONSTANT)
    add = take & (w > 0)
    if not add.any():
        return None
    hull = np.where(add, num / np.maximum(w, 1e-6), np.nan).astype(np.float32)
    # bilinear interpolation between samples 3 px apart errs by about an eighth of their second difference:
    # where that may pass a tenth of the rim tolerance (a skin seen edge-on, the end of a hole at a contour)
    # the pixel gets its own hull depth
    G = g[::3, ::3]
    curv = np.full(G.shape, np.nan, np.float32)
    curv[:, 1:-1] = np.abs(G[:, 2:] - 2 * G[:, 1:-1] + G[:, :-2])
    curv[1:-1] = np.fmax(curv[1:-1], np.abs(G[2:] - 2 * G[1:-1] + G[:-2]))
    sharp = ~(curv / 8 <= rim_rel / 10 * G)                                     # NaN (no neighbours): sharp
    ny = np.minimum((np.arange(take.shape[0]) + 1) // 3, G.shape[0] - 1)
    nx = np.minimum((np.arange(take.shape[1]) + 1) // 3, G.shape[1] - 1)
    ys, xs = np.nonzero(add & ~grid & sharp[ny[:, None], nx[None, :]])
    if len(ys):
        hull[ys, xs] = hull_at(ys, xs, hull[ys, xs])
        add &= np.isfinite(hull)
    return add, hull



def silhouette_stack(inner: list[np.ndarray], device: str):
    """The views' ``inner`` distance maps stacked into one flat int16 tensor (padded to the largest view), its
    (height, width), and each view's (width, height): what :func:`hull_depth` reads."""
    import torch

    H = max(d.shape[0] for d in inner)
    W = max(d.shape[1] for d in inner)
    dist = torch.zeros(len(inner), H, W, dtype=torch.int16, device=device)
    for m, d in enumerate(inner):
        dist[m, :d.shape[0], :d.shape[1]] = torch.from_numpy(np.minimum(d, 32767).astype(np.int16)).to(device)
    size = torch.tensor([[d.shape[1], d.shape[0]] for d in inner], dtype=torch.float32, device=device)
    return dist.reshape(-1), (H, W), size


def hull_depth(v: DenseView, ys: np.ndarray, xs: np.ndarray, views: list[DenseView], stack, lo: np.ndarray,
                hi: np.ndarray, max_outside: int, device: str, samples: int = 8, bisections: int = 6) -> np.ndarray:
    """Depth (m, NaN: none) where the rays of view ``v``'s pixels (``ys``, ``xs``) enter the visual hull of the
    ``views``' masks between the depths ``lo`` and ``hi`` (per pixel): the first depth whose point projects outside
    the mask of at most ``max_outside`` of the views whose image it falls in (and into at least ``max_outside + 3``
    images), searched at ``samples`` depths, then bisected (a 1.7 cm step becomes 0.27 mm).

    ``stack``: :func:`silhouette_stack` of the views' masks, each mask pixel's distance to the nearest pixel
    outside the mask (0 outside). A view whose mask holds the ray's whole segment [lo, hi] with room to spare cannot
    carve it and is not tested (about a tenth of the pairs on the demo flight: a 12 cm segment projects long)."""
    import torch

    out = np.full(len(ys), np.nan, np.float32)
    M = len(views)
    if not len(ys) or M < max_outside + 3:
        return out
    dist, (H, W), size = stack
    base = torch.arange(M, device=device) * (H * W)
    # each view's projection of the ray's point at depth z is A + z B (homogeneous), A the reference's centre
    P = np.stack([w.K @ np.asarray(w.cam_from_world, float)[:3, :] for w in views])     # M x 3 x 4
    A = torch.tensor(P[:, :, :3] @ v.center + P[:, :, 3], dtype=torch.float32, device=device)   # M x 3
    P3 = torch.tensor(P[:, :, :3], dtype=torch.float32, device=device)
    rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T @ v.R   # z = 1 in v

    def project(h, wh):
        """Pixels of homogeneous points ``h`` [... x 3] and whether they fall inside images of size ``wh``."""
        uv = h[..., :2] / h[..., 2:].clamp_min(1e-9)
        return uv, (h[..., 2] > 0) & (uv >= -0.5).all(-1) & (uv < wh - 0.5).all(-1)

    def inner_at(uv, offset):
        """The masks' inner distance at pixels ``uv`` of the views starting at ``offset`` in the stack."""
        px = uv.round().long()
        return dist[offset + px[..., 1].clamp(0, H - 1) * W + px[..., 0].clamp(0, W - 1)]

    chunk = 4096
    steps = torch.linspace(0, 1, samples, device=device)
    for c0 in range(0, len(ys), chunk):
        sl = slice(c0, c0 + chunk)
        B = torch.einsum("mij,nj->nmi", P3, torch.tensor(rays[sl], dtype=torch.float32, device=device))  # n x M x 3
        n = len(B)
        z0 = torch.tensor(lo[sl], dtype=torch.float32, device=device)
        z1 = torch.tensor(hi[sl], dtype=torch.float32, device=device)
        mids = 0.5 * (z0 + z1)
        uv0, in0 = project(A + z0[:, None, None] * B, size)
        uv1, in1 = project(A + z1[:, None, None] * B, size)
        uvm, inm = project(A + mids[:, None, None] * B, size)
        seen = inm.sum(1)                                                        # views whose image holds it
        half = 0.5 * (uv1 - uv0).norm(dim=-1)
        deep = inner_at(uvm, base) > half + 1.5
        # a pair matters where the segment may leave the mask or the image
        r_idx, m_idx = torch.nonzero((in0 | in1 | inm) & ~(deep & in0 & in1 & inm), as_tuple=True)
        Ap, Bp = A[m_idx][:, None], B[r_idx, m_idx][:, None]                    # p x 1 x 3
        sz, off = size[m_idx][:, None], base[m_idx][:, None]

        def inside(z):
            """[n x k] whether the rays' points at depths ``z`` [n x k] lie inside the hull."""
            uv, inimg = project(Ap + z[r_idx][..., None] * Bp, sz)               # p x k
            miss = (inimg & (inner_at(uv, off) <= 0)).float()
            count = torch.zeros(n, z.shape[1], device=device).index_add_(0, r_idx, miss)
            return (count <= max_outside) & (seen >= max_outside + 3)[:, None]

        zs = z0[:, None] + (z1 - z0)[:, None] * steps                            # n x samples
        ins = inside(zs)
        first = ins.float().argmax(1)
        ok = ins.any(1) & (first > 0)                                            # outside at the near end
        a = zs.gather(1, (first - 1).clamp_min(0)[:, None])[:, 0]
        b = zs.gather(1, first[:, None])[:, 0]
        for _ in range(bisections):
            mid = 0.5 * (a + b)
            m = inside(mid[:, None])[:, 0]
            b, a = torch.where(m, mid, b), torch.where(m, a, mid)
        out[sl] = torch.where(ok, b, torch.full_like(b, float("nan"))).cpu().numpy()
    return out
