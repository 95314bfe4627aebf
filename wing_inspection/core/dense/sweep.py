"""Depth of one view by a coarse-to-fine plane sweep (torch).

Level 0 sweeps ``depth_samples`` fronto-parallel planes uniform in inverse depth over an image pyramid's
smallest level, cropped to the mask's bounding box; finer levels test ``2 * refine_radius + 1`` per-pixel
hypotheses around the upsampled, median-smoothed estimate. The cost is zero-mean NCC over a ``window``
(:mod:`.ncc`; gain and offset invariant: shadows, exposure) aggregated as the mean of the best half of the
sources (occlusion robust), with a parabolic sub-sample refinement. Pixels of too little texture, of a ramp only
(:mod:`.texture`) or of low NCC get no depth; the score is the per-pixel confidence. With ``part_windows`` each
part of the mask is swept on its own (:func:`sweep_by_part`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from wing_inspection.core.dense.config import DenseConfig
from wing_inspection.core.dense.ncc import RoiTiles, box, mean_of_best, ncc_for_hypotheses, warp_coefficients
from wing_inspection.core.dense.texture import noise_sigma, window_detail
from wing_inspection.core.dense.views import DenseView


def sweep_by_part(ref: DenseView, sources: list[DenseView], roi: np.ndarray, depth_range: tuple[float, float],
                  cfg: DenseConfig, device: str, points_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`plane_sweep` of the whole ROI, or with ``part_windows`` one sweep per part of the mask whose
    windows weigh that part's pixels only, over the depths of the scene points (``points_cam``, camera frame) in
    that part (the noise level, an image property, is measured once over the ROI)."""
    if not (cfg.part_windows and cfg.masked_windows and cfg.use_masks and ref.label is not None):
        return plane_sweep(ref, sources, roi, depth_range, cfg, device)
    parts = [int(k) for k in np.unique(ref.label[roi]) if k > 0]
    if len(parts) <= 1:
        return plane_sweep(ref, sources, roi, depth_range, cfg, device)
    import torch

    g = torch.from_numpy(cv2.cvtColor(ref.image, cv2.COLOR_RGB2GRAY).astype(np.float32)).to(device)
    sigma = noise_sigma(g, torch.from_numpy(roi).to(device))
    depth = np.full(ref.shape, np.nan, np.float32)
    score = np.zeros(ref.shape, np.float32)
    step = (1.0 / depth_range[0] - 1.0 / depth_range[1]) / max(cfg.depth_samples - 1, 1)
    for k in parts:
        part = ref.label == k
        rk = roi & part
        rng = part_depth_range(ref, points_cam, part, depth_range, cfg.depth_margin)
        d, s = plane_sweep(ref, sources, rk, rng, cfg, device, window_mask=part, noise=sigma, step=step)
        depth[rk], score[rk] = d[rk], s[rk]
    return depth, score


def part_depth_range(ref: DenseView, points_cam: np.ndarray | None, part: np.ndarray,
                     depth_range: tuple[float, float], margin: float) -> tuple[float, float]:
    """The depths of the scene points (camera frame) that land in ``part``, widened by ``margin`` and kept inside
    ``depth_range``; ``depth_range`` itself with fewer than 10 such points. A wing spans a fraction of the
    aircraft's depths: swept at the view's step, it takes fewer planes than the whole view."""
    if points_cam is None or not len(points_cam):
        return depth_range
    z = points_cam[:, 2]
    front = z > 0
    uvw = points_cam[front] @ ref.K.T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    h, w = part.shape
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ok[ok] = part[v[ok], u[ok]]
    if ok.sum() < 10:
        return depth_range
    lo, hi = np.percentile(z[front][ok], [1, 99])
    lo, hi = max(depth_range[0], lo * (1 - margin)), min(depth_range[1], hi * (1 + margin))
    return (float(lo), float(hi)) if hi > lo else depth_range


