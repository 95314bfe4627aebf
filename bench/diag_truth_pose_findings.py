"""Diagnosis: modules 5-6 on the demo flight with truth poses and truth masks, so only dense and deviation errors
remain. Prints the dense accuracy, the deviation statistics and the findings graded against the damage list.

Usage: .venv/bin/python bench/diag_truth_pose_findings.py [--set dense_field=value ...] [--dev field=value ...]
                                                           [--matte] [--pose-noise F] [--undamaged] [--flight-seed S]
  --set        a DenseConfig field, e.g. --set fill_radius_px=0 --set min_detail_snr=0
  --dev        a DeviationConfig field, e.g. --dev measured_only=false --dev tolerance_mm=1.6
  --matte      render the skin without its specular term (is a finding a highlight's virtual image?)
  --pose-noise camera-centre noise as a share of the span (what pose error alone does to the findings)
  --undamaged  the same flight over the aircraft without damage: every finding is false (issue 9 wants none)
  --save       a .pkl of the dense cloud, the mesh, the deviation and the findings, to study them without re-running
  --oracle     drop the views' measured depths by the truth before fusion, to split the findings by cause:
               'error:MM' drops those more than MM mm off the truth surface (what remains comes from the hole and hull
               fills, the mesh and the alignment), 'incidence:DEG' those whose ray meets the truth surface beyond DEG
  --flight-seed another flight over the same aircraft and scene (the plan's jitter, the sensor noise): the false
               findings change by several from flight to flight (undamaged: 11 on seed 0,
               17 on seed 1 and 12 on seed 2), so judge a change on two flights or more

Besides the findings it prints where the dense error lies: the fused points' signed distance to the truth split
into measured points and hole fills per part, and the views' measured depths by the incidence of their rays.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from wing_inspection.core.dense import DenseConfig, DenseReconstructor, DenseResult, dense_reconstruct, prepare_view
from wing_inspection.core.deviation import DeviationConfig, compare_to_reference
from wing_inspection.core.evaluation import distance_to_mesh, evaluate_findings, sample_surface
from wing_inspection.core.surface import MeshConfig, poisson_mesh
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight


def _config_with(items: list[str], base=DenseConfig()):
    """``base`` (a config dataclass) with the ``field=value`` items set."""
    kw = {}
    for item in items:
        key, _, value = item.partition("=")
        kind = type(getattr(base, key))
        kw[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return dataclasses.replace(base, **kw)


def render_matte() -> None:
    """From now on the simulator renders the skin without its specular term."""
    import wing_inspection.sim.render as render

    shiny = render.skin_albedo

    def matte(*a, **k):
        albedo, specular = shiny(*a, **k)
        return albedo, 0.0 * specular

    render.skin_albedo = matte


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", action="append", default=[], help="DenseConfig field=value")
    ap.add_argument("--dev", action="append", default=[], help="DeviationConfig field=value")
    ap.add_argument("--matte", action="store_true")
    ap.add_argument("--pose-noise", type=float, default=0.0)
    ap.add_argument("--undamaged", action="store_true")
    ap.add_argument("--flight-seed", type=int, default=0)
    ap.add_argument("--save", default="")
    ap.add_argument("--oracle", default="", help="error:MM or incidence:DEG (see above)")
    args = ap.parse_args()
    if args.matte:
        render_matte()
    cfg = SimConfig.from_preset("demo", **({"damage": ()} if args.undamaged else {}))
    scene, reference, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(reference, damages)
    span = cfg.aircraft.span_m
    rng = np.random.default_rng(0)
    views = []
    for f, cam, r in render_flight(dataclasses.replace(cfg, seed=args.flight_seed), scene):
        T = f.cam_from_world.copy()
        if args.pose_noise:
            c = -T[:3, :3].T @ T[:3, 3] + rng.normal(0, args.pose_noise * span, 3)
            T[:3, 3] = -T[:3, :3] @ c
        views.append(prepare_view(f.image_id, r.rgb, cam, T, r.part))
    sparse, _ = sample_surface(truth, 3000, np.random.default_rng(0))
    dc = _config_with(args.set)
    t0 = time.perf_counter()
    dense = dense_reconstruct(views, sparse, dc) if not args.oracle else _oracle_dense(views, sparse, dc, truth,
                                                                                        args.oracle)
    d = distance_to_mesh(dense.cloud.points, truth)
    print(f"dense ({len(views)} views, truth poses{' + noise' if args.pose_noise else ''}): "
          f"{time.perf_counter() - t0:.0f} s, {len(dense.cloud)} points, median {100 * np.median(d) / span:.3f} % "
          f"p90 {100 * np.percentile(d, 90) / span:.3f} % of span")
    error_breakdown(dense, views, truth)
    mesh, _ = poisson_mesh(dense.cloud, MeshConfig())
    dev = compare_to_reference(mesh, reference, _config_with(args.dev, DeviationConfig()), dense.cloud)
    st = dev.stats
    print(f"deviation: median {st['median_abs_mm']:.2f} p90 {st['p90_abs_mm']:.2f} p99 {st['p99_abs_mm']:.2f} mm, "
          f"noise sigma {st['noise_sigma_mm']:.2f} mm, effective tolerance {st['effective_tolerance_mm']:.2f} mm")
    fm = evaluate_findings(dev.findings, [dmg.to_json() for dmg in damages], 0.01)  # as in truth/damage.json
    print(f"findings {len(dev.findings)}: matched {fm.matched} missed {fm.missed} false {len(fm.false)}; "
          f"depth errors (mm) {[round(e, 2) for e in fm.depth_errors_mm]}; {len(dev.elongated)} elongated "
          f"deviations listed apart (compactness < {DeviationConfig().min_compactness:g})")
    for f, tag in [(f, "") for f in dev.findings] + [(f, " (elongated)") for f in dev.elongated]:
        print(f"  {f['kind']:5s} {f['part']:11s} {f['depth_mm']:+7.2f} mm {f['area_mm2']:7.0f} mm2 compactness "
              f"{f['compactness']:.2f} confidence {f['confidence']:.2f} measured {f['measured_share']:.2f}{tag} "
              f"at {f['center_m']}")
    if args.save:
        import pickle

        with open(args.save, "wb") as fh:
            pickle.dump({"cloud": dense.cloud, "mesh": mesh, "deviation": dev, "truth": truth, "reference": reference,
                         "damages": [dmg.to_json() for dmg in damages], "false": fm.false}, fh)
        print(f"saved {args.save}")


def _oracle_dense(views, sparse, dc: DenseConfig, truth, oracle: str):
    """:func:`dense_reconstruct` with the measured depths the truth condemns (``--oracle``) dropped before fusion."""
    kind, _, value = oracle.partition(":")
    if kind not in ("error", "incidence") or not value:
        raise SystemExit(f"--oracle {oracle!r}: give error:MM or incidence:DEG")
    limit = float(value)
    rec = DenseReconstructor(dc)
    for v in views:
        rec.add_view(v)
    rec.set_points(sparse)
    rec.compute_depths(list(range(len(views))))
    dropped = total = 0
    for i, dm in rec.depth_maps.items():
        ys, xs, d, inc = _measured_against_truth(views[i], dm, truth)
        bad = np.abs(d) > limit / 1000.0 if kind == "error" else inc > limit
        dm.depth[ys[bad], xs[bad]] = np.nan
        dm.measured[ys[bad], xs[bad]] = False
        dm.confidence[ys[bad], xs[bad]] = 0
        dropped, total = dropped + int(bad.sum()), total + len(bad)
    print(f"oracle {oracle}: dropped {dropped} of {total} measured depths ({100 * dropped / max(total, 1):.1f} %)")
    t0 = time.perf_counter()
    raw = rec.fuse(sorted(rec.depth_maps))
    voxel = dc.voxel_m or rec.auto_voxel()
    return DenseResult(rec.finish(raw, voxel), {views[i].name: dm for i, dm in sorted(rec.depth_maps.items())},
                       dict(rec.skipped), {}, time.perf_counter() - t0, voxel)


def _measured_against_truth(v, dm, truth):
    """View ``v``'s measured depths in ``dm``: their pixels ``ys, xs``, the signed distance (m) of their points to the
    truth surface and the incidence (deg) of the view's ray on the truth face nearest each."""
    from wing_inspection.core.geometry import signed_distance

    ys, xs = np.nonzero(np.isfinite(dm.depth) & (dm.measured if dm.measured is not None else True))
    rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T
    X = (rays * dm.depth[ys, xs, None] - v.t) @ v.R
    d, f = signed_distance(X, truth)
    r = X - v.center
    n = truth.face_normals()[f]
    inc = np.degrees(np.arccos(np.clip(-np.sum(r * n, 1) / np.linalg.norm(r, axis=1), -1, 1)))
    return ys, xs, d, inc


