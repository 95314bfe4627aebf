"""Module 3: pose accuracy on the simulated two-drone flight, and wall time against the COLMAP CLI.

1. Simulated demo flight (2 drones x 36 images at the demo's 960x720, matched as the demo does: one
   time-ordered stream, the feature node's pair rule): registered images, camera-centre and rotation errors after a
   similarity alignment, metric scale from noisy pose priors.
2. ../shared/data/sceaux_castle (11 x 2832x2128): wing-inspect's extract + match + map against the COLMAP
   command-line pipeline (feature_extractor, exhaustive_matcher, mapper; Debian colmap, CPU) in the same run.
Both run with the keypoint refinement (core/keypoint_refine.py) and without it, as its peer.
3. The fast setting, 1024 keypoints with the sequential pair plan (window 2 + 2 retrieved;
   ``wing-inspect sparse --max-keypoints 1024 --pairs sequential --window 2 --retrieval-k 2``), on both, and its
   accuracy peer: the COLMAP CLI on the simulated flight with the calibrated cameras given and fixed.
4. ``--sparse-default``: ``wing-inspect sparse`` as shipped (auto pairs: sequential + retrieval, then more pairs
   and keypoints for the images held weakly) against the COLMAP CLI: Sceaux's wall time, the flight's accuracy.
Usage: .venv/bin/python bench/bench_poses.py [--skip-colmap] [--fast-only] [--verify-px PX] [--flight-seed S]
                                            [--consistency-px PX] [--mapper-seeds N [--mappers A,B]]
  --mapper-seeds the simulated flight's features and matches once, mapped N times with the mapper's and RANSAC's
                 seeds 0..N-1 (PoseConfig.seed), each seed's errors and their median and range; only this.
                 One mapping run cannot judge a change of the matches: dropping 1 % of them at random moved the
                 centre error by up to 0.025 % of span; a change is real when it leaves this range
  --mappers      with --mapper-seeds: incremental,global maps with both (COLMAP's incremental mapper as the peer)
  --flight-seed  another flight over the same scene (the plan's jitter, the sensor noise): the centre error moves
                 from flight to flight (0.101 % of span on seed 0, 0.130 % on seed 1), so judge a
                 change of the matches on two flights or more
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from colmap_cli import colmap_sparse, colmap_sparse_calibrated

from wing_inspection.core import sparse_pipeline
from wing_inspection.core.evaluation import camera_center, evaluate_poses, robust_similarity
from wing_inspection.core.features import FeatureConfig
from wing_inspection.core.keypoint_refine import consistent
from wing_inspection.core.pairs import StreamPairConfig
from wing_inspection.core.poses import PoseConfig, reconstruct, scale_from_pose_priors, to_metric
from wing_inspection.core.sparse_pipeline import PairConfig, matched_features, run_sparse
from wing_inspection.sim.flight import SimConfig, render_flight

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "sceaux_castle"


FAST_KEYPOINTS = 1024
DEMO_PAIRS = PairConfig.stream(StreamPairConfig())   # the demo's (and feature_node's) plan on its time-ordered stream
FAST_PAIRS = PairConfig(mode="sequential", window=2, retrieval_k=2)


def render_demo(seed: int = 0):
    cfg = dataclasses.replace(SimConfig.from_preset("demo"), seed=seed)
    images, cams, truth = {}, {}, {}
    for f, cam, r in render_flight(cfg):   # time order: the drones interleave, as in the demo's stream
        images[f.image_id], cams[f.image_id], truth[f.image_id] = r.rgb, cam, f.cam_from_world
    return cfg, images, cams, truth


def simulated(tmp: Path, demo, refine: bool = True, max_keypoints: int = 2048, verify_px: float = 0.0,
              consistency_px: float | None = None, random_peer: bool = False) -> None:
    """``consistency_px`` None: FeatureConfig's default. ``random_peer``: instead of the matches the local
    consistency check drops, as many of each pair's matches chosen at random (what dropping that many costs)."""
    cfg, images, cams, truth = demo
    fc = FeatureConfig(resize_long_edge=0, refine_keypoints=refine, max_keypoints=max_keypoints, verify_px=verify_px)
    if consistency_px is not None:
        fc = dataclasses.replace(fc, consistency_px=consistency_px)
    if random_peer:
        rng = np.random.default_rng(1)

        def drop_at_random(f0, f1, m, c):
            return m.subset(np.sort(rng.choice(len(m), len(consistent(f0, f1, m, c)), replace=False)))

        sparse_pipeline.consistent = drop_at_random
    t0 = time.perf_counter()
    try:
        model = run_sparse(images, cams, {"flight": list(images)}, tmp / "sim", fc, PoseConfig(), DEMO_PAIRS,
                           progress=False)
    finally:
        sparse_pipeline.consistent = consistent
    t = time.perf_counter() - t0
    span = cfg.aircraft.span_m
    e = evaluate_poses(model.cam_from_world, truth, span_m=span)
    rng = np.random.default_rng(0)
    priors = {k: camera_center(T) + rng.normal(0, 0.01 * span, 3) for k, T in truth.items()}
    scale, _ = scale_from_pose_priors(model, priors)
    label = f"keypoint refinement {'on' if refine else 'off (peer)'}" if max_keypoints == 2048 else \
        f"fast setting ({max_keypoints} keypoints)"
    if verify_px:
        label += f", matches verified within {verify_px:g} px"
    if fc.consistency_px > 0:
        label += (f", as many matches dropped at random as the {fc.consistency_px:g} px local consistency drops"
                  if random_peer else f", matches locally consistent within {fc.consistency_px:g} px")
    print(f"simulated flight, {label}: {e.registered}/{e.total} registered in {t:.0f} s, "
          f"reprojection {model.mean_reproj_error_px:.2f} px")
    print(f"  centre error median {100 * e.center_median_frac:.3f} % of span (target 0.1 %), max {1000 * e.center_max_m:.1f} mm;"
          f" rotation median {e.rotation_median_deg:.3f} deg (target 0.1), max {e.rotation_max_deg:.3f}")
    print(f"  metric scale from priors (1 % of span noise): {scale.metres_per_unit:.5f} m/unit "
          f"+- {100 * scale.std / scale.metres_per_unit:.2f} %,"
          f" error against truth {100 * (scale.metres_per_unit / e.scale - 1):+.2f} %")
    a, b = known_baseline(model, truth)
    length = float(np.linalg.norm(camera_center(truth[a]) - camera_center(truth[b])))
    metric, (s_len, _, _) = to_metric(model, known_length=(a, b, length, 0.0))
    print(f"  metric scale from a known length ({length:.3f} m between the cameras of {a} and {b}): "
          f"error against truth {100 * (s_len / e.scale - 1):+.2f} % (target 0.5 %)")


