"""Which image pairs are matched.

A flight is one time-ordered stream (drones flying together interleave, so neighbours in time are cross-drone
pairs): each image is matched with the previous ``window`` images and with the ``retrieval_k`` most similar
older images among the last ``cache_size`` (:func:`stream_partners`). The feature node applies that rule image by
image as they arrive, the offline pipeline over the whole recorded stream (:func:`stream_pairs`): both pick the
same pairs. A photo set known up front (``wing-inspect sparse``) may instead pair exhaustively, or each
sequence's neighbours plus a retrieval over the whole set (VLAD, :func:`global_descriptors`).
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from wing_inspection.core.features import Features

SIGNATURE_WORDS = 64   # codebook size of image_signature


@dataclass(frozen=True)
class StreamPairConfig:
    """The stream rule's sizes (ROS parameters of feature_node, ``config/feature_node.yaml``)."""

    window: int = field(default=2, metadata={"help": "match each image with this many previous images (>= 0)"})
    retrieval_k: int = field(default=1, metadata={
        "help": "plus this many most similar older images in the cache (loops of the orbit; 0: none)"})
    cache_size: int = field(default=40, metadata={"help": "earlier images kept for matching (bounded memory)"})


def image_signature(f: Features, n_words: int = SIGNATURE_WORDS, seed: int = 0) -> np.ndarray:
    """A retrieval signature of one image that needs no vocabulary of the flight: VLAD (Jegou et al. 2010) on a
    fixed codebook of ``n_words`` random unit directions (seeded), power- and intra-normalised, as a unit vector
    (zeros without keypoints). An image's signature never changes as the flight goes on, so a node can pair an
    image the moment it arrives and the offline path pairs the recorded stream the same way."""
    d = f.descriptors
    if len(d) == 0:
        return np.zeros(n_words * max(f.dim, 1), np.float32)
    return vlad(d, _codebook(n_words, d.shape[1], seed)).astype(np.float32)


def vlad(descriptors: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """VLAD of one image's descriptors over ``centers``: residuals summed per nearest centre, power- and
    intra-normalised, as one unit vector."""
    assign = np.argmax(descriptors @ centers.T, axis=1)
    v = np.zeros_like(centers)
    np.add.at(v, assign, descriptors - centers[assign])
    v = np.sign(v) * np.sqrt(np.abs(v))                                    # power normalisation
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)       # intra-normalisation
    v = v.ravel()
    return v / max(float(np.linalg.norm(v)), 1e-12)


@functools.lru_cache(maxsize=8)
def _codebook(n_words: int, dim: int, seed: int) -> np.ndarray:
    C = np.random.default_rng(seed).normal(size=(n_words, dim)).astype(np.float32)
    C /= np.linalg.norm(C, axis=1, keepdims=True)
    C.flags.writeable = False
    return C


def stream_partners(cache: Sequence[np.ndarray], signature: np.ndarray, cfg: StreamPairConfig) -> list[int]:
    """Indices into ``cache`` (the earlier images' signatures, oldest first) of the images a new image with
    ``signature`` is matched with: the previous ``window`` (latest first), then the ``retrieval_k`` most similar
    older ones (none for an image without keypoints)."""
    n = len(cache)
    w = min(max(cfg.window, 0), n)
    out = list(range(n - 1, n - 1 - w, -1))
    older = list(range(n - w))
    if older and cfg.retrieval_k > 0 and np.any(signature):
        sims = [float(signature @ cache[i]) for i in older]
        out += [older[i] for i in np.argsort(sims)[::-1][: cfg.retrieval_k]]
    return out


def stream_pairs(stream: Sequence[str], signatures: Mapping[str, np.ndarray],
                 cfg: StreamPairConfig = StreamPairConfig()) -> list[tuple[str, str]]:
    """:func:`stream_partners` applied to each image of ``stream`` (ids in time order) in turn, with the cache
    the feature node keeps: pairs (earlier, later)."""
    cache: collections.deque = collections.deque(maxlen=max(cfg.cache_size, 1))
    pairs = []
    for image_id in stream:
        for k in stream_partners([signatures[c] for c in cache], signatures[image_id], cfg):
            pairs.append((cache[k], image_id))
        cache.append(image_id)
    return pairs


def sequential_pairs(sequences: dict[str, list[str]], window: int = 3) -> list[tuple[str, str]]:
    """Each image with its next ``window`` images of the same drone (``sequences``: drone -> ids in time order)."""
    pairs = []
    for ids in sequences.values():
        for i, a in enumerate(ids):
            for b in ids[i + 1:i + 1 + window]:
                pairs.append((a, b))
    return pairs


def exhaustive_pairs(ids: list[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(ids) for b in ids[i + 1:]]


def global_descriptors(features: dict[str, Features], n_words: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    """VLAD (Jegou et al. 2010) over a k-means vocabulary of the flight's own descriptors: one unit vector per image."""
    ids = [i for i in features if len(features[i])]
    if not ids:
        return {}
    rng = np.random.default_rng(seed)
    pool = np.concatenate([features[i].descriptors[rng.permutation(len(features[i]))[:500]] for i in ids])
    k = max(1, min(n_words, len(pool) // 10))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    cv2.setRNGSeed(seed)
    _, _, centers = cv2.kmeans(pool.astype(np.float32), k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    return {i: vlad(features[i].descriptors, centers) for i in ids}


def retrieval_pairs(global_desc: dict[str, np.ndarray], k: int = 5,
                    exclude: set[tuple[str, str]] | None = None) -> list[tuple[str, str]]:
    """The ``k`` most similar other images of each image (loop and cross-drone pairs), without duplicates."""
    ids = sorted(global_desc)
    if len(ids) < 2:
        return []
    G = np.stack([global_desc[i] for i in ids])
    sim = G @ G.T
    np.fill_diagonal(sim, -np.inf)
    seen = set(exclude or ())
    seen |= {(b, a) for a, b in seen}
    pairs = []
    for r, a in enumerate(ids):
        for c in np.argsort(-sim[r])[:k]:
            b = ids[c]
            if (a, b) not in seen:
                seen.add((a, b))
                seen.add((b, a))
                pairs.append((a, b))
    return pairs


def covisibility_pairs(cam_from_world: dict[str, np.ndarray], max_angle_deg: float = 45.0, k: int = 8) -> list[tuple[str, str]]:
    """Once poses exist: each image with its ``k`` nearest cameras whose optical axes differ by < ``max_angle_deg``."""
    ids = sorted(cam_from_world)
    C = np.stack([-np.asarray(cam_from_world[i])[:3, :3].T @ np.asarray(cam_from_world[i])[:3, 3] for i in ids])
    Z = np.stack([np.asarray(cam_from_world[i])[2, :3] for i in ids])
    cos = Z @ Z.T
    dist = np.linalg.norm(C[:, None] - C[None], axis=2)
    dist[cos < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for r in range(len(ids)):
        for c in np.argsort(dist[r])[:k]:
            if np.isfinite(dist[r, c]):
                pairs.add(tuple(sorted((ids[r], ids[c]))))
    return sorted(pairs)
