"""Offline modules 2 + 3: images -> features -> pairs -> matches -> poses and sparse cloud, files in, files out."""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.features import FeatureConfig, Features, Matches, make_extractor
from wing_inspection.core.keypoint_refine import LazyRefineImages, RefineConfig, consistent, refine_stream
from wing_inspection.core.matching import match_features, verified
from wing_inspection.core.pairs import (
    StreamPairConfig,
    exhaustive_pairs,
    global_descriptors,
    image_signature,
    retrieval_pairs,
    sequential_pairs,
    stream_pairs,
)
from wing_inspection.core.poses import PoseConfig, PoseError, SparseModel, plot_poses, reconstruct, to_metric

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PairConfig:
    """Which image pairs are matched (:mod:`wing_inspection.core.pairs`)."""

    mode: str = field(default="auto", metadata={
        "help": "auto (exhaustive up to exhaustive_up_to images; else sequential, then more pairs and keypoints "
                "for the images that need them), exhaustive, sequential (each sequence's next images plus a VLAD "
                "retrieval over the whole set), or stream (the feature node's rule over one time-ordered stream)"})
    window: int = field(default=2, metadata={"help": "sequential, stream, auto: next images of the same sequence"})
    retrieval_k: int = field(default=2, metadata={
        "help": "sequential, stream, auto: plus the k most similar images"})
    cache_size: int = field(default=40, metadata={"help": "stream: earlier images a new one may be matched with"})
    exhaustive_up_to: int = field(default=8, metadata={"help": "auto: every pair for this many images or fewer"})
    strong_matches: int = field(default=100, metadata={
        "help": "auto: a pair with this many matches holds its images (matches at the feature network's size)"})
    min_strong_pairs: int = field(default=2, metadata={
        "help": "auto: an image held by fewer strong pairs gets its next retrieval_k similar images matched, then "
                "all of max_keypoints"})
    first_keypoints: float = field(default=0.5, metadata={
        "help": "auto: the first pass extracts this share of max_keypoints (0-1; 1: all of them from the start)"})

    @classmethod
    def stream(cls, cfg: StreamPairConfig) -> PairConfig:
        """The stream rule with the feature node's sizes."""
        return cls(mode="stream", window=cfg.window, retrieval_k=cfg.retrieval_k, cache_size=cfg.cache_size)


def select_pairs(features: Mapping[str, Features], sequences: Mapping[str, list[str]], cfg: PairConfig) -> list[tuple[str, str]]:
    ids = [i for seq in sequences.values() for i in seq]
    if cfg.mode == "stream":
        cfg_s = StreamPairConfig(cfg.window, cfg.retrieval_k, cfg.cache_size)
        signatures = {i: image_signature(features[i]) for i in ids}
        return [p for seq in sequences.values() for p in stream_pairs(seq, signatures, cfg_s)]
    if cfg.mode == "exhaustive" or (cfg.mode == "auto" and len(ids) <= cfg.exhaustive_up_to):
        return exhaustive_pairs(ids)
    pairs = sequential_pairs(dict(sequences), cfg.window)
    if cfg.retrieval_k > 0:
        pairs += retrieval_pairs(global_descriptors(dict(features)), cfg.retrieval_k, exclude=set(pairs))
    return pairs


def weak_images(ids, matches: Mapping[tuple[str, str], Matches], cfg: PairConfig) -> list[str]:
    """The images held by fewer than ``min_strong_pairs`` pairs of ``strong_matches`` matches or more."""
    strong = collections.Counter()
    for (a, b), m in matches.items():
        if len(m) >= cfg.strong_matches:
            strong[a] += 1
            strong[b] += 1
    return [i for i in ids if strong[i] < cfg.min_strong_pairs]


def _strengthen(features: dict[str, Features], matches: dict[tuple[str, str], Matches], images, masks,
                feature_cfg: FeatureConfig, pair_cfg: PairConfig, match) -> None:
    """``auto``'s second look (in place): the images the first plan holds weakly get their next ``retrieval_k``
    most similar images matched; those still weak are extracted again with all of ``feature_cfg.max_keypoints``
    (the first pass took ``first_keypoints`` of them) and matched anew with all their partners.
    ``match(pairs)`` -> {pair: Matches}."""
    weak = weak_images(list(features), matches, pair_cfg)
    if not weak:
        return
    desc = global_descriptors(features)
    ranked = {i: [j for j in sorted(desc, key=lambda j: -float(desc[i] @ desc[j])) if j != i]
              for i in weak if i in desc}
    have = {frozenset(q) for q in matches}
    extra = []
    for i in weak:
        for j in [j for j in ranked.get(i, []) if frozenset((i, j)) not in have][: pair_cfg.retrieval_k]:
            have.add(frozenset((i, j)))
            extra.append((i, j) if i < j else (j, i))
    matches.update(match(extra))
    still = weak_images(weak, matches, pair_cfg)
    log.info("pairs for weakly held images: %d weak, %d pairs added, %d still weak", len(weak), len(extra), len(still))
    if not still:
        return
    if all(len(features[i]) >= feature_cfg.max_keypoints for i in still):
        return   # they have every keypoint already: more would not come
    extractor = make_extractor(feature_cfg)
    for i in still:
        features[i] = extractor.extract(images[i], None if masks is None else masks.get(i))
    again = [q for q in matches if q[0] in still or q[1] in still]
    matches.update(match(again))
    log.info("%d images extracted again with %d keypoints, %d pairs matched anew; %d still weak", len(still),
             feature_cfg.max_keypoints, len(again), len(weak_images(still, matches, pair_cfg)))