def seed_sweep(tmp: Path, demo, n: int, fc: FeatureConfig, mappers: tuple[str, ...] = ("incremental",)) -> None:
    """The flight's matches once (as :func:`simulated` makes them), mapped with the seeds 0..n-1 by each mapper
    (PoseConfig.mapper; the first is the peer of the others: time and error ratios)."""
    cfg, images, cams, truth = demo
    span = cfg.aircraft.span_m
    t0 = time.perf_counter()
    features, matches, pc = matched_features(images, cams, {"flight": list(images)}, fc, PoseConfig(),
                                             DEMO_PAIRS, progress=False)
    print(f"simulated flight, features and matches once ({sum(len(m) for m in matches.values())} matches, "
          f"consistency {fc.consistency_px:g} px, verification {fc.verify_px:g} px): {time.perf_counter() - t0:.0f} s")
    summary = {}
    for mapper in mappers:
        rows = []
        for seed in range(n):
            t0 = time.perf_counter()
            model = reconstruct(features, matches, cams, tmp / f"{mapper}{seed}",
                                dataclasses.replace(pc, seed=seed, mapper=mapper), images=images)
            e = evaluate_poses(model.cam_from_world, truth, span_m=span)
            rows.append((100 * e.center_median_frac, e.rotation_median_deg, e.registered, time.perf_counter() - t0))
            print(f"  {mapper} mapper seed {seed}: {e.registered}/{e.total} registered in {rows[-1][3]:.0f} s; centre "
                  f"error median {rows[-1][0]:.3f} % of span, max {1000 * e.center_max_m:.1f} mm; rotation median "
                  f"{e.rotation_median_deg:.3f} deg; reprojection {model.mean_reproj_error_px:.2f} px", flush=True)
        c, r = np.array([x[0] for x in rows]), np.array([x[1] for x in rows])
        summary[mapper] = (float(np.median(c)), float(np.median([x[3] for x in rows])))
        print(f"  {mapper}, {n} seeds: centre error median {np.median(c):.3f} % of span (range {c.min():.3f}-"
              f"{c.max():.3f}, target 0.1 %); rotation median {np.median(r):.3f} deg (range {r.min():.3f}-{r.max():.3f});"
              f" registered {min(x[2] for x in rows)}-{max(x[2] for x in rows)}; {summary[mapper][1]:.1f} s a mapping")
    peer = mappers[0]
    for mapper in mappers[1:]:
        print(f"  {mapper} against {peer}: centre error x{summary[mapper][0] / summary[peer][0]:.2f}, "
              f"time x{summary[mapper][1] / summary[peer][1]:.2f}")


