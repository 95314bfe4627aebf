"""Diagnosis: modules 5-6 on the demo flight with truth poses and truth masks, so only dense and deviation errors
remain. Prints the dense accuracy, the deviation statistics and the findings graded against the damage list.

Usage: .venv/bin/python bench/diag_truth_pose_findings.py [--set dense_field=value ...] [--matte] [--pose-noise F]
  --set        a DenseConfig field, e.g. --set fill_radius_px=0 --set min_detail_snr=0
  --matte      render the skin without its specular term (is a finding a highlight's virtual image?)
  --pose-noise camera-centre noise as a share of the span (what pose error alone does to the findings)
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from wing_inspection.core.deviation import DeviationConfig, compare_to_reference
from wing_inspection.core.dense import DenseConfig, dense_reconstruct, prepare_view
from wing_inspection.core.evaluation import distance_to_mesh, evaluate_findings, sample_surface
from wing_inspection.core.surface import MeshConfig, poisson_mesh
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight


def _dense_config(items: list[str]) -> DenseConfig:
    base = DenseConfig()
    kw = {}
    for item in items:
        key, _, value = item.partition("=")
        kind = type(getattr(base, key))
        kw[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return dataclasses.replace(base, **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", action="append", default=[], help="DenseConfig field=value")
    ap.add_argument("--matte", action="store_true")
    ap.add_argument("--pose-noise", type=float, default=0.0)
    args = ap.parse_args()
    if args.matte:
        import wing_inspection.sim.render as render

        shiny = render.skin_albedo
        render.skin_albedo = lambda *a, **k: (shiny(*a, **k)[0], 0.0 * shiny(*a, **k)[1])
    cfg = SimConfig.from_preset("demo")
    scene, reference, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(reference, damages)
    span = cfg.aircraft.span_m
    rng = np.random.default_rng(0)
    views = []
    for f, cam, r in render_flight(cfg, scene):
        T = f.cam_from_world.copy()
        if args.pose_noise:
            c = -T[:3, :3].T @ T[:3, 3] + rng.normal(0, args.pose_noise * span, 3)
            T[:3, 3] = -T[:3, :3] @ c
        views.append(prepare_view(f.image_id, r.rgb, cam, T, r.part))
    sparse, _ = sample_surface(truth, 3000, np.random.default_rng(0))
    dc = _dense_config(args.set)
    t0 = time.perf_counter()
    dense = dense_reconstruct(views, sparse, dc)
    d = distance_to_mesh(dense.cloud.points, truth)
    print(f"dense ({len(views)} views, truth poses{' + noise' if args.pose_noise else ''}): "
          f"{time.perf_counter() - t0:.0f} s, {len(dense.cloud)} points, median {100 * np.median(d) / span:.3f} % "
          f"p90 {100 * np.percentile(d, 90) / span:.3f} % of span")
    mesh, _ = poisson_mesh(dense.cloud, MeshConfig())
    dev = compare_to_reference(mesh, reference, DeviationConfig(), dense.cloud)
    st = dev.stats
    print(f"deviation: median {st['median_abs_mm']:.2f} p90 {st['p90_abs_mm']:.2f} p99 {st['p99_abs_mm']:.2f} mm, "
          f"noise sigma {st['noise_sigma_mm']:.2f} mm, effective tolerance {st['effective_tolerance_mm']:.2f} mm")
    fm = evaluate_findings(dev.findings, [dmg.to_json() for dmg in damages], 0.01)  # as in truth/damage.json
    print(f"findings {len(dev.findings)}: matched {fm.matched} missed {fm.missed} false {len(fm.false)}; "
          f"depth errors (mm) {[round(e, 2) for e in fm.depth_errors_mm]}; {len(dev.elongated)} elongated "
          f"deviations listed apart (compactness < {DeviationConfig().min_compactness:g})")
    for f, tag in [(f, "") for f in dev.findings] + [(f, " (elongated)") for f in dev.elongated]:
        print(f"  {f['kind']:5s} {f['part']:11s} {f['depth_mm']:+7.2f} mm {f['area_mm2']:7.0f} mm2 compactness "
              f"{f['compactness']:.2f}{tag} at {f['center_m']}")


if __name__ == "__main__":
    main()
