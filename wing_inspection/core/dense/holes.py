"""Hole filling: a view's holes (plain paint between seams) take a local quadratic fit of inverse depth through
the measured depths around them that other views confirm (ACMP's planar prior on reliable points, Xu and Tao,
AAAI 2020, without its PatchMatch). :func:`fill_depth_holes` does the fit; :class:`HoleFilling` is the
reconstructor's part of it."""

from __future__ import annotations

from math import comb

import cv2
import numpy as np

from wing_inspection.core.dense.views import normals_from_depth


class HoleFilling:
    """Fills from confirmed depths (needs ``views``, ``cfg``, ``depth_maps``, ``_confirm``, ``_roi``)."""

    def _fill_support(self, i: int) -> np.ndarray | None:
        """View ``i``'s measured depths that enough other views' measured depths confirm (NaN elsewhere): what its
        holes are filled from (:meth:`_fill_holes`); None when the view needs no fill.

        Wrong matches (repeated seams, grazing skin) would bend the local fits; confirmed ones are what a planar
        prior should rest on (ACMP, Xu and Tao 2020, triangulates only reliable points for its priors)."""
        dm = self.depth_maps[i]
        if dm.filled or self.cfg.fill_radius_px <= 0:
            return None
        own = self._measured_depth(i)
        ys, xs = np.nonzero(np.isfinite(own))
        support = np.full(own.shape, np.nan, np.float32)
        if len(ys):
            count, seen, _ = self._confirm(i, ys, xs, own[ys, xs], True, measured_only=True,
                                           normals=dm.normal[ys, xs])
            k = (count >= self.cfg.fill_support_views) & (count >= self.cfg.fill_support_ratio * seen)
            support[ys[k], xs[k]] = own[ys[k], xs[k]]
        return support

    def _fill_holes(self, i: int, support: np.ndarray) -> None:
        """Fill view ``i``'s holes from the local fits through ``support`` (numpy and OpenCV only)."""
        dm, v = self.depth_maps[i], self.views[i]
        own = self._measured_depth(i)
        roi = self._roi(v)
        label = v.label if (self.cfg.use_masks and v.label is not None) else roi.astype(np.uint8)
        filled = fill_depth_holes(support, label, self.cfg.fill_radius_px, self.cfg.fill_max_residual,
                                  self.cfg.fill_order, self.cfg.fill_max_offcentre)
        new = np.where(np.isfinite(own), own, np.where(roi, filled, np.nan)).astype(np.float32)
        dm.depth = new
        dm.normal = normals_from_depth(new, v)
        dm.confidence = np.where(dm.measured, dm.confidence,
                                 np.where(np.isfinite(new), 0.25 * self.cfg.min_ncc, 0)).astype(np.float32)
        dm.filled = True