def known_baseline(model, truth) -> tuple[str, str]:
    """The two registered images farthest apart: a baseline measured between two of the flight's positions."""
    ids = sorted(set(model.cam_from_world) & set(truth))
    c = np.array([camera_center(truth[i]) for i in ids])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return ids[i], ids[j]


def colmap_simulated(tmp: Path, demo) -> None:
    """The accuracy peer of the fast setting: the COLMAP CLI on the demo flight, calibrated cameras fixed."""
    cfg, images, cams, truth = demo
    peer = colmap_sparse_calibrated(images, cams, tmp / "colmap_sim")
    if peer is None:
        print("simulated flight: COLMAP CLI not run (missing)")
        return
    t, poses, rec = peer
    e = evaluate_poses(poses, truth, span_m=cfg.aircraft.span_m)
    print(f"simulated flight, COLMAP CLI (exhaustive, calibrated cameras fixed): {e.registered}/{e.total} registered in "
          f"{t:.0f} s, reprojection {rec.compute_mean_reprojection_error() if rec else float('nan'):.2f} px")
    print(f"  centre error median {100 * e.center_median_frac:.3f} % of span, max {1000 * e.center_max_m:.1f} mm;"
          f" rotation median {e.rotation_median_deg:.3f} deg, max {e.rotation_max_deg:.3f}")
    # COLMAP sometimes registers a few images far off (mirrored); the least-squares alignment above then smears
    # them over every camera, so also align robustly and count them
    ids = sorted(set(poses) & set(truth))
    if len(ids) >= 3:
        ce = np.array([camera_center(poses[i]) for i in ids])
        ct = np.array([camera_center(truth[i]) for i in ids])
        sc, R, tr = robust_similarity(ce, ct, min_inlier=0.01 * cfg.aircraft.span_m)
        err = np.linalg.norm(sc * ce @ R.T + tr - ct, axis=1)
        far = int((err > 0.05 * cfg.aircraft.span_m).sum())
        print(f"  robust alignment: centre error median {100 * np.median(err) / cfg.aircraft.span_m:.3f} % of span; "
              f"{far} registered image(s) more than 5 % of span off")


def load_sceaux():
    """The 11 photos (name -> RGB) and their camera (K.txt, no distortion)."""
    import cv2

    from wing_inspection.core.camera import CameraModel

    images = {f.name: cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in sorted(DATA.glob("*.JPG"))}
    K = np.loadtxt(DATA / "K.txt")
    return images, {n: CameraModel(2832, 2128, K, np.zeros(5)) for n in images}


