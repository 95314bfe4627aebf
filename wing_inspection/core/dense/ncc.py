"""The photometric kernels of the plane sweep (torch): box filters, the mean of the best sources, the tiles of a
view's mask, and zero-mean NCC of reference windows against a source warped by per-pixel depth hypotheses."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from wing_inspection.core.dense.views import scaled_K


def box(x, k: int):
    """k x k mean of [N x C x h x w] (edges: mean of the pixels inside), as two 1-D passes of shifted adds.

    The same values as two ``avg_pool2d(..., count_include_pad=False)`` passes, several times faster on CPU for
    the MVS tiles (38 x 38 planes by the thousand, where avg_pool2d's per-plane overhead dominates).
    """
    h = k // 2
    H, W = x.shape[-2:]
    s = x.clone()
    for i in range(1, min(h, W - 1) + 1):
        s[..., :-i] += x[..., i:]
        s[..., i:] += x[..., :-i]
    out = s.clone()
    for i in range(1, min(h, H - 1) + 1):
        out[..., :-i, :] += s[..., i:, :]
        out[..., i:, :] += s[..., :-i, :]
    return out.mul_(box_norm(H, W, k, str(x.device)))


def box_valid(x, k: int):
    """k x k mean of [N x C x h x w] where the window lies inside: [N x C x (h - k + 1) x (w - k + 1)]."""
    H, W = x.shape[-2:]
    s = x[..., :, 0:W - k + 1] + x[..., :, 1:W - k + 2]
    for i in range(2, k):
        s += x[..., :, i:i + W - k + 1]
    out = s[..., 0:H - k + 1, :] + s[..., 1:H - k + 2, :]
    for i in range(2, k):
        out += s[..., i:i + H - k + 1, :]
    return out.mul_(1.0 / (k * k))


def mean_of_best(scores: list, n_best: int):
    """Per element, the mean of the ``n_best`` largest of ``scores`` (equal-shape tensors).

    Up to 8 sources: an odd-even transposition sort of elementwise min/max (3.5x faster than ``topk`` over
    the stacked sources' leading dimension on CPU: 75 against 261 ms for 6 x 2.8 M); beyond that, topk."""
    import torch

    if len(scores) > 8:
        return torch.topk(torch.stack(scores, 0), n_best, dim=0).values.mean(0)
    r = list(scores)
    for p in range(len(r)):
        for i in range(p % 2, len(r) - 1, 2):
            r[i], r[i + 1] = torch.minimum(r[i], r[i + 1]), torch.maximum(r[i], r[i + 1])
    return sum(r[len(r) - n_best:]) / n_best


@functools.lru_cache(maxsize=64)
def box_norm(H: int, W: int, k: int, device: str):
    """1 / (pixels inside each k x k window) of an H x W grid."""
    import torch

    def inside(n: int):
        i = torch.arange(n)
        return ((i + k // 2).clamp(max=n - 1) - (i - k // 2).clamp(min=0) + 1).float()

    return (1.0 / (inside(H)[:, None] * inside(W)[None, :])).to(device)


class RoiTiles:
    """The square tiles (with a halo of ``halo`` px) of an h x w grid that hold ROI pixels.

    ``maps`` and ``hyps`` cut [C x h x w] / [d x h x w] tensors into tiles (S = tile + 2 halo, grid edges
    replicated); ``scatter`` writes tile interiors back. When the tiles would cover most of the grid, one tile
    is the whole grid (no halo, no copy overhead).
    """

    TILE = 32

    def __init__(self, roi: np.ndarray, hh: int, ww: int, halo: int, device: str) -> None:
        import torch

        T = self.TILE
        small = cv2.resize(roi.astype(np.uint8), (ww, hh), interpolation=cv2.INTER_AREA) > 0 \
            if roi.shape != (hh, ww) else roi
        small = cv2.dilate(small.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        nty, ntx = -(-hh // T), -(-ww // T)
        padded = np.zeros((nty * T, ntx * T), bool)
        padded[:hh, :ww] = small
        active = np.argwhere(padded.reshape(nty, T, ntx, T).any(axis=(1, 3)))
        S = T + 2 * halo
        self.full = len(active) * S * S > 0.8 * hh * ww
        self.hh, self.ww = hh, ww
        if self.full:
            self.n, self.pixels = 1, hh * ww
            return
        self.n, self.S, self.T, self.halo = len(active), S, T, halo
        self.pixels = self.n * S * S
        ty = torch.as_tensor(active[:, 0], device=device)[:, None] * T
        tx = torch.as_tensor(active[:, 1], device=device)[:, None] * T
        ar = torch.arange(S, device=device)[None] - halo
        self.iy = (ty + ar).clamp(0, hh - 1)[:, :, None]           # n x S x 1
        self.ix = (tx + ar).clamp(0, ww - 1)[:, None, :]           # n x 1 x S
        ai = torch.arange(T, device=device)[None]
        oy, ox = ty + ai, tx + ai                                   # interiors, n x T (may pass the grid edge)
        keep = (oy[:, :, None] < hh) & (ox[:, None, :] < ww)       # n x T x T
        self.oy = oy[:, :, None].expand(-1, -1, T)[keep]
        self.ox = ox[:, None, :].expand(-1, T, -1)[keep]
        self.keep = keep

    def maps(self, x):
        """[C x h x w] -> [n x C x S x S]."""
        return x[None] if self.full else x[:, self.iy, self.ix].transpose(0, 1)

    def hyps(self, x):
        """[d x h x w] -> [d x n x S x S]."""
        return x[:, None] if self.full else x[:, self.iy, self.ix]

    @property
    def crop(self) -> int:
        """Halo to cut from a tile to get its interior (0 for the whole grid)."""
        return 0 if self.full else self.halo

    def interior(self, x):
        """[... x S x S] tiles -> their [... x T x T] interiors (the whole grid as it is)."""
        h0 = self.crop
        return x if not h0 else x[..., h0:h0 + self.T, h0:h0 + self.T]

    def scatter(self, out, tiles) -> None:
        """Write ``tiles`` (their [d x n x T x T] interiors; the [d x 1 x h x w] grid) into ``out`` [d x h x w]."""
        if self.full:
            out.copy_(tiles.reshape(out.shape))
            return
        out[:, self.oy, self.ox] = tiles[:, self.keep]


def warp_coefficients(Rrays, t, Ks: np.ndarray, f: float, Hs: int, Ws: int):
    """Per-pixel coefficients of the source sampling position as a function of the reference depth ``d``.

    With ``X = d * Rrays + t`` in the source frame, grid_sample's normalised coordinates are
    ``gx = (Ax d + Bx) / (Cz d + t_z)`` and ``gy = (Ay d + By) / (Cz d + t_z)``: the intrinsics and the
    normalisation folded in once per source, so a hypothesis costs a handful of multiply-adds.
    Returns ``Ax, Bx, Ay, By, Cz, tz`` (tensors broadcastable against [d x n x S x S]).
    """
    Ksl = scaled_K(Ks, f)
    fx, cx, fy, cy = float(Ksl[0, 0]), float(Ksl[0, 2]), float(Ksl[1, 1]), float(Ksl[1, 2])
    r0, r1, r2 = Rrays[:, 0], Rrays[:, 1], Rrays[:, 2]                 # n x S x S
    t0, t1, t2 = float(t[0]), float(t[1]), float(t[2])
    # u = (fx x + cx z) / z; gx = (2 u + 1) / W - 1 = (2/W) u + (1/W - 1)
    ax, bx = 2.0 / Ws, 1.0 / Ws - 1.0
    ay, by = 2.0 / Hs, 1.0 / Hs - 1.0
    Ax = ax * (fx * r0 + cx * r2) + bx * r2
    Bx = ax * (fx * t0 + cx * t2) + bx * t2
    Ay = ay * (fy * r1 + cy * r2) + by * r2
    By = ay * (fy * t1 + cy * t2) + by * t2
    return Ax, Bx, Ay, By, r2, t2


def ncc_for_hypotheses(rg, mr, vr, sg, coef, depths, k: int, crop: int = 0, wt=None, winv=None):
    """NCC between reference windows and the source warped by per-pixel depth hypotheses.

    ``depths`` [d x n x S x S] (d hypotheses on n tiles); ``rg`` [n x 1 x S x S] the reference grey level,
    ``mr``, ``vr`` its window mean and variance on the tiles' interiors; ``coef`` from :func:`warp_coefficients`.
    With ``crop`` (a tile's halo, k // 2) only the interiors [S - 2 crop] are scored: their windows lie inside
    the tile, so the window sums need no edge handling. A window counts only when it lies inside the source
    image (its centre half a window in); else -1. Returns [d x n x S' x S'], S' = S - 2 crop.
    With ``wt`` [n x 1 x S x S] (pixel weights) and ``winv`` (1 / their window mean, on the interiors) the window
    moments are weighted means; ``mr``, ``vr`` must then be weighted the same way.

    In place where it can (buffers written once, no concatenation).
    """
    import torch
    import torch.nn.functional as F

    d, n, hh, ww = depths.shape
    Ax, Bx, Ay, By, Cz, tz = coef
    Hs, Ws = sg.shape[-2:]
    z = depths * Cz
    z += tz
    zi = z.clamp_min(1e-6).reciprocal_()
    grid = torch.empty(d, n, hh, ww, 2, dtype=depths.dtype, device=depths.device)
    gx, gy = grid[..., 0], grid[..., 1]
    torch.mul(depths, Ax, out=gx)
    gx += Bx
    gx *= zi
    torch.mul(depths, Ay, out=gy)
    gy += By
    gy *= zi
    mx, my = 1.0 - (2 * (k // 2) + 1) / Ws, 1.0 - (2 * (k // 2) + 1) / Hs
    if crop:
        c = (Ellipsis, slice(crop, hh - crop), slice(crop, ww - crop))
        inside = (z[c] > 0) & (gx[c].abs() <= mx) & (gy[c].abs() <= my)
    else:
        inside = (z > 0) & (gx.abs() <= mx) & (gy.abs() <= my)
    warped = F.grid_sample(sg.expand(d * n, -1, -1, -1), grid.reshape(d * n, hh, ww, 2), mode="bilinear",
                           padding_mode="zeros", align_corners=False).reshape(d, n, 1, hh, ww)
    stacked = torch.empty(d, n, 3, hh, ww, dtype=warped.dtype, device=warped.device)
    first = stacked[:, :, 0:1]
    if wt is not None:
        torch.mul(warped, wt[None], out=first)
    else:
        first.copy_(warped)
    torch.mul(first, warped, out=stacked[:, :, 1:2])
    torch.mul(first, rg[None], out=stacked[:, :, 2:3])
    stacked = stacked.reshape(d * n, 3, hh, ww)
    if crop:
        moments = box_valid(stacked, k).reshape(d, n, 3, hh - 2 * crop, ww - 2 * crop)
    else:
        moments = box(stacked, k).reshape(d, n, 3, hh, ww)
    if winv is not None:
        moments *= winv[None]
    ms = moments[:, :, 0]
    vs = torch.addcmul(moments[:, :, 1], ms, ms, value=-1.0).clamp_min_(0)
    cov = torch.addcmul(moments[:, :, 2], ms, mr[None, :, 0], value=-1.0)
    vs *= vr[None, :, 0]
    vs += 1e-3
    cov /= vs.sqrt_()
    return cov.masked_fill_(~inside, -1.0)