def error_breakdown(dense, views, truth) -> None:
    """Signed distance (mm, negative: into the skin) of the fused points, measured against filled, per part; and of
    every third view's measured depths by the incidence of the view's ray on the truth surface."""
    from wing_inspection.core.geometry import signed_distance
    from wing_inspection.core.parts import Part

    c = dense.cloud
    sd, face = signed_distance(c.points, truth)
    sd *= 1000
    measured = c.confidence >= DeviationConfig().measured_confidence
    part = truth.face_part[face]
    print("fused points, signed distance to the truth (mm): share, median, p10, p90")
    for p in (Part.FUSELAGE, Part.LEFT_WING, Part.RIGHT_WING, Part.TAIL):
        for name, m in (("measured", measured), ("filled", ~measured)):
            x = sd[(part == int(p)) & m]
            if len(x):
                print(f"  {p.label:10s} {name:8s} {100 * len(x) / len(sd):5.1f} %  {np.median(x):+6.2f} "
                      f"{np.percentile(x, 10):+6.2f} {np.percentile(x, 90):+6.2f}")
    bins = (0, 50, 60, 65, 70, 75, 80, 90)
    acc = [[] for _ in bins[:-1]]
    for v in views[::3]:
        dm = dense.depth_maps.get(v.name)
        if dm is None:
            continue
        _, _, d, inc = _measured_against_truth(v, dm, truth)
        near = np.abs(d) < 0.02   # wrong matches aside
        for k, (lo, hi) in enumerate(zip(bins[:-1], bins[1:])):
            acc[k].append(1000 * d[near & (inc >= lo) & (inc < hi)])
    tot = sum(len(np.concatenate(a)) for a in acc)
    print("views' measured depths by incidence: share, signed distance median, |distance| median and p90 (mm)")
    for k, (lo, hi) in enumerate(zip(bins[:-1], bins[1:])):
        x = np.concatenate(acc[k])
        if len(x):
            print(f"  {lo:2d}-{hi:2d} deg {100 * len(x) / tot:5.1f} %  {np.median(x):+6.2f}  {np.median(np.abs(x)):5.2f} "
                  f"{np.percentile(np.abs(x), 90):5.2f}")


if __name__ == "__main__":
    main()
