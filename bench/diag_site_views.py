"""Diagnosis: what each view measures at one point of the aircraft, against the truth (truth poses and masks).

A false finding of ``diag_truth_pose_findings.py`` is a place where the fused cloud departs from the truth; this
script asks every view that sees that place what depth it measured there and why. For each view whose truth
depth reaches the point: its centre, the point's pixel, the incidence of its ray on the truth surface, how many
pixels of the 13 x 13 window around the point carry a measured depth, their error against the truth depth
(median, p10, p90; positive: behind the skin), their NCC confidence and the view's sources.

Usage: .venv/bin/python bench/diag_site_views.py X,Y,Z [--undamaged] [--flight-seed S] [--views 11,35,57]
                                                        [--set dense_field=value ...] [--cache F.pkl]
                                                        [--radius MM] [--width PX] [--matte]
  X,Y,Z     the point (aircraft frame, m), e.g. a finding's center_m (one starting with "-" goes after "--")
  --views   only these view indices (the depth of each view takes 1-2 s on 2 cores)
  --cache   keep the rendered views in this file and reuse them (rendering the 72 views takes 1.5 min)
  --radius  also sum up, over the views listed, every pixel whose truth surface point lies within 0.3, 0.3-0.6
            and 0.6-0.9 times this radius of the point (e.g. a damage's centre and radius): how many carry a
            measured depth, its error's median and median absolute value
  --width   render the flight at this width (the demo's 960; height 3/4 of it) and process it at full size
  --matte   render the skin without its specular term

It was used to ask why the demo's 2.5 mm bump (fuselage, R 20 mm) is missed: its crest's depths scatter by
about the bump's height in every view, truth poses, matte, at 960 px and at 1920 px (half the ground sample
distance) alike; what measures more of the crest is a larger window in millimetres, not more pixels.

It showed why the wings' false findings lie where they do: the views from behind read 7-30 mm
behind the skin at y 0.295 because their pixels there lie within 5 px of the silhouette (mask_erode_px 5 removed
them all), whose blurred edge they match (docs/experiments.md, contour_band_px).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle

import numpy as np

from wing_inspection.core.dense import DenseConfig, DenseReconstructor, prepare_view
from wing_inspection.core.evaluation import sample_surface
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight


def _views(args) -> tuple[list, object]:
    made_with = {"undamaged": args.undamaged, "flight_seed": args.flight_seed, "width": args.width,
                 "matte": args.matte}
    if args.cache and os.path.exists(args.cache):
        with open(args.cache, "rb") as fh:
            cached = pickle.load(fh)
        if len(cached) != 3 or cached[2] != made_with:
            old = cached[2] if len(cached) == 3 else "an older version of this script"
            raise SystemExit(f"{args.cache} holds views rendered with {old}, not {made_with}: "
                             "remove it or name another --cache")
        return cached[0], cached[1]
    if args.matte:
        from diag_truth_pose_findings import render_matte  # beside this script

        render_matte()
    size = {"width": args.width, "height": args.width * 3 // 4} if args.width else {}
    cfg = SimConfig.from_preset("demo", **({"damage": ()} if args.undamaged else {}), **size)
    scene, reference, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(reference, damages)
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world.copy(), r.part)
             for f, cam, r in render_flight(dataclasses.replace(cfg, seed=args.flight_seed), scene)]
    if args.cache:
        with open(args.cache, "wb") as fh:
            pickle.dump((views, truth, made_with), fh)
    return views, truth


def main() -> None:
    import open3d as o3d
    from diag_truth_pose_findings import _config_with  # beside this script

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("point")
    ap.add_argument("--undamaged", action="store_true")
    ap.add_argument("--flight-seed", type=int, default=0)
    ap.add_argument("--views", default="")
    ap.add_argument("--set", action="append", default=[], help="DenseConfig field=value")
    ap.add_argument("--cache", default="")
    ap.add_argument("--radius", type=float, default=0.0, help="mm")
    ap.add_argument("--width", type=int, default=0)
    ap.add_argument("--matte", action="store_true")
    args = ap.parse_args()
    views, truth = _views(args)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(truth.vertices.astype(np.float32)),
                        o3d.core.Tensor(truth.faces.astype(np.uint32)))
    p = np.array([float(x) for x in args.point.split(",")], float)
    cp = scene.compute_closest_points(o3d.core.Tensor(p[None].astype(np.float32)))
    S = cp["points"].numpy()[0].astype(float)
    n = truth.face_normals()[int(cp["primitive_ids"].numpy()[0])]
    print(f"point on the truth surface {np.round(S, 4).tolist()}, normal {np.round(n, 3).tolist()}")

    def world_rays(v, ys, xs):
        """The pixels' rays in the world frame, scaled to z = 1 in the view: a depth times it is the offset."""
        return np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T @ v.R

    def truth_depth(v, ys, xs):
        o = np.repeat(v.center[None], len(xs), 0)
        hit = scene.cast_rays(o3d.core.Tensor(np.hstack([o, world_rays(v, ys, xs)]).astype(np.float32)))
        return hit["t_hit"].numpy().astype(float)      # the rays have z = 1: t is the depth

    base = DenseConfig(max_image_size=max(DenseConfig().max_image_size, args.width))
    rec = DenseReconstructor(_config_with(args.set, base))
    for v in views:
        rec.add_view(v)
    rec.set_points(sample_surface(truth, 3000, np.random.default_rng(0))[0])
    only = {int(x) for x in args.views.split(",")} if args.views else None
    rings = {"< 0.3 R": (0.0, 0.3), "0.3-0.6 R": (0.3, 0.6), "0.6-0.9 R": (0.6, 0.9)}
    ring_px = {name: [0, []] for name in rings}     # pixels, errors of the measured ones (mm)
    print("view  centre (m)            pixel      inc  measured  error median p10 p90 (mm)  NCC   sources")
    for i, v in enumerate(views):
        if only is not None and i not in only:
            continue
        uv, z = v.project(S[None])
        u, w = uv[0]
        h, W = v.shape
        if not (z[0] > 0 and 6 <= u < W - 6 and 6 <= w < h - 6):
            continue
        if abs(truth_depth(v, np.array([round(w)]), np.array([round(u)]))[0] - z[0]) > 0.003:
            continue                                    # occluded
        ray = S - v.center
        inc = float(np.degrees(np.arccos(-ray @ n / np.linalg.norm(ray))))
        dm = rec.compute_depth(i)
        if dm is None:
            print(f"{i:4d}  skipped: {rec.skipped.get(v.name)}")
            continue
        ui, wi = int(round(u)), int(round(w))
        ys, xs = np.mgrid[wi - 6:wi + 7, ui - 6:ui + 7]
        ys, xs = ys.ravel(), xs.ravel()
        md = dm.depth[ys, xs]
        ok = dm.measured[ys, xs] & np.isfinite(md)
        err = (md - truth_depth(v, ys, xs))[ok] * 1000
        stats = (f"{np.median(err):+6.1f} {np.percentile(err, 10):+6.1f} {np.percentile(err, 90):+6.1f}"
                 if len(err) else "     -      -      -")
        conf = float(np.median(dm.confidence[ys, xs][ok])) if ok.any() else 0.0
        print(f"{i:4d}  {np.array2string(v.center, precision=2, suppress_small=True):22s} ({u:4.0f},{w:4.0f})"
              f"  {inc:4.1f}  {ok.sum():3d}/169   {stats}      {conf:.2f}  {dm.sources}")
        if args.radius:
            r_m = args.radius / 1000
            half = int(np.ceil(v.K[0, 0] * r_m / z[0])) + 2
            ys, xs = np.mgrid[max(wi - half, 0):min(wi + half + 1, h), max(ui - half, 0):min(ui + half + 1, W)]
            ys, xs = ys.ravel(), xs.ravel()
            t = truth_depth(v, ys, xs)
            hit = np.isfinite(t)
            X = v.center + world_rays(v, ys, xs) * np.where(hit, t, 0)[:, None]
            q = np.linalg.norm(X - S, axis=1) / r_m
            md = dm.depth[ys, xs]
            ok = dm.measured[ys, xs] & np.isfinite(md) & hit
            for name, (lo, hi) in rings.items():
                sel = hit & (q >= lo) & (q < hi)
                ring_px[name][0] += int(sel.sum())
                ring_px[name][1].append(((md - t) * 1000)[sel & ok])
    if args.radius:
        print(f"within {args.radius:g} mm of the point (R), every view above: measured pixels, error median, "
              f"median |error| (mm; positive: behind the skin)")
        for name, (total, errs) in ring_px.items():
            e = np.concatenate(errs) if errs else np.zeros(0)
            stats = f"{np.median(e):+.2f}  {np.median(np.abs(e)):.2f}" if len(e) else "-  -"
            print(f"  {name:10s} {len(e):6d} of {total:6d}   {stats}")


if __name__ == "__main__":
    main()
