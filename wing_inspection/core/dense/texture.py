"""Texture gates of the plane sweep: a window's detail once its best ramp is removed, against the image noise.

A shifted linear ramp is the same ramp plus a constant, which zero-mean NCC ignores: windows whose only structure
is a gradient (shading across a curved skin, a specular highlight's flank) score high at every depth."""

from __future__ import annotations

import math

import numpy as np


def window_detail(g, var, k: int, order: int = 1):
    """Grey-level std of each k x k window after removing the window's least-squares linear ramp (``order`` 2:
    its best quadratic surface).

    A shifted linear ramp is the same ramp plus a constant, which zero-mean NCC ignores: windows whose
    only structure is a gradient (shading across a curved skin, a specular highlight's flank) score high
    at every depth. What is left after the ramp is the texture that pins the match down. Shading across a
    small-radius skin (a tail cone) or a highlight's crest is curved as well: the quadratic takes that out too.
    """
    import torch
    import torch.nn.functional as F

    r = k // 2
    x = np.arange(-r, r + 1, dtype=np.float64)
    X, Y = np.meshgrid(x, x)
    terms = [X, Y] if order < 2 else [X, Y, X * X, X * Y, Y * Y]
    # an orthonormal basis (mean inner product over the window) of the terms, orthogonal to the constant: the
    # energy of a window's projection on it is what the fit removes from its variance
    basis = []
    for t in terms:
        b = t - t.mean()
        for q in basis:
            b = b - (b * q).mean() * q
        basis.append(b / np.sqrt((b * b).mean()))
    ker = torch.tensor(np.stack(basis) / (k * k), dtype=g.dtype, device=g.device)[:, None]   # T x 1 x k x k
    gp = F.pad(g[None, None], (r, r, r, r), mode="replicate")
    m = F.conv2d(gp, ker)[0]                                             # window means of g * each basis term
    return (var - (m * m).sum(0)).clamp_min(0).sqrt()


def noise_sigma(g, roi) -> float:
    """Image noise std (grey levels) inside ``roi`` by Immerkaer's Laplacian-difference estimate (1996)."""
    import torch
    import torch.nn.functional as F

    ker = torch.tensor([[1.0, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=g.dtype, device=g.device)[None, None]
    lap = F.conv2d(g[None, None], ker, padding=1)[0, 0].abs()
    sel = lap[roi] if bool(roi.any()) else lap.flatten()
    return float(math.sqrt(math.pi / 2) / 6 * sel.mean())
