"""Multi-view geometric consistency: how many other views' depth maps agree with a view's depths, and the mean
of the agreeing 3-D points (a mixin of :class:`DenseReconstructor`).

In torch float32 (every core; 0.3 um at 3 m, far below the check's tolerances): the same test in numpy float64
takes twice as long, and its BLAS threads spinning on the small matrix products slow every other thread.
"""

from __future__ import annotations

import numpy as np


def _t32(a):
    import torch

    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def sample_depth(ds, uv, w: int, h: int):
    """The depth map ``ds`` (flat [h * w] tensor) at pixels ``uv`` [N x 2] (inside the image): bilinear where the
    four neighbours hold depths within 2 % of each other, else the nearest pixel's (rounding alone moves a correct
    match ~0.5 px). Returns (depth [N], the nearest pixel's flat index, the pixel the depth belongs to [N x 2])."""
    import torch

    ui = torch.round(uv[:, 0]).long().clamp_(0, w - 1)
    vi = torch.round(uv[:, 1]).long().clamp_(0, h - 1)
    x0f, y0f = torch.floor(uv[:, 0]), torch.floor(uv[:, 1])
    fx, fy = uv[:, 0] - x0f, uv[:, 1] - y0f
    x0, y0 = x0f.long(), y0f.long()
    xa, xb = x0.clamp(0, w - 1), (x0 + 1).clamp_(0, w - 1)
    ya, yb = y0.clamp(0, h - 1) * w, (y0 + 1).clamp_(0, h - 1) * w
    d00, d01, d10, d11 = ds[ya + xa], ds[ya + xb], ds[yb + xa], ds[yb + xb]
    lo = torch.minimum(torch.minimum(d00, d01), torch.minimum(d10, d11))   # NaN propagates
    hi = torch.maximum(torch.maximum(d00, d01), torch.maximum(d10, d11))
    bil = torch.isfinite(lo) & (hi <= 1.02 * lo)
    pix = vi * w + ui
    dsrc = torch.where(bil, (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy, ds[pix])
    return dsrc, pix, torch.where(bil[:, None], uv, torch.stack([ui, vi], 1).float())


class Consistency:
    """The consistency check (needs ``views``, ``cfg``, ``depth_maps``, ``check_views``)."""

    def depth_tolerance(self, i: int) -> float:
        """The consistency check's relative depth tolerance for view ``i``'s depths (``geo_depth_gsd``)."""
        if self.cfg.geo_depth_gsd > 0:
            return self.cfg.geo_depth_gsd / float(self.views[i].K[0, 0])
        return self.cfg.geo_rel_depth

    def _measured_depth(self, j: int) -> np.ndarray:
        dm = self.depth_maps[j]
        return dm.depth if dm.measured is None else np.where(dm.measured, dm.depth, np.nan)

    def _confirm(self, i: int, ys: np.ndarray, xs: np.ndarray, d: np.ndarray, filled_ok,
                 measured_only: bool = False, normals: np.ndarray | None = None,
                 own_measured: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """How many check views' depth maps agree with view ``i``'s depths ``d`` at pixels (``ys``, ``xs``), how
        many hold an unoccluded depth there at all, and the mean of the agreeing 3-D points (the view's own
        included). ``filled_ok``: per pixel, may a filled depth of another view confirm it; ``measured_only``: use
        the other views' measured depths alone; ``normals`` (world, per pixel): with ``occlusion_gap_rel``, a view
        whose surface lies just in front of the point and faces it counts as holding a depth there;
        ``own_measured`` (per pixel, with ``fuse_measured_first``): a measured depth's mean takes the agreeing
        views' measured depths only (another view's fill may confirm it, but is a guess)."""
        import torch

        v, cfg = self.views[i], self.cfg
        rel = self.depth_tolerance(i)
        x, y, d_t = _t32(xs), _t32(ys), _t32(d)
        rays = torch.stack([x, y, torch.ones_like(x)], 1) @ _t32(np.linalg.inv(v.K).T)
        Xw = (rays * d_t[:, None] - _t32(v.t)) @ _t32(v.R)
        acc = Xw.clone()
        n_acc = torch.ones(len(d), dtype=torch.float32)
        pure = (torch.from_numpy(np.asarray(own_measured, bool)) if own_measured is not None and cfg.fuse_measured_first
                else None)
        count = torch.zeros(len(d), dtype=torch.int32)
        seen = torch.zeros(len(d), dtype=torch.int32)
        filled_ok = torch.from_numpy(np.broadcast_to(np.asarray(filled_ok, bool), (len(d),)).copy())
        M_i, b_i = _t32(v.K @ v.R), _t32(v.K @ v.t)
        facing = None
        if cfg.occlusion_gap_rel > 0 and normals is not None:
            nrm = _t32(normals)
            facing = (nrm, (nrm * Xw).sum(1), (Xw * Xw).sum(1))
        for j in self.check_views(i):
            if j not in self.depth_maps:
                continue
            s, dmj = self.views[j], self.depth_maps[j]
            h, w = s.shape
            ds = torch.from_numpy(self._measured_depth(j) if measured_only else dmj.depth).float().reshape(-1)
            uvw = Xw @ _t32(s.K @ s.R).T + _t32(s.K @ s.t)      # K (R X + t): a pinhole K's last row is (0, 0, 1)
            z = uvw[:, 2]
            uv = uvw[:, :2] / z[:, None]
            ok = (z > 0) & torch.isfinite(uv).all(1)
            uv = torch.where(ok[:, None], uv, -10.0)
            ok &= (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
            dsrc, pix, pj = sample_depth(ds, uv, w, h)
            ok &= torch.isfinite(dsrc)
            raysj = torch.cat([pj, torch.ones(len(pj), 1)], 1) @ _t32(np.linalg.inv(s.K).T)
            Xj = (raysj * torch.where(ok, dsrc, 1.0)[:, None] - _t32(s.t)) @ _t32(s.R)
            uvr = Xj @ M_i.T + b_i
            zr = uvr[:, 2]
            err = torch.hypot(uvr[:, 0] / zr - x, uvr[:, 1] / zr - y)
            good = ok & (err < cfg.geo_px) & ((zr - d_t).abs() < rel * d_t)
            if dmj.measured is not None and not measured_only:
                good &= filled_ok | torch.from_numpy(dmj.measured).reshape(-1)[pix]
            count += good
            seen += ok & self._holds_depth(s, dsrc, z, rel, Xw, facing)
            use = good
            if pure is not None and dmj.measured is not None:
                use = good & (~pure | torch.from_numpy(dmj.measured).reshape(-1)[pix])
            acc += torch.where(use[:, None], Xj, 0.0)
            n_acc += use
        return count.numpy(), seen.numpy(), (acc / n_acc[:, None]).double().numpy()

    def _holds_depth(self, s, dsrc, z, rel: float, Xw, facing):
        """Where check view ``s`` has a depth ``dsrc`` that is not occluded in front of the points (at depths ``z``
        in ``s``): a depth beyond a point is a disagreement (``s`` sees through where the point would be).

        With ``facing`` (normals, n . X, |X|^2 of the points): a surface just in front of the point, facing ``s``
        as the point does, is the same skin seen where the point is not, so the point lies behind the skin (a
        mirror image), not behind a wing: n . (c - X) > 0.2 |c - X|, expanded so the per-view part is two
        matrix-vector products."""
        near = dsrc > z * (1 - 3 * rel)
        if facing is not None:
            nrm, nX, X2 = facing
            c = _t32(s.center)
            dot = nrm @ c - nX
            dist2 = (c @ c) - 2 * (Xw @ c) + X2
            near |= (dot > 0) & (dot * dot > 0.04 * dist2) & (dsrc > z * (1 - self.cfg.occlusion_gap_rel))
        return near
