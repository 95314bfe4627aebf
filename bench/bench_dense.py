"""Module 5: dense MVS against the simulator's truth surface, with and without masks, and its speed.

1. Demo flight (2 drones x 36 images, 960x720) with the truth poses (module 5 on its own) and the
   truth part masks: accuracy (median / 90th percentile distance to the truth surface, in % of the
   wingspan; targets 0.1 % / 0.3 %), completeness of the surface seen by >= 3 views (facing them) within 0.3 %
   of the span (target 85 %), share of points off the aircraft (> 1 % of the span from it; target <= 2 %) with masks and
   the same without masks, part labels against the nearest truth face (target 95 %).
2. Speed: 20 views at 1152x864 (~1 MP) in <= 60 s on 2 cores; peak resident memory of the process; beside it, in
   the same run, OpenCV's StereoSGBM on each drone's adjacent pairs of the same views (two-view disparities, no
   masks, no fusion: a speed peer, not an equal result) and the ratio.
Usage: .venv/bin/python bench/bench_dense.py [--views N] [--skip-unmasked] [--speed-only]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from wing_inspection.core.dense import DenseConfig, dense_reconstruct, prepare_view
from wing_inspection.core.evaluation import (
    distance_to_mesh,
    evaluate_cloud,
    part_label_agreement,
    sample_surface,
    views_seeing,
)
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight


def evaluate(name, res, truth, span, vis, seconds):
    c = res.cloud
    e = evaluate_cloud(c.points, truth, 0.003 * span, truth_samples=vis)
    d = distance_to_mesh(c.points, truth)
    off = float(np.mean(d > 0.01 * span)) if len(d) else float("nan")
    lab = part_label_agreement(c.points, c.parts, truth) if len(c) else float("nan")
    print(f"{name}: {len(c)} points in {seconds:.0f} s; accuracy median {100 * e.accuracy_median_m / span:.3f} % "
          f"of span (target 0.1), p90 {100 * e.accuracy_p90_m / span:.3f} % (target 0.3); completeness "
          f"{100 * e.completeness:.1f} % (target 85); off the aircraft {100 * off:.2f} % (target 2); part labels "
          f"{100 * lab:.1f} % (target 95); skipped {len(res.skipped)}")
    return off, len(c)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=0, help="use only this many flight views (0: all 72)")
    ap.add_argument("--skip-unmasked", action="store_true")
    ap.add_argument("--speed-only", action="store_true", help="only the 20-view ~1 MP timing")
    args = ap.parse_args()
    if args.speed_only:
        return speed()
    cfg = SimConfig.from_preset("demo")
    scene, ref, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(ref, damages)
    span = cfg.aircraft.span_m
    flight = render_flight(cfg, scene)
    if args.views:
        flight = [flight[int(k)] for k in np.linspace(0, len(flight) - 1, args.views).round()]
    samples, faces = sample_surface(truth, 100_000, np.random.default_rng(1))
    cams, poses, depths = [c for _, c, _ in flight], [f.cam_from_world for f, _, _ in flight], [r.depth for _, _, r in flight]
    normals = truth.face_normals()[faces]
    # a view sees a sample only where the sample faces it: the depth test alone also counts the underside of a thin
    # wing or tail behind its top skin (within its 1 % tolerance), which no view sees (printed beside it)
    seen = views_seeing(samples, cams, poses, depths, normals=normals)
    vis = samples[seen >= 3]
    depth_only = views_seeing(samples, cams, poses, depths) >= 3
    # the same surface seen by >= 3 views within 70 deg of its normal: what grazing views add is printed beside it
    seen70 = views_seeing(samples, cams, poses, depths, normals=normals, max_incidence_deg=70.0)
    vis70 = samples[seen70 >= 3]
    sparse, _ = sample_surface(truth, 3000, np.random.default_rng(0))   # stands in for the sparse cloud
    print(f"{len(flight)} views 960x720; {100 * len(vis) / len(samples):.0f} % of the truth surface seen by >= 3 "
          f"(by the depth test alone, without the facing test: {100 * depth_only.mean():.0f} %)")
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in flight]
    t0 = time.perf_counter()
    res = dense_reconstruct(views, sparse, DenseConfig())
    off_m, n_m = evaluate("with masks", res, truth, span, vis, time.perf_counter() - t0)
    e70 = evaluate_cloud(res.cloud.points, truth, 0.003 * span, truth_samples=vis70)
    print(f"completeness of the surface seen by >= 3 views at <= 70 deg incidence ({100 * len(vis70) / len(samples):.0f} "
          f"% of it): {100 * e70.completeness:.1f} %")
    e_d = evaluate_cloud(res.cloud.points, truth, 0.003 * span, truth_samples=samples[depth_only])
    print(f"completeness by the depth test alone ( the hidden undersides of thin parts "
          f"included): {100 * e_d.completeness:.1f} %")
    completeness_breakdown(res.cloud.points, samples[seen >= 3], seen[seen >= 3], normals[seen >= 3], 0.003 * span)
    if not args.skip_unmasked:
        sub = views[::4]
        t0 = time.perf_counter()
        un = dense_reconstruct(sub, sparse, DenseConfig(use_masks=False))
        t_un = time.perf_counter() - t0
        sub_m = dense_reconstruct(sub, sparse, DenseConfig())
        d_un = distance_to_mesh(un.cloud.points, truth)
        d_m = distance_to_mesh(sub_m.cloud.points, truth)
        print(f"Fig. 17 on {len(sub)} views: without masks {len(un.cloud)} points, {100 * np.mean(d_un > 0.01 * span):.1f} % "
              f"off the aircraft ({t_un:.0f} s); with masks {len(sub_m.cloud)} points, "
              f"{100 * np.mean(d_m > 0.01 * span):.2f} % off")
    speed()


def completeness_breakdown(points, samples, seen, normals, threshold_m) -> None:
    """Where the missing surface is: skin facing down (normal z < -0.5: the belly and lower sides, seen only from
    the side by cameras that all look down) against the rest, by the number of views that see it."""
    from scipy.spatial import cKDTree

    nn, _ = cKDTree(points).query(samples, k=1, distance_upper_bound=threshold_m)
    cov = np.isfinite(nn)
    down = normals[:, 2] < -0.5
    print(f"completeness by facing: down {100 * cov[down].mean():.1f} % ({100 * down.mean():.0f} % of the surface "
          f"seen by >= 3 views), the rest {100 * cov[~down].mean():.1f} %")
    for lo, hi in ((3, 8), (8, 20), (20, 40), (40, 10_000)):
        sel = (seen >= lo) & (seen < hi)
        d, r = sel & down, sel & ~down
        views = f"{lo}+" if hi >= 10_000 else f"{lo}-{hi - 1}"
        print(f"  seen by {views} views: down {100 * d.sum() / max(down.sum(), 1):4.1f} % of it, "
              f"{100 * cov[d].mean() if d.any() else 0:5.1f} % covered; the rest {100 * r.sum() / max((~down).sum(), 1):4.1f} "
              f"% of it, {100 * cov[r].mean() if r.any() else 0:5.1f} % covered")


def speed() -> None:
    """20 views at ~1 MP, truth poses and masks: seconds (target <= 60 on 2 cores) and peak memory."""
    cfg1 = SimConfig.from_preset("demo", width=1152, height=864, images_per_drone=10)
    fl = render_flight(cfg1)
    v1 = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl]
    _, ref, damages = build_flight_scene(cfg1)
    sparse, _ = sample_surface(apply_geometric_damage(ref, damages), 3000, np.random.default_rng(0))
    import torch  # noqa: F401  (imported before the clock starts, as a running node has it: 1.5-2 s)

    t0 = time.perf_counter()
    r1 = dense_reconstruct(v1, sparse, DenseConfig(max_image_size=1152))
    t1 = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"speed: {len(v1)} views 1152x864 in {t1:.1f} s (target <= 60 s), {len(r1.cloud)} points; "
          f"peak resident memory {peak:.0f} MiB")
    t_sgbm, n_sgbm, n_px = sgbm_peer(v1)
    print(f"peer: OpenCV StereoSGBM (the common CPU stereo; COLMAP's PatchMatch needs CUDA) on the {n_sgbm} pairs of "
          f"adjacent views of a drone, rectified, whole images, no fusion: {t_sgbm:.1f} s, {n_px / 1e6:.1f} M "
          f"disparities; this stage / peer {t1 / t_sgbm:.2f}")


def sgbm_peer(views) -> tuple[float, int, int]:
    """Seconds of OpenCV's semi-global matching over each drone's adjacent pairs (rectification, SGBM over 256
    disparities: adjacent views at ~1 MP are ~170 px apart on the aircraft, reprojection to depth), the pair count
    and the valid disparities."""
    import cv2

    by_drone: dict[str, list] = {}
    for v in views:                          # names are drone/index
        by_drone.setdefault(v.name.split("/")[0], []).append(v)
    pairs = []
    for vs in by_drone.values():
        vs = sorted(vs, key=lambda v: v.name)
        pairs += list(zip(vs, vs[1:]))
    t0 = time.perf_counter()
    valid = 0
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=256, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_SGBM)
    for a, b in pairs:
        h, w = a.shape
        T = b.cam_from_world @ np.linalg.inv(a.cam_from_world)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(a.K, np.zeros(5), b.K, np.zeros(5), (w, h), T[:3, :3],
                                                    T[:3, 3].reshape(3, 1), alpha=0)
        maps = [cv2.initUndistortRectifyMap(v.K, np.zeros(5), Rr, Pr, (w, h), cv2.CV_32FC1) for v, Rr, Pr in
                ((a, R1, P1), (b, R2, P2))]
        g = [cv2.remap(cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY), *m, cv2.INTER_LINEAR) for v, m in zip((a, b), maps)]
        disp = sgbm.compute(g[0], g[1]).astype(np.float32) / 16.0
        xyz = cv2.reprojectImageTo3D(disp, Q)
        valid += int(np.count_nonzero((disp > 0) & np.isfinite(xyz[..., 2])))
    return time.perf_counter() - t0, len(pairs), valid


if __name__ == "__main__":
    main()
