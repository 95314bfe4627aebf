"""Sub-pixel keypoint refinement of matched features: local-affine Lucas-Kanade, chained along the flight.

A learned detector fires independently in each image, so on smooth aircraft skin the same surface point is
found ~1 px (median) apart in two views 15-30 degrees apart, and 15 % of LightGlue's matches are 3-5 px off.
Refining the keypoints against each other, as Pixel-Perfect SfM (Lindenberger et al., ICCV 2021) does with
dense features, removes most of that error before the mapper sees it.

Here, in grey levels, for one new image and the earlier images it was matched with:

1. Every keypoint of the new image gets one *anchor*: its match in the nearest earlier image in the stream
   (``refs`` come in that order). The anchor's position is final (it was refined when its own image came),
   so the positions of one track agree along a chain instead of being pulled apart by every pair.
2. The local affine map between the two views around the anchor comes from the ``neighbours`` nearest
   matches of that pair (weighted least squares, reweighted against outliers, with a weak prior at the
   pair's global affine for neighbours that all lie on one line). Plain translation-only LK was tried first
   and made poses worse: 15-30 degrees of perspective shear biases it.
3. The new keypoint moves by Gauss-Newton on the zero-mean, unit-variance grey levels of a
   ``(2 half_window + 1)^2`` Gaussian-weighted window, warped by that affine (shading differs between views
   of a glossy skin, so the window is normalised each step). The move is kept when the final NCC reaches
   ``min_ncc`` and it is under ``max_move_px``; otherwise the detector's position stays.
   Optional, off by default: a Gaussian prior (``prior_weight``) at the position the local affine predicts
   for the anchor, and a gate (``max_prediction_gap_px``) on the distance to it. On the demo flight the
   matches still 3-10 px off lie along the weak eigenvector of the window's structure tensor (median |cos|
   1.00): they slipped along panel lines, where grey levels fix a keypoint across the line only. The prior
   puts them back, but it cost pose accuracy there (see ``RefineConfig``).

Images larger than the extractor's working size are refined at that size (the keypoints are no more precise
than what the network saw). Indices never change, so matches stay valid.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from wing_inspection.core.features import Features, Matches, network_scale


@dataclass(frozen=True)
class RefineConfig:
    """Options of the keypoint refinement (part of FeatureConfig's parameters through ``refine_*``)."""

    enabled: bool = True
    half_window: int = 12
    neighbours: int = 16
    min_ncc: float = 0.7
    max_move_px: float = 8.0
    iterations: int = 12
    blur_sigma: float = 1.0
    max_neighbour_px: float = 120.0
    affine_prior: float = 100.0
    # off by default: on the demo flight they raised the matches within 3 px of the truth (90.0 -> 91.5 %) but
    # made the poses worse (0.110 -> 0.130 % of span, 0.051 -> 0.090 deg; the gap alone: 0.104 %, 0.083 deg)
    prior_weight: float = 0.0
    max_prediction_gap_px: float = float("inf")

    @classmethod
    def from_features(cls, fc) -> RefineConfig:
        """The refinement that ``FeatureConfig`` ``fc`` asks for."""
        return cls(enabled=fc.refine_keypoints, half_window=fc.refine_half_window, min_ncc=fc.refine_min_ncc)


@dataclass
class RefineImage:
    """A grey image prepared for refinement (blurred, with gradients) at ``scale`` x the keypoints' pixels."""

    gray: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    scale: float

    @staticmethod
    def working_gray(image: np.ndarray, working_long_edge: int = 0) -> tuple[np.ndarray, float]:
        """``(uint8 grey image at the working size, scale from the keypoints' pixels)``: what a cache keeps."""
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if working_long_edge and max(g.shape) > working_long_edge:
            scale = working_long_edge / max(g.shape)
            return cv2.resize(g, (round(g.shape[1] * scale), round(g.shape[0] * scale)),
                              interpolation=cv2.INTER_AREA), scale
        return g, 1.0

    @classmethod
    def from_gray(cls, gray: np.ndarray, scale: float = 1.0, blur_sigma: float = 1.0) -> RefineImage:
        g = gray.astype(np.float32)
        if blur_sigma > 0:
            g = cv2.GaussianBlur(g, (0, 0), blur_sigma)
        return cls(g, cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0,
                   scale)

    @classmethod
    def from_image(cls, image: np.ndarray, working_long_edge: int = 0, blur_sigma: float = 1.0) -> RefineImage:
        return cls.from_gray(*cls.working_gray(image, working_long_edge), blur_sigma)

    def _px(self, xy: np.ndarray) -> np.ndarray:
        # keypoint pixel (centre convention: integer = pixel centre) at the working scale
        return (xy + 0.5) * self.scale - 0.5


class LazyRefineImages(Mapping):
    """``image id -> RefineImage`` built on first use from ``images`` (id -> RGB or grey), the ``keep`` most
    recently used held. :func:`refine_stream` walks the flight in time order and mostly looks a few images
    back, so a small cache holds what it needs; a far partner (a retrieval pair) is rebuilt in a few ms.
    A prepared float image is 12 bytes per pixel: the demo's 72 views at 960x720 took 600 MB all at once."""

    def __init__(self, images: Mapping[str, np.ndarray], working_long_edge: int = 0, blur_sigma: float = 1.0,
                 keep: int = 16) -> None:
        from collections import OrderedDict

        self.images, self.long_edge, self.blur, self.keep = images, working_long_edge, blur_sigma, max(1, keep)
        self._cache: OrderedDict[str, RefineImage] = OrderedDict()
        self.built = 0

    def __getitem__(self, key: str) -> RefineImage:
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        img = RefineImage.from_image(self.images[key], self.long_edge, self.blur)
        self.built += 1
        self._cache[key] = img
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return img

    def __iter__(self):
        return iter(self.images)

    def __len__(self) -> int:
        return len(self.images)

    def held(self) -> int:
        """How many prepared images are in memory now."""
        return len(self._cache)


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at ``xy [N x P x 2]`` -> ``[N x P]`` (borders replicated)."""
    n = xy.shape[0]
    return cv2.remap(img, xy[..., 0].reshape(n, -1).astype(np.float32), xy[..., 1].reshape(n, -1).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(xy.shape[:-1])


def _global_affine(q_ref: np.ndarray, q_new: np.ndarray) -> np.ndarray:
    """``M [3 x 2]`` with ``q_new ~ [q_ref, 1] M`` over all matches of a pair (least squares, reweighted)."""
    X = np.column_stack([q_ref, np.ones(len(q_ref))])
    wt = np.ones(len(q_ref))
    M = np.zeros((3, 2))
    for _ in range(5):
        M = np.linalg.lstsq(X * wt[:, None], q_new * wt[:, None], rcond=None)[0]
        res = np.linalg.norm(X @ M - q_new, axis=1)
        wt = 1.0 / np.maximum(res / (1.5 * np.median(res) + 1e-6), 1.0)
    return M


def _local_affines(p_ref: np.ndarray, q_ref: np.ndarray, q_new: np.ndarray, k: int, max_dist: float,
                   prior: float = 0.0, leave_one_out: bool = False):
    """Affine ``A [N x 2 x 2]`` and offset ``t [N x 2]`` with ``q_new - p_ref ~ A (q_ref - p_ref) + t`` from the
    ``k`` matches nearest each anchor ``p_ref`` (so ``p_ref + t`` predicts the anchor in the new image);
    ``ok [N]`` where enough near neighbours fixed it. ``prior`` (px^2) pulls each linear part towards the
    pair's global affine: keypoints crowd along panel lines, and 16 neighbours on one line leave the local
    affine undetermined across it (10 % of the demo's matches failed the determinant check for that)."""
    from scipy.spatial import cKDTree

    k = min(k, len(q_ref) - int(leave_one_out))
    if k < 1:
        return np.zeros((len(p_ref), 2, 2)), np.zeros((len(p_ref), 2)), np.zeros(len(p_ref), bool)
    dist, nn = cKDTree(q_ref).query(p_ref, k=k + int(leave_one_out))
    dist, nn = dist.reshape(len(p_ref), -1), nn.reshape(len(p_ref), -1)
    if leave_one_out:   # p_ref are q_ref themselves: each anchor's own match is not its neighbour
        dist, nn = dist[:, 1:], nn[:, 1:]
    X = q_ref[nn] - p_ref[:, None]
    Y = q_new[nn] - p_ref[:, None]
    Xh = np.concatenate([X, np.ones(X.shape[:2] + (1,))], 2)
    wt = np.ones(X.shape[:2])
    D = np.diag([1.0, 1.0, 0.0]) * prior   # no prior on the offset
    P = np.zeros((3, 2))
    if prior > 0:
        P[:2] = _global_affine(q_ref, q_new)[:2]
    M = np.zeros((len(p_ref), 3, 2))
    for _ in range(3):   # least squares, reweighted (1.5 px Huber-like) against wrong neighbours
        Wx = Xh * wt[..., None]
        M = np.linalg.solve(np.einsum("nki,nkj->nij", Wx, Xh) + D + 1e-6 * np.eye(3),
                            np.einsum("nki,nkj->nij", Wx, Y) + D @ P)
        res = np.linalg.norm(np.einsum("nki,nij->nkj", Xh, M) - Y, axis=2)
        wt = 1.0 / np.maximum(res / 1.5, 1.0)
    A = M[:, :2, :].transpose(0, 2, 1)
    det = np.linalg.det(A)
    ok = (k >= 6) & np.isfinite(A).all((1, 2)) & (dist[:, -1] < max_dist) & (det > 0.3) & (det < 3.0)
    return A, M[:, 2, :], ok


def _lk(ref: RefineImage, new: RefineImage, p_ref: np.ndarray, p_new: np.ndarray, A: np.ndarray,
        cfg: RefineConfig, prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton translation of ``p_new`` (working pixels) under the fixed affine ``A``, pulled towards
    ``prior [N x 2]`` with ``cfg.prior_weight`` (in units of the normalised window's Hessian); -> (positions, NCC)."""
    h = cfg.half_window
    gy, gx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    w = np.exp(-(gx ** 2 + gy ** 2) / (2 * max(h / 2, 0.5) ** 2)).ravel()
    w /= w.sum()
    off = np.stack([gx.ravel(), gy.ravel()], 1)

    def normalise(v):
        mu = (v * w).sum(1, keepdims=True)
        sd = np.sqrt(((v - mu) ** 2 * w).sum(1, keepdims=True)) + 1e-6
        return (v - mu) / sd, sd

    T, _ = normalise(_sample(ref.gray, p_ref[:, None] + off[None]))
    warp = np.einsum("nij,pj->npi", A, off)
    d = p_new.copy()
    ncc = np.zeros(len(d))
    lam = cfg.prior_weight if prior is not None else 0.0
    for _ in range(cfg.iterations):
        xy = d[:, None] + warp
        I, sd = normalise(_sample(new.gray, xy))
        Ix, Iy = _sample(new.gx, xy) / sd, _sample(new.gy, xy) / sd
        e = I - T
        a, b, c = (Ix * Ix * w).sum(1), (Ix * Iy * w).sum(1), (Iy * Iy * w).sum(1)
        r0, r1 = (Ix * e * w).sum(1), (Iy * e * w).sum(1)
        if lam > 0:   # MAP step: + lam |d - prior|^2 in the cost
            a, c = a + lam, c + lam
            r0, r1 = r0 + lam * (d[:, 0] - prior[:, 0]), r1 + lam * (d[:, 1] - prior[:, 1])
        det = a * c - b * b + 1e-9
        step = -np.stack([(c * r0 - b * r1) / det, (a * r1 - b * r0) / det], 1)
        d = d + np.clip(np.nan_to_num(step), -1.0, 1.0)
        ncc = (I * T * w).sum(1)
    return d, ncc


@dataclass
class RefineRef:
    """An earlier image to refine against: its final (refined) keypoints, the detector's keypoints (the local
    affines are fitted detector-to-detector, so both sides carry the same kind of error), its prepared image,
    and ``indices [M x 2]``: (index in this image, index in the new image)."""

    keypoints: np.ndarray
    detected: np.ndarray
    image: RefineImage
    indices: np.ndarray


def refine_keypoints(new: Features, new_image: RefineImage, refs: Sequence[RefineRef],
                     cfg: RefineConfig = RefineConfig()) -> tuple[Features, dict]:
    """Refine ``new``'s keypoints against earlier, already refined images ``refs`` (nearest in the stream
    first). Returns the features with moved keypoints (same order, same count) and
    ``{"anchored", "moved", "median_move_px"}``."""
    kp = new.keypoints.astype(np.float64)
    out = kp.copy()
    anchored = np.zeros(len(kp), bool)
    moved = np.zeros(len(kp), bool)
    h, w = new_image.gray.shape
    for ref in refs:
        idx = np.asarray(ref.indices, np.int64).reshape(-1, 2)
        if len(idx) < 6:
            continue
        mine = idx[~anchored[idx[:, 1]]]
        if len(mine) == 0:
            continue
        anchored[mine[:, 1]] = True
        det_ref = np.asarray(ref.detected, np.float64)
        anchor_det = ref.image._px(det_ref[mine[:, 0]])
        A, t, ok = _local_affines(anchor_det, ref.image._px(det_ref[idx[:, 0]]), new_image._px(kp[idx[:, 1]]),
                                  cfg.neighbours, cfg.max_neighbour_px * new_image.scale, cfg.affine_prior)
        if not ok.any():
            continue
        A, t, anchor_det = A[ok], t[ok], anchor_det[ok]
        p_ref = ref.image._px(np.asarray(ref.keypoints, np.float64)[mine[ok, 0]])
        p_new = new_image._px(kp[mine[ok, 1]])
        # where the neighbours put the (refined) anchor in the new image (working pixels)
        pred = anchor_det + t + np.einsum("nij,nj->ni", A, p_ref - anchor_det)
        d, ncc = _lk(ref.image, new_image, p_ref, p_new, A, cfg, pred)
        move = np.linalg.norm(d - p_new, axis=1) / new_image.scale
        gap = np.linalg.norm(d - pred, axis=1) / new_image.scale
        inside = (d[:, 0] >= cfg.half_window) & (d[:, 0] < w - 1 - cfg.half_window) & \
                 (d[:, 1] >= cfg.half_window) & (d[:, 1] < h - 1 - cfg.half_window)
        good = (ncc >= cfg.min_ncc) & (move < cfg.max_move_px) & (gap < cfg.max_prediction_gap_px) & \
            np.isfinite(d).all(1) & inside
        sel = mine[ok][good, 1]
        out[sel] = (d[good] + 0.5) / new_image.scale - 0.5
        moved[sel] = True
    shift = np.linalg.norm(out - kp, axis=1)[moved]
    stats = {"anchored": int(anchored.sum()), "moved": int(moved.sum()),
             "median_move_px": float(np.median(shift)) if len(shift) else 0.0}
    return dataclasses.replace(new, keypoints=out.astype(np.float32)), stats


def refine_stream(features: Mapping[str, Features], matches: Mapping[tuple[str, str], object],
                  images: Mapping[str, RefineImage], order: Sequence[str],
                  cfg: RefineConfig = RefineConfig()) -> tuple[dict[str, Features], dict]:
    """Offline: :func:`refine_keypoints` for every image in ``order`` against its matched predecessors
    (nearest first). ``matches``: (a, b) -> Matches with ``indices`` into a and b."""
    pos = {i: k for k, i in enumerate(order)}
    partners: dict[str, list[tuple[int, str, np.ndarray]]] = {}
    for (a, b), m in matches.items():
        if a not in pos or b not in pos or len(m) == 0:
            continue
        idx = np.asarray(m.indices)
        if pos[a] > pos[b]:
            a, b, idx = b, a, idx[:, ::-1]
        partners.setdefault(b, []).append((pos[b] - pos[a], a, idx))
    out = {i: f for i, f in features.items()}
    n_moved = n_all = 0
    for i in order:
        if not cfg.enabled or i not in partners:
            continue
        refs = [RefineRef(out[a].keypoints, features[a].keypoints, images[a], idx)
                for _, a, idx in sorted(partners[i], key=lambda t: t[0])]
        out[i], st = refine_keypoints(out[i], images[i], refs, cfg)
        n_moved += st["moved"]
        n_all += len(out[i])
    return out, {"moved": n_moved, "keypoints": n_all}


def locally_consistent(kp0: np.ndarray, kp1: np.ndarray, indices: np.ndarray, max_px: float,
                       neighbours: int = 8, max_neighbour_px: float = RefineConfig.max_neighbour_px) -> np.ndarray:
    """Keep mask ``[M]`` of matches ``indices [M x 2]`` (into ``kp0``, ``kp1``) that the local affine map of their
    ``neighbours`` nearest other matches of the pair (robust least squares, leave-one-out) carries to within
    ``max_px`` of their partner. A match without enough near neighbours to judge it is kept.

    A smooth surface seen from two nearby views maps locally affinely, so a correct match agrees with its
    neighbours; LightGlue's wrong matches between adjacent views are near misses (3-10 px) on repeated skin and
    floor texture, or slides along panel lines, and their neighbours put them elsewhere. Unlike an epipolar check
    this also catches an error along the epipolar line. Matches across a depth edge (a wing against the floor)
    have neighbours on both surfaces; the reweighted fit follows the majority, so some right ones are lost there."""
    idx = np.asarray(indices, np.int64).reshape(-1, 2)
    keep = np.ones(len(idx), bool)
    if len(idx) < 7:
        return keep
    q0 = np.asarray(kp0, np.float64)[idx[:, 0]]
    q1 = np.asarray(kp1, np.float64)[idx[:, 1]]
    _, t, ok = _local_affines(q0, q0, q1, neighbours, max_neighbour_px, RefineConfig.affine_prior, leave_one_out=True)
    gap = np.linalg.norm(q0 + t - q1, axis=1)
    keep[ok] = gap[ok] <= max_px
    return keep


def consistent(f0: Features, f1: Features, matches: Matches, cfg) -> Matches:
    """The ``matches`` of ``f0`` and ``f1`` that :func:`locally_consistent` keeps at ``cfg.consistency_px``
    (``FeatureConfig``; px at the network's resolution, scaled to the images'); all of them at 0."""
    if cfg.consistency_px <= 0 or len(matches) == 0:
        return matches
    scale = network_scale(f0, f1, cfg)
    return matches.subset(locally_consistent(f0.keypoints, f1.keypoints, matches.indices, cfg.consistency_px * scale,
                                             max_neighbour_px=RefineConfig.max_neighbour_px * scale))