@dataclass
class _Level:
    """One pyramid level of a sweep: the reference's grey levels and window statistics on the ROI's tiles, each
    source's warp coefficients, and each crop pixel's nearest window-mask pixel (``spread``; None: no mask)."""

    rg: object
    vr: object
    hh: int
    ww: int
    tiles: RoiTiles
    rg_t: object
    mr_t: object
    vr_t: object
    wt_t: object
    winv_t: object
    srcs: list
    coefs: list
    spread: object


def _prepare_level(ref: DenseView, sources: list[DenseView], roi_crop: np.ndarray, crop: tuple[int, int], f: float,
                   ref_full, src_full: list, mask_full, rel: list, k: int, device: str) -> _Level:
    """The level at scale ``f`` of a sweep over the crop starting at ``crop`` (x0, y0) of the full image."""
    import torch
    import torch.nn.functional as F

    x0, y0 = crop
    if f < 1:
        rg = F.interpolate(ref_full, scale_factor=f, mode="area", recompute_scale_factor=False)
        srcs = [F.interpolate(sg, scale_factor=f, mode="area", recompute_scale_factor=False) for sg in src_full]
    else:
        rg, srcs = ref_full, src_full
    hh, ww = rg.shape[-2:]
    # pixel (u, v) of the crop at this level is ((u + 0.5) / f - 0.5 + x0) at full size
    us = (torch.arange(ww, device=device, dtype=torch.float32) + 0.5) / f - 0.5 + x0
    vs = (torch.arange(hh, device=device, dtype=torch.float32) + 0.5) / f - 0.5 + y0
    Kf_inv = torch.tensor(np.linalg.inv(ref.K), dtype=torch.float32, device=device)
    grid_v, grid_u = torch.meshgrid(vs, us, indexing="ij")
    pix = torch.stack([grid_u, grid_v, torch.ones_like(grid_u)], 0).reshape(3, -1)
    rays = (Kf_inv @ pix).reshape(3, hh, ww)
    mr = box(rg, k)
    vr = (box(rg * rg, k) - mr * mr).clamp_min(0)
    rot_rays = [torch.einsum("ij,jhw->ihw", R, rays) for R, _ in rel]
    tiles = RoiTiles(roi_crop, hh, ww, k // 2, device)
    rg_t = tiles.maps(rg[0])                                                     # n x 1 x S x S
    wt_t = winv_t = spread = None
    if mask_full is None:
        mr_t, vr_t = tiles.interior(tiles.maps(mr[0])), tiles.interior(tiles.maps(vr[0]))  # n x 1 x T x T
    else:
        # weighted window moments (weights: the aircraft's share of each pixel at this level); the texture
        # gates keep the plain ones
        mk = F.interpolate(mask_full, scale_factor=f, mode="area", recompute_scale_factor=False) if f < 1 \
            else mask_full
        wsum = box(mk, k).clamp_min(1e-3)
        mrw = box(rg * mk, k) / wsum
        vrw = (box(rg * rg * mk, k) / wsum - mrw * mrw).clamp_min(0)
        mr_t, vr_t = tiles.interior(tiles.maps(mrw[0])), tiles.interior(tiles.maps(vrw[0]))
        wt_t, winv_t = tiles.maps(mk[0]), tiles.interior(tiles.maps(1.0 / wsum[0]))
        inside = (mk[0, 0] >= 0.5).cpu().numpy()
        if inside.any() and not inside.all():
            from scipy.ndimage import distance_transform_edt

            _, (iy, ix) = distance_transform_edt(~inside, return_indices=True)
            spread = torch.from_numpy((iy * ww + ix).ravel()).to(device)
    coefs = [warp_coefficients(tiles.maps(rr), t.cpu().numpy(), s.K, f, *sg.shape[-2:])
             for rr, (_, t), s, sg in zip(rot_rays, rel, sources, srcs, strict=True)]
    return _Level(rg, vr, hh, ww, tiles, rg_t, mr_t, vr_t, wt_t, winv_t, srcs, coefs, spread)


def _cost(lv: _Level, hyps_inv, n_best: int, k: int, device: str):
    """Aggregated NCC [D x h x w] of inverse-depth hypotheses: mean of the best ``n_best`` sources.

    Only the tiles that hold mask pixels are evaluated (the rest stay -1): a wing-and-fuselage cross fills a
    quarter to a third of its bounding box."""
    import torch

    D = len(hyps_inv)
    out = torch.full((D, lv.hh, lv.ww), -1.0, device=device)
    chunk = max(1, int(4e6 // max(lv.tiles.pixels, 1)))
    for c0 in range(0, D, chunk):
        dep = 1.0 / lv.tiles.hyps(hyps_inv[c0:c0 + chunk])                    # d x n x S x S
        per_src = [ncc_for_hypotheses(lv.rg_t, lv.mr_t, lv.vr_t, sg, cf, dep, k, lv.tiles.crop, lv.wt_t, lv.winv_t)
                   for sg, cf in zip(lv.srcs, lv.coefs, strict=True)]
        agg = mean_of_best(per_src, n_best) if len(per_src) > n_best else torch.stack(per_src, 0).mean(0)
        lv.tiles.scatter(out[c0:c0 + chunk], agg)
    return out


def _smooth(x, near):
    """5 x 5 median of an inverse-depth map over the window mask's pixels: the others first take the depth of
    their nearest mask pixel (``near``), so a skin's depths are not pulled towards a neighbouring part's."""
    if near is not None:
        x = x.reshape(-1)[near].reshape(x.shape)
    return median(x, 5)


def plane_sweep(ref: DenseView, sources: list[DenseView], roi: np.ndarray, depth_range: tuple[float, float],
                cfg: DenseConfig, device: str, window_mask: np.ndarray | None = None,
                noise: float | None = None, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coarse-to-fine NCC sweep of the pixels ``roi``; returns (depth, score) at the reference's size.

    ``window_mask`` (full size): the pixels the NCC windows weigh (default, with ``masked_windows``: the
    aircraft's); ``noise``: the image noise for the detail gate (default: measured inside ``roi``); ``step``:
    the largest inverse-depth step of the coarse sweep (default: ``depth_samples`` planes over ``depth_range``).
    """
    import torch

    h, w = ref.shape
    L = max(1, cfg.levels)
    ys, xs = np.nonzero(roi)
    pad = cfg.window * 2 ** (L - 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + 1 + pad)
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + 1 + pad)

    def gray(v: DenseView):
        g = cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return torch.from_numpy(g).to(device)[None, None]

    ref_full = gray(ref)[..., y0:y1, x0:x1]
    if window_mask is None and cfg.masked_windows and cfg.use_masks and ref.label is not None:
        window_mask = ref.label > 0
    mask_full = None
    if window_mask is not None:
        mask_full = torch.from_numpy(window_mask[y0:y1, x0:x1].astype(np.float32)).to(device)[None, None]
    src_full = [gray(s) for s in sources]
    rel = []
    for s in sources:
        R = s.R @ ref.R.T
        t = s.t - R @ ref.t
        rel.append((torch.tensor(R, dtype=torch.float32, device=device), torch.tensor(t, dtype=torch.float32,
                                                                                        device=device)))
    near, far = depth_range
    inv_hi, inv_lo = 1.0 / near, 1.0 / far
    n_planes = cfg.depth_samples if step is None else max(2, math.ceil((inv_hi - inv_lo) / step - 1e-9) + 1)
    step0 = (inv_hi - inv_lo) / max(n_planes - 1, 1)
    k = cfg.window
    n_best = max(1, math.ceil(len(sources) / 2))
    roi_crop = roi[y0:y1, x0:x1]
    inv = score = None
    spread = None  # the previous level's nearest window-mask pixels

    def offsets():
        return torch.arange(-cfg.refine_radius, cfg.refine_radius + 1, device=device, dtype=torch.float32)

    for level in range(L):
        lv = _prepare_level(ref, sources, roi_crop, (x0, y0), 0.5 ** (L - 1 - level), ref_full, src_full, mask_full,
                            rel, k, device)
        if level == 0:
            hyps = torch.linspace(inv_lo, inv_hi, n_planes, device=device)[:, None, None].expand(-1, lv.hh, lv.ww)
            step = step0
        else:
            inv = torch.nn.functional.interpolate(_smooth(inv, spread)[None, None], size=(lv.hh, lv.ww),
                                                  mode="bilinear", align_corners=False)[0, 0]
            step = step0 * 0.5 ** level * 2 / max(cfg.refine_radius, 1)
            hyps = (inv[None] + offsets()[:, None, None] * step).clamp(inv_lo * 0.9, inv_hi * 1.1)
        spread = lv.spread
        inv, score = best_with_parabola(hyps, _cost(lv, hyps, n_best, k, device), step)
        if level == L - 1:
            # the window follows the current surface (each neighbour at its own depth + a common offset), so a
            # few smoothed re-searches settle slanted skins that fronto-parallel planes only approximate
            fine = step
            for _ in range(cfg.refine_iters):
                fine = fine / 2
                hyps = (_smooth(inv, spread)[None] + offsets()[:, None, None] * fine * 2).clamp(inv_lo * 0.9,
                                                                                               inv_hi * 1.1)
                inv, score = best_with_parabola(hyps, _cost(lv, hyps, n_best, k, device), fine * 2)
        keep = lv.vr[0, 0].sqrt() >= cfg.min_texture
        if cfg.min_detail_snr > 0 and level == L - 1:
            sigma = noise if noise is not None else noise_sigma(lv.rg[0, 0], torch.from_numpy(roi_crop).to(device))
            keep &= window_detail(lv.rg[0, 0], lv.vr[0, 0], k, cfg.detail_order) >= cfg.min_detail_snr * sigma
        score = torch.where(keep, score, torch.full_like(score, -1.0))
    depth = torch.where(score >= cfg.min_ncc, 1.0 / inv, torch.full_like(inv, float("nan")))
    out_d = np.full((h, w), np.nan, np.float32)
    out_s = np.zeros((h, w), np.float32)
    out_d[y0:y1, x0:x1] = depth.cpu().numpy()
    out_s[y0:y1, x0:x1] = score.clamp_min(0).cpu().numpy()
    return out_d, out_s


def median(x, k: int):
    """k x k median filter of a 2-D tensor (edges replicated).

    On CPU for k = 3 or 5, OpenCV's float median (the same values, ~20x faster than unfold + median: 2.5 s of a
    20-view run); elsewhere unfold + median (any k, CUDA)."""
    import torch
    import torch.nn.functional as F

    if x.device.type == "cpu" and k in (3, 5) and x.dtype == torch.float32 and bool(torch.isfinite(x).all()):
        return torch.from_numpy(cv2.medianBlur(np.ascontiguousarray(x.numpy()), k))
    pad = k // 2
    xp = F.pad(x[None, None], (pad, pad, pad, pad), mode="replicate")
    return F.unfold(xp, k).median(dim=1).values.reshape(x.shape)


def best_with_parabola(hyps, costs, step: float):
    """Per-pixel best hypothesis of ``costs`` [D x h x w], refined by a parabola through its neighbours."""
    import torch

    sc, idx = costs.max(0)
    D = len(hyps)
    im = (idx - 1).clamp(0, D - 1)
    ip = (idx + 1).clamp(0, D - 1)
    s_m = costs.gather(0, im[None])[0]
    s_p = costs.gather(0, ip[None])[0]
    denom = s_m - 2 * sc + s_p
    off = torch.where((denom < -1e-6) & (idx > 0) & (idx < D - 1), 0.5 * (s_m - s_p) / denom,
                      torch.zeros_like(sc)).clamp(-0.5, 0.5)
    return hyps.gather(0, idx[None])[0] + off * step, sc