def fill_depth_holes(depth: np.ndarray, label: np.ndarray, radius_px: int, max_residual: float = 0.008,
                     order: int = 1, max_offcentre: float = 1.0) -> np.ndarray:
    """Fill NaN holes of ``depth`` inside each part of ``label`` from a local fit of inverse depth.

    Inverse depth is linear in the pixel coordinates on a plane, so a (box-)weighted least-squares
    plane (``order`` 1) through the measured pixels around a hole (radius ``radius_px``) interpolates wing
    skins exactly; ``order`` 2 adds the quadratic terms, which follow a curved skin (the fuselage) over a
    whole panel between its seams. A fill is refused where the fit's weighted residual exceeds
    ``max_residual`` (relative), where too few pixels support it, where the supporting pixels lie to one side
    of the hole (their centroid more than ``max_offcentre`` x the radius from it: an extrapolation), and never
    across parts (the wing root is a depth edge). The multi-view consistency check decides what is kept.
    """
    out = depth.copy()
    r = int(radius_px)
    radii = [r]
    while radii[0] > 16:  # small windows first (they follow the surface closest), larger ones for what is left
        radii.insert(0, radii[0] // 2)
    for rad in radii:
        _fill_pass(depth, out, label, rad, max_residual, order, max_offcentre)
    return out


def _fill_pass(depth, out, label, radius_px, max_residual, order, max_offcentre) -> None:
    """One radius of :func:`fill_depth_holes`: fits on ``depth``'s measured pixels, fills ``out``'s holes."""
    h, w = depth.shape
    r100 = radius_px / 100.0
    ksize = 2 * int(radius_px) + 1
    basis = [(a, b) for a in range(order + 1) for b in range(order + 1 - a)]
    n = len(basis)
    scale = np.array([r100 ** (a + b) for a, b in basis])      # condition the system on the window's size
    finite = np.isfinite(depth)
    for part in np.unique(label):
        if part == 0:
            continue
        ys_, xs_ = np.nonzero(label == part)
        # the part's bounding box and a radius around it: the box filters see everything a window can reach
        y0, y1 = max(0, ys_.min() - radius_px - 1), min(h, ys_.max() + radius_px + 2)
        x0, x1 = max(0, xs_.min() - radius_px - 1), min(w, xs_.max() + radius_px + 2)
        m = label[y0:y1, x0:x1] == part
        dep = depth[y0:y1, x0:x1]
        valid = m & finite[y0:y1, x0:x1]
        if valid.sum() < 20:
            continue
        holes = m & ~valid & ~np.isfinite(out[y0:y1, x0:x1])
        if not holes.any():
            continue
        dist = cv2.distanceTransform((~valid).astype(np.uint8), cv2.DIST_L2, 5)
        todo = holes & (dist <= radius_px)
        if not todo.any():
            continue
        hh, ww = m.shape
        x1d = (np.arange(ww) - ww / 2) / 100.0                     # centred on the crop, in 100 px: well scaled
        y1d = (np.arange(hh) - hh / 2) / 100.0
        xp = [np.ones(ww)]
        yp = [np.ones(hh)]
        for _ in range(2 * order):
            xp.append(xp[-1] * x1d)
            yp.append(yp[-1] * y1d)
        wgt = valid.astype(np.float64)
        z = np.where(valid, 1.0 / np.where(valid, dep, 1.0), 0.0)
        # centred on each hole pixel, the basis is (1, dx, dy[, dx^2, dx dy, dy^2]) with dx = x' - x: the
        # window sums of x'^a y'^b give those moments by the binomial expansion, so one box filter per monomial
        G = (lambda a: cv2.boxFilter(a, -1, (ksize, ksize), normalize=True, borderType=cv2.BORDER_CONSTANT)[todo])
        wx = [wgt * xp[a][None, :] for a in range(2 * order + 1)]
        Sw = {(a, b): G(wx[a] * yp[b][:, None]) for a in range(2 * order + 1) for b in range(2 * order + 1 - a)}
        wz = wgt * z
        Sz = {(a, b): G(wz * yp[b][:, None] * xp[a][None, :]) for a, b in basis}
        zz = G(wz * z)
        ty, tx = np.nonzero(todo)
        npx, npy = [np.ones(len(tx)), -x1d[tx]], [np.ones(len(ty)), -y1d[ty]]
        for _ in range(2, 2 * order + 1):
            npx.append(npx[-1] * npx[1])
            npy.append(npy[-1] * npy[1])

        def centred(S: dict, top: int) -> dict:
            """Window means of wgt * (x'-x)^a (y'-y)^b [* z] for a + b <= top from the raw moments ``S``: the
            binomial expansion in x, then in y (separable, so each term is summed once)."""
            T = {(a, j): sum(comb(a, i) * npx[a - i] * S[(i, j)] for i in range(a + 1))
                 for a in range(top + 1) for j in range(top + 1 - a)}
            return {(a, b): sum(comb(b, j) * npy[b - j] * T[(a, j)] for j in range(b + 1))
                    for a in range(top + 1) for b in range(top + 1 - a)}
        Cw, Cz = centred(Sw, 2 * order), centred(Sz, order)
        A = {(i, j): Cw[(a1 + a2, b1 + b2)] / (scale[i] * scale[j])
             for i, (a1, b1) in enumerate(basis) for j, (a2, b2) in enumerate(basis) if j <= i}
        bvec = [Cz[ab] / scale[i] for i, ab in enumerate(basis)]
        support = A[(0, 0)]
        # a well-spread support: the scaled normal matrix far from singular (det against its diagonal). The
        # systems are small and symmetric positive (semi-)definite: a Cholesky factorisation written out over the
        # batch gives the det and the solve (0.5 s against torch's batched LAPACK calls' 1.6 s, 8 views at 1 MP)
        beta, det, pd = batched_cholesky_solve(A, bvec, n)
        ok = (support > 0.02) & pd & (det > 1e-6 * np.prod([A[(i, i)].clip(1e-12) for i in range(n)], axis=0))
        beta = [np.where(ok, bt, 0.0) for bt in beta]
        val = beta[0]                                                 # the fit at the hole pixel itself
        resid = np.sqrt(np.maximum(zz - sum(bt * bv for bt, bv in zip(beta, bvec)), 0) / np.maximum(support, 1e-12))
        cx = A[(basis.index((1, 0)), 0)] * r100 / np.maximum(support, 1e-12)
        cy = A[(basis.index((0, 1)), 0)] * r100 / np.maximum(support, 1e-12)
        ok &= np.hypot(cx, cy) <= max_offcentre * r100
        ok &= (val > 0) & (resid < max_residual * np.maximum(val, 1e-12))
        out[ty[ok] + y0, tx[ok] + x0] = 1.0 / val[ok]


def batched_cholesky_solve(A: dict, b: list, n: int) -> tuple[list, np.ndarray, np.ndarray]:
    """Solve ``A x = b`` for a batch of symmetric n x n systems given as their lower entries ``A[(i, j)]``, j <= i
    (arrays [N]), by Cholesky. Returns (x as n arrays, det A, positive definite); where a system is not positive
    definite its x and det are meaningless (finite)."""
    L: dict = {}
    pd = np.ones(len(A[(0, 0)]), bool)
    for j in range(n):
        s = A[(j, j)] - sum(L[(j, k)] ** 2 for k in range(j))
        pd &= s > 0
        L[(j, j)] = np.sqrt(np.where(s > 0, s, 1.0))
        for i in range(j + 1, n):
            L[(i, j)] = (A[(i, j)] - sum(L[(i, k)] * L[(j, k)] for k in range(j))) / L[(j, j)]
    y: list = []
    for i in range(n):
        y.append((b[i] - sum(L[(i, k)] * y[k] for k in range(i))) / L[(i, i)])
    x: list = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[(k, i)] * x[k] for k in range(i + 1, n))) / L[(i, i)]
    det = np.prod([L[(i, i)] for i in range(n)], axis=0) ** 2
    return x, det, pd