def sceaux_fast(tmp: Path, t_colmap: float | None) -> None:
    images, cams = load_sceaux()
    t0 = time.perf_counter()
    model = run_sparse(images, cams, {"c": sorted(images)}, tmp / "fast", FeatureConfig(max_keypoints=FAST_KEYPOINTS),
                       PoseConfig(refine_intrinsics=True), FAST_PAIRS, progress=False)
    t = time.perf_counter() - t0
    ratio = f"wall-time ratio ours/COLMAP {t / t_colmap:.2f} (target <= 0.33)" if t_colmap else "no COLMAP peer"
    print(f"sceaux, fast setting ({FAST_KEYPOINTS} keypoints, window {FAST_PAIRS.window} + {FAST_PAIRS.retrieval_k} "
          f"retrieved): {t:6.1f} s, {len(model.registered)}/11 registered, {len(model.points)} points, "
          f"{model.mean_reproj_error_px:.3f} px; {ratio}")


def sceaux(tmp: Path, run_colmap: bool, refine: bool = True) -> float | None:
    images, cams = load_sceaux()
    t0 = time.perf_counter()
    model = run_sparse(images, cams, {"c": sorted(images)}, tmp / "ours", FeatureConfig(refine_keypoints=refine),
                       PoseConfig(refine_intrinsics=True), PairConfig(mode="exhaustive"), progress=False)
    t_ours = time.perf_counter() - t0
    print(f"sceaux, keypoint refinement {'on' if refine else 'off'}: wing-inspect {t_ours:6.1f} s, "
          f"{len(model.registered)}/11 registered, {len(model.points)} points, "
          f"{model.mean_reproj_error_px:.3f} px")
    peer = colmap_sparse(DATA, tmp / "colmap") if run_colmap and refine else None
    if not refine:
        return None
    if peer is None:
        print("  COLMAP CLI not run (missing or --skip-colmap)")
        return None
    t_colmap, rec = peer
    print(f"sceaux: COLMAP CLI {t_colmap:6.1f} s, {rec.num_reg_images()}/11 registered, {rec.num_points3D()} points, "
          f"{rec.compute_mean_reprojection_error():.3f} px;  wall-time ratio ours/COLMAP {t_ours / t_colmap:.2f} "
          "(target <= 0.33)")
    return t_colmap