def _progress(items, desc: str, enabled: bool):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="it")


def run_sparse(images: Mapping[str, np.ndarray], cameras: Mapping[str, CameraModel], sequences: Mapping[str, list[str]],
               out: Path, feature_cfg: FeatureConfig = FeatureConfig(), pose_cfg: PoseConfig = PoseConfig(),
               pair_cfg: PairConfig = PairConfig(), masks: Mapping[str, np.ndarray] | None = None,
               progress: bool = True, pose_priors: Mapping[str, np.ndarray] | None = None,
               known_length: tuple[str, str, float, float] | None = None, workers=None) -> SparseModel:
    """Features, matches and poses of ``images`` (id -> RGB); writes ``out/sparse/`` (COLMAP), ``out/poses.json``,
    ``out/sparse_points.ply``, ``out/poses.png`` (Fig. 14) and ``out/sparse_stats.json``.

    With ``pose_priors`` or a ``known_length`` (see :func:`~wing_inspection.core.poses.to_metric`) everything
    is written in metres, the scale's uncertainty in ``poses.json``; without, the model is up to scale.
    ``workers``: see :func:`matched_features`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    features, matches, pose_cfg = matched_features(images, cameras, sequences, feature_cfg, pose_cfg, pair_cfg, masks,
                                                   progress, workers, timings)
    model = reconstruct(features, matches, cameras, out / "colmap", pose_cfg, images=images)
    model.timings = {**timings, "mapping": model.seconds}
    try:
        model, frame = to_metric(model, pose_priors, known_length)
    except PoseError as e:  # keep the work: the model up to scale, then the reason
        write_model(model, out)
        raise PoseError(f"{e}; the model was written up to scale to {out}") from e
    write_model(model, out, frame)
    return model


def matched_features(images: Mapping[str, np.ndarray], cameras: Mapping[str, CameraModel],
                     sequences: Mapping[str, list[str]], feature_cfg: FeatureConfig = FeatureConfig(),
                     pose_cfg: PoseConfig = PoseConfig(), pair_cfg: PairConfig = PairConfig(),
                     masks: Mapping[str, np.ndarray] | None = None, progress: bool = True, workers=None,
                     timings: dict[str, float] | None = None):
    """What :func:`run_sparse` maps: ``(features, matches, pose_cfg)``, the keypoints refined and the matches
    checked as ``feature_cfg`` says, ``pose_cfg``'s pixel threshold scaled to the resolution the network saw.
    ``workers`` (a :class:`~wing_inspection.core.workers.RayWorkers`): extraction and matching run there.
    ``timings``: filled with the seconds of ``features``, ``matching`` and ``refinement`` (and ``pairs``).
    ``pair_cfg.mode`` auto over more than ``exhaustive_up_to`` images: the first pass extracts ``first_keypoints``
    of ``max_keypoints`` (on ``workers``: all of them), then the weakly held images get more pairs and keypoints.
    Fewer than 2 images: :class:`PoseError` (there is nothing to match)."""
    if len(images) < 2:
        raise PoseError(f"{len(images)} usable image{'s' if len(images) != 1 else ''}: poses need at least 2 "
                        "(check the topic, the image folder, or the frames dropped as unreadable)")
    ids = list(images)
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    if workers is not None:
        log.info("features and matches on %d Ray workers", workers.size)
        features = dict(zip(ids, workers.extract([images[i] for i in ids],
                                                 [None if masks is None else masks.get(i) for i in ids]), strict=True))
        timings["features"], t0 = time.perf_counter() - t0, time.perf_counter()
        pairs = select_pairs(features, sequences, pair_cfg)
        matches = dict(zip(pairs, workers.match([(features[a], features[b]) for a, b in pairs]), strict=True))
    else:
        first = feature_cfg
        if pair_cfg.mode == "auto" and len(ids) > pair_cfg.exhaustive_up_to and pair_cfg.first_keypoints < 1:
            first = dataclasses.replace(feature_cfg, max_keypoints=max(
                64, int(round(pair_cfg.first_keypoints * feature_cfg.max_keypoints))))
        extractor = make_extractor(first)
        features = {i: extractor.extract(images[i], None if masks is None else masks.get(i))
                    for i in _progress(ids, "features", progress)}
        timings["features"], t0 = time.perf_counter() - t0, time.perf_counter()
        pairs = select_pairs(features, sequences, pair_cfg)
        matches = {p: match_features(features[p[0]], features[p[1]], feature_cfg)
                   for p in _progress(pairs, "matches", progress)}
    if pair_cfg.mode == "auto" and len(ids) > pair_cfg.exhaustive_up_to:
        def match(new_pairs):
            if workers is not None:
                return dict(zip(new_pairs, workers.match([(features[a], features[b]) for a, b in new_pairs]),
                                strict=True))
            return {q: match_features(features[q[0]], features[q[1]], feature_cfg) for q in new_pairs}

        _strengthen(features, matches, images, masks, feature_cfg, pair_cfg, match)
    timings["matching"], t0 = time.perf_counter() - t0, time.perf_counter()
    timings["pairs"] = len(matches)
    rcfg = RefineConfig.from_features(feature_cfg)
    if rcfg.enabled:
        # prepared (blurred grey + gradients) on demand, the recent ones kept: not the whole flight at once
        prepared = LazyRefineImages(images, feature_cfg.resize_long_edge, rcfg.blur_sigma)
        order = list(dict.fromkeys([i for seq in sequences.values() for i in seq if i in images] + list(images)))
        features, st = refine_stream(features, matches, prepared, order, rcfg)
        log.info("keypoint refinement: %d of %d keypoints moved onto their matches", st["moved"], st["keypoints"])
    if feature_cfg.consistency_px > 0:
        n0 = sum(len(m) for m in matches.values())
        matches = {p: consistent(features[p[0]], features[p[1]], m, feature_cfg) for p, m in matches.items()}
        log.info("local consistency: %d of %d matches kept", sum(len(m) for m in matches.values()), n0)
    if feature_cfg.verify_px > 0:
        n0 = sum(len(m) for m in matches.values())
        matches = {p: verified(features[p[0]], features[p[1]], m, feature_cfg, cameras.get(p[0]), cameras.get(p[1]))
                   for p, m in matches.items()}
        log.info("two-view verification: %d of %d matches kept", sum(len(m) for m in matches.values()), n0)
    timings["refinement"] = time.perf_counter() - t0
    # keypoints are only as precise as the resolution the network saw: scale the pixel thresholds with it
    long_edge = max(max(im.shape[:2]) for im in images.values())
    if feature_cfg.resize_long_edge and long_edge > feature_cfg.resize_long_edge:
        pose_cfg = dataclasses.replace(pose_cfg, max_error_px=pose_cfg.max_error_px * long_edge / feature_cfg.resize_long_edge)
    return features, matches, pose_cfg


def write_model(model: SparseModel, out: Path, frame: tuple | None = None) -> None:
    """COLMAP model into ``out/sparse`` and our own JSON/PLY/PNG beside it.

    ``frame`` ``(s, R, t)``: ``model`` was :meth:`~SparseModel.transformed` by it, while its COLMAP files
    (``model.model_dir``) are still in the solver's frame; they are written transformed the same way.
    """
    sparse = out / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    shutil.copytree(model.model_dir, sparse)
    if frame is not None:
        import pycolmap

        rec = pycolmap.Reconstruction(str(sparse))
        rec.transform(pycolmap.Sim3d(frame[0], pycolmap.Rotation3d(frame[1]), frame[2]))
        rec.write(str(sparse))
    from wing_inspection.core.upstream import written_whole

    poses = {k: np.round(T, 10).tolist() for k, T in sorted(model.cam_from_world.items())}
    with written_whole(out / "poses.json") as tmp:   # a reader never sees half of it (a live pose node rewrites it)
        tmp.write_text(json.dumps({
            "frame": "model" if model.scale is None else "metric", "convention": "cam_from_world 4x4",
            "scale": None if model.scale is None else model.scale.to_json(),
            "note": "up to scale: no pose priors or known length given" if model.scale is None else "",
            "cam_from_world": poses}, indent=1) + "\n")
    stats = {k: {"registered": s.registered, "keypoints": s.num_keypoints, "observations": s.num_observations,
                 "mean_reproj_error_px": None if np.isnan(s.mean_reproj_error_px) else round(s.mean_reproj_error_px, 4)}
             for k, s in sorted(model.stats.items())}
    # the stats and the plot are written whole: a live pose node rewrites them on every update while the
    # inspection node may be reading them (core/upstream.py)
    with written_whole(out / "sparse_stats.json") as tmp:
        tmp.write_text(json.dumps({
            "registered": len(model.registered), "images": len(model.stats), "points": int(len(model.points)),
            "mean_track_length": float(model.track_lengths.mean()) if len(model.track_lengths) else 0.0,
            "mean_reproj_error_px": model.mean_reproj_error_px, "seconds": model.seconds, "per_image": stats},
            indent=1) + "\n")
    _write_ply(out / "sparse_points.ply", model.points, model.colors)
    if model.cam_from_world:
        with written_whole(out / "poses.png") as tmp:
            plot_poses(model, tmp)


def _write_ply(path: Path, pts: np.ndarray, cols: np.ndarray) -> None:
    v = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    if len(pts):
        v["x"], v["y"], v["z"] = pts.T.astype(np.float32)
        v["red"], v["green"], v["blue"] = cols.T
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    path.write_bytes(header.encode() + v.tobytes())