def sparse_default(tmp: Path, demo, run_colmap: bool) -> None:
    """``wing-inspect sparse`` as shipped (auto pairs: 1024 keypoints first, 2048 where an image needs them)
    against the COLMAP CLI in the same run: wall time on Sceaux, camera-centre error on the simulated flight."""
    fc = FeatureConfig()
    images, cams = load_sceaux()
    peer = colmap_sparse(DATA, tmp / "colmap_default") if run_colmap else None
    t0 = time.perf_counter()
    model = run_sparse(images, cams, {"c": sorted(images)}, tmp / "default", fc, PoseConfig(), PairConfig(),
                       progress=False)
    t = time.perf_counter() - t0
    line = (f"sceaux, sparse as shipped: {t:6.1f} s, {len(model.registered)}/11 registered, {len(model.points)} "
            f"points, {model.mean_reproj_error_px:.3f} px, {model.timings.get('pairs')} pairs")
    if peer:
        line += (f"; COLMAP CLI {peer[0]:6.1f} s, {peer[1].num_reg_images()}/11, "
                 f"{peer[1].compute_mean_reprojection_error():.3f} px; wall-time ratio ours/COLMAP "
                 f"{t / peer[0]:.2f} (target <= 0.33)")
    print(line, flush=True)
    cfg, dimages, dcams, truth = demo
    seqs: dict[str, list[str]] = {}
    for i in dimages:
        seqs.setdefault(i.split("/")[0], []).append(i)
    t0 = time.perf_counter()
    model = run_sparse(dimages, dcams, seqs, tmp / "default_sim", fc, PoseConfig(), PairConfig(), progress=False)
    e = evaluate_poses(model.cam_from_world, truth, span_m=cfg.aircraft.span_m)
    print(f"simulated flight, sparse as shipped: {e.registered}/{e.total} registered in {time.perf_counter() - t0:.0f}"
          f" s, {model.timings.get('pairs')} pairs; centre error median {100 * e.center_median_frac:.3f} % of span, "
          f"rotation median {e.rotation_median_deg:.3f} deg", flush=True)
    if run_colmap:
        colmap_simulated(tmp, demo)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-colmap", action="store_true")
    ap.add_argument("--fast-only", action="store_true", help="the fast setting and the COLMAP peers only")
    ap.add_argument("--verify-px", type=float, default=0.0,
                    help="also map the simulated flight from matches verified within this many px (FeatureConfig."
                         "verify_px), beside the default")
    ap.add_argument("--flight-seed", type=int, default=0, help="another flight over the same scene (default 0)")
    ap.add_argument("--consistency-px", type=float, default=-1.0,
                    help="also map the simulated flight with the local consistency check at this many px "
                         "(FeatureConfig.consistency_px; 0: off) and, as its peer, with as many matches dropped at "
                         "random in each pair")
    ap.add_argument("--mapper-seeds", type=int, default=0,
                    help="only map the simulated flight's matches with this many mapper seeds (with --verify-px "
                         "and --consistency-px as given, else the defaults) and print the spread")
    ap.add_argument("--mappers", default="incremental",
                    help="with --mapper-seeds: the mappers to run, comma-separated, the first as the peer "
                         "(e.g. incremental,global)")
    ap.add_argument("--sparse-default", action="store_true",
                    help="only `wing-inspect sparse` as shipped against the COLMAP CLI (Sceaux's wall time, the "
                         "simulated flight's accuracy)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        demo = render_demo(args.flight_seed)
        if args.sparse_default:
            return sparse_default(Path(tmp), demo, not args.skip_colmap)
        if args.flight_seed:
            print(f"simulated flight seed {args.flight_seed}")
        if args.mapper_seeds > 0:
            fc = FeatureConfig(resize_long_edge=0, verify_px=args.verify_px)
            if args.consistency_px >= 0:
                fc = dataclasses.replace(fc, consistency_px=args.consistency_px)
            return seed_sweep(Path(tmp), demo, args.mapper_seeds, fc, tuple(args.mappers.split(",")))
        if args.verify_px > 0:
            simulated(Path(tmp) / "verified", demo, True, verify_px=args.verify_px)
        if args.consistency_px >= 0:
            simulated(Path(tmp) / "consistent", demo, True, consistency_px=args.consistency_px)
            if args.consistency_px > 0:
                simulated(Path(tmp) / "random", demo, True, consistency_px=args.consistency_px, random_peer=True)
        if not args.fast_only:
            for refine in (True, False):   # the refinement's peer: the detector's keypoints as they are
                simulated(Path(tmp) / f"r{int(refine)}", demo, refine)
        simulated(Path(tmp) / "fast", demo, True, FAST_KEYPOINTS)
        if not args.skip_colmap:
            colmap_simulated(Path(tmp), demo)
        if not args.fast_only:
            t_colmap = sceaux(Path(tmp) / "r1", not args.skip_colmap, True)
            sceaux(Path(tmp) / "r0", False, False)
        else:
            peer = None if args.skip_colmap else colmap_sparse(DATA, Path(tmp) / "colmap_fast")
            t_colmap = peer[0] if peer else None
            if peer:
                print(f"sceaux: COLMAP CLI {peer[0]:6.1f} s, {peer[1].num_reg_images()}/11 registered")
        sceaux_fast(Path(tmp), t_colmap)


if __name__ == "__main__":
    main()
