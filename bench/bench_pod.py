"""Probability of detection: simulated flights with dents and bumps at random places, end to end.

Each flight is the demo's (2 drones x 36 images, board calibration, estimated poses, the shipped segmenter)
with damage drawn at random over every part's skin that the drones see (depth and radius uniform in --depth-mm
and --radius-mm, on plain panels and across panel lines alike; not on skin facing the floor), flown with the
drones' lamp (the dense stage's photometric step on) or without it; undamaged flights of other seeds count the
false findings. Per damage: its depth, radius, whether a panel line crosses it, the report's detectability map
at its place and whether a finding matched it. Prints the table, the POD curve against depth and against
depth / map value, the map's median on plain panels, and writes OUT/pod.json and OUT/pod.png.

    python bench/bench_pod.py --out /tmp/pod --lit 301,302,303 --unlit 301 --undamaged 401,402,403,404,405
    (add e.g. --set inspection_node.local_noise_radius_mm=0 to measure an option)

Flights and runs are cached under OUT (delete a folder to run it again); ``--reinspect`` runs module 6 again on the
cached runs' dense clouds, with the code and ``--set`` of now; runs made with ``--keep-shading-inputs`` keep what
the photometric step was given, and ``--reshade`` runs that step and module 6 again on it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from wing_inspection.core.evaluation import evaluate_findings, grade_against_map
from wing_inspection.core.mesh import read_ply
from wing_inspection.demo import lamp_overrides
from wing_inspection.pipeline import PipelineConfig, run_pipeline
from wing_inspection.sim.aircraft import AircraftParams, build_aircraft, place_damage, random_damage
from wing_inspection.sim.flight import SimConfig, bag_path_for, load_truth, simulate_to_folder

PANEL_A, PANEL_B = 0.085, 0.055   # the simulator's panel pitch along and across (x span)
LINE_CLEAR_M = 0.004               # a vertex this far from every panel line lies on a plain panel


def draw_damage(seed: int, n: int, depth_mm: tuple[float, float], radius_mm: tuple[float, float]):
    """``n`` non-overlapping damages at random places of the skin the flight sees (at least 20 mm between their
    rims; none on skin facing the floor, which drones flying above never image)."""
    params = AircraftParams()
    reference = build_aircraft(params)
    rng = np.random.default_rng([seed, 77])
    specs, placed = [], []
    for _ in range(200):
        if len(specs) == n:
            break
        depth, radius = (depth_mm[0] / 1000, depth_mm[1] / 1000), (radius_mm[0] / 1000, radius_mm[1] / 1000)
        spec = random_damage(rng, params, 1, depth, radius)[0]
        d = place_damage(reference, [spec])[0]
        if d.normal[2] < -0.2:   # skin facing the floor: the drones fly above it and never see it
            continue
        if all(np.linalg.norm(d.center_m - o.center_m) > d.radius_m + o.radius_m + 0.02 for o in placed):
            specs.append(spec)
            placed.append(d)
    return tuple(specs)


def _periodic(x: np.ndarray, period: float) -> np.ndarray:
    m = np.mod(x, period)
    return np.minimum(m, period - m)


def plain_panel(reference) -> np.ndarray:
    """Reference vertices on plain panels: away from every panel line of the livery (surface coordinates)."""
    uv = reference.surface_uv
    return (_periodic(uv[:, 0], PANEL_A) > LINE_CLEAR_M) & (_periodic(uv[:, 1], PANEL_B) > LINE_CLEAR_M)


def crosses_line(reference, damage: dict) -> bool:
    """Whether a panel line runs through the damage (within its half radius)."""
    c = np.asarray(damage["center_m"])
    near = np.linalg.norm(reference.vertices - c, axis=1) < 0.5 * damage["radius_m"]
    return bool(near.any() and not plain_panel(reference)[near].all())


SHADING_INPUT = "shading_input.pkl"   # per run, with --keep-shading-inputs: what the photometric step was given


@contextlib.contextmanager
def _keeping_shading_input(run_dir: Path):
    """While open, the dense stage's photometric step also pickles its inputs (fused cloud, views, depth maps,
    config) to ``run_dir / SHADING_INPUT`` (~0.6 GB for a demo flight), for ``--reshade``."""
    from wing_inspection.core.dense import photometric

    original = photometric.refine_with_lamp

    def keep(cloud, views, depth_maps, cfg, voxel, min_ncc=0.5, log=print):
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / SHADING_INPUT, "wb") as fh:
            pickle.dump({"cloud": cloud, "views": views, "maps": depth_maps, "cfg": cfg, "voxel": voxel,
                         "min_ncc": min_ncc}, fh, protocol=5)
        return original(cloud, views, depth_maps, cfg, voxel, min_ncc, log)

    photometric.refine_with_lamp = keep
    try:
        yield
    finally:
        photometric.refine_with_lamp = original


def reshade_flight(out: Path, name: str, overrides: tuple[str, ...]) -> Path:
    """The photometric step again on a run's kept inputs, with the code and ``overrides`` of now (dense_node's
    photometric parameters); writes the refined cloud to ``out / "reshade" / name`` and returns its path."""
    from wing_inspection.config import StageParams
    from wing_inspection.core.cloud import write_cloud_ply
    from wing_inspection.core.dense import PhotometricConfig
    from wing_inspection.core.dense.photometric import refine_with_lamp

    with open(out / "runs" / name / SHADING_INPUT, "rb") as fh:
        kept = pickle.load(fh)
    p = StageParams(None, overrides)
    p.check()
    cfg = p.config(PhotometricConfig, "dense_node")
    cfg = dataclasses.replace(cfg, photometric=True, lamp_offset=tuple(kept["cfg"].lamp_offset))
    cloud, _ = refine_with_lamp(kept["cloud"], kept["views"], kept["maps"], cfg, kept["voxel"], kept["min_ncc"])
    path = out / "reshade" / name / "dense_points.ply"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_cloud_ply(path, cloud)
    return path


def run_flight(out: Path, name: str, seed: int, light: bool, damage: tuple, overrides: tuple[str, ...] = (),
               keep_shading: bool = False) -> dict:
    sim_dir = out / "flights" / name
    cfg = SimConfig.from_preset("demo", seed=seed, damage=damage, drone_light=light, seg_images=0)
    bag = bag_path_for(sim_dir, cfg.bag_format)
    t0 = time.perf_counter()
    if not bag.exists():
        simulate_to_folder(cfg, sim_dir, progress=False)
    t_sim = time.perf_counter() - t0
    run_dir = out / "runs" / name
    board = load_truth(sim_dir)["calibration"]["board"]
    pcfg = PipelineConfig(reference_path=str(sim_dir / "truth" / "aircraft_reference.ply"), aircraft_id=name,
                          dense_views=36, fig17_views=0, feature_study_images=0, overrides=lamp_overrides(cfg) + overrides)
    t0 = time.perf_counter()
    with _keeping_shading_input(run_dir) if keep_shading and light else contextlib.nullcontext():
        result = run_pipeline(bag, run_dir, pcfg, board=(board["cols"], board["rows"], board["square_m"]))
    t_run = time.perf_counter() - t0
    return grade_flight(sim_dir, cfg, result["inspection"], name, light) | {"sim_s": round(t_sim, 1),
                                                                           "run_s": round(t_run, 1)}


def reinspect_flight(out: Path, name: str, seed: int, light: bool, overrides: tuple[str, ...],
                     cloud_path: Path | None = None) -> dict:
    """Module 6 again (mesh, deviation, findings, map) on a cached run's dense cloud (or ``cloud_path``) with the
    code and ``overrides`` of now: a finder option measured without running modules 1-5 again."""
    from wing_inspection.config import StageParams
    from wing_inspection.core.cloud import read_cloud_ply
    from wing_inspection.core.detectability import DetectabilityConfig
    from wing_inspection.core.deviation import DeviationConfig
    from wing_inspection.core.inspection import InspectionConfig, inspect_cloud, load_reference
    from wing_inspection.core.report import Report
    from wing_inspection.core.surface import MeshConfig

    sim_dir, run_dir = out / "flights" / name, out / "runs" / name
    p = StageParams(None, overrides)
    p.check()
    cloud = read_cloud_ply(cloud_path or run_dir / "dense" / "dense_points.ply")
    reference = load_reference(sim_dir / "truth" / "aircraft_reference.ply")
    res = inspect_cloud(cloud, out / "reinspect" / name, Report(name), reference,
                        p.config(InspectionConfig, "inspection_node"), p.config(MeshConfig, "inspection_node"),
                        p.config(DeviationConfig, "inspection_node"), p.config(DetectabilityConfig, "inspection_node"))
    cfg = SimConfig.from_preset("demo", seed=seed, drone_light=light)
    return grade_flight(sim_dir, cfg, res, name, light) | {"sim_s": 0.0, "run_s": 0.0}


def grade_flight(sim_dir: Path, cfg: SimConfig, inspection: dict, name: str, light: bool) -> dict:
    """One flight's damages against its report's findings and detectability map."""
    truth = load_truth(sim_dir)
    reference = read_ply(sim_dir / "truth" / "aircraft_reference.ply")
    built = build_aircraft(cfg.aircraft)   # the same mesh with its surface coordinates (the panel layout)
    if len(built.vertices) != len(reference.vertices):
        raise RuntimeError("the reference PLY does not match the simulator's aircraft")
    reference.surface_uv = built.surface_uv
    findings = inspection["findings"]
    dmap = inspection.get("detectability")
    damages = truth["damage"]["damages"]
    rows = grade_against_map(findings, damages, dmap, reference, 0.01) if dmap is not None else []
    for row, d in zip(rows, [d for d in damages if d["kind"] in ("dent", "bump")], strict=True):
        row.update(flight=name, light=light, panel_line=crosses_line(reference, d))
    fm = evaluate_findings(findings, damages, 0.01)
    plain = plain_panel(reference)
    mdd = dmap.mdd_mm[min(dmap.mdd_mm)] if dmap is not None else np.full(len(reference.vertices), np.nan)
    skin_plain = plain & np.isfinite(mdd)
    return {"name": name, "seed": cfg.seed, "light": light, "damages": len(rows), "rows": rows,
            "false": [findings[i] for i in fm.false],
            "plain_median_mm": float(np.median(mdd[skin_plain])) if skin_plain.any() else None,
            "plain_assessed_share": float(skin_plain.sum() / max(plain.sum(), 1)),
            "summary": dmap.summary if dmap is not None else None}


def _curve(rows: list[dict], key, edges) -> list[tuple[str, int, int]]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = [r for r in rows if key(r) is not None and lo <= key(r) < hi]
        out.append((f"{lo:g}-{hi:g}", sum(r["found"] for r in sel), len(sel)))
    return out


def summarise(flights: list[dict], out: Path) -> dict:
    summary = {}
    for light in (True, False):
        fl = [f for f in flights if f["light"] == light]
        if not fl:
            continue
        rows = [r for f in fl for r in f["rows"]]
        tag = "with the lamp" if light else "without the lamp"
        deep = [r for r in rows if r["depth_mm"] >= 3]
        two = [r for r in rows if 2 <= r["depth_mm"] < 3]
        exp = [r for r in rows if r["expected"]]
        undamaged = [f for f in fl if f["damages"] == 0]
        plain = [f["plain_median_mm"] for f in fl if f["plain_median_mm"] is not None]
        s = {"damages": len(rows), "found_ge3mm": [sum(r["found"] for r in deep), len(deep)],
             "found_2_3mm": [sum(r["found"] for r in two), len(two)],
             "found_of_expected": [sum(r["found"] for r in exp), len(exp)],
             "false_findings_damaged": sum(len(f["false"]) for f in fl if f["damages"]),
             "false_findings_undamaged": [sum(len(f["false"]) for f in undamaged), len(undamaged)],
             "plain_panel_map_median_mm": float(np.median(plain)) if plain else None,
             "plain_panel_assessed_share": float(np.mean([f["plain_assessed_share"] for f in fl])),
             "pod_by_depth": _curve(rows, lambda r: r["depth_mm"], [1, 2, 3, 4, 6, 8.01]),
             "pod_by_depth_over_map": _curve(rows, lambda r: None if r["map_mm"] is None else r["depth_mm"] / r["map_mm"],
                                             [0, 0.5, 1, 1.5, 2, 4, 100])}
        summary[tag] = s
        print(f"\n== {tag}: {len(fl)} flights, {len(rows)} damages")
        print(f"{'flight':>10} {'kind':>5} {'part':>10} {'depth':>6} {'radius':>6} {'line':>5} {'map':>6} {'found':>6}")
        for r in rows:
            m = "  n/a" if r["map_mm"] is None else f"{r['map_mm']:6.2f}"
            print(f"{r['flight']:>10} {r['kind']:>5} {r['part']:>10} {r['depth_mm']:6.2f} {r['radius_mm']:6.1f} "
                  f"{'yes' if r['panel_line'] else 'no':>5} {m} {'yes' if r['found'] else 'NO':>6}")
        print(f"found >= 3 mm: {s['found_ge3mm'][0]}/{s['found_ge3mm'][1]}; 2-3 mm: {s['found_2_3mm'][0]}/{s['found_2_3mm'][1]}; "
              f"deeper than the map's value: {s['found_of_expected'][0]}/{s['found_of_expected'][1]}")
        print(f"false findings: {s['false_findings_damaged']} on damaged flights, {s['false_findings_undamaged'][0]} on "
              f"{s['false_findings_undamaged'][1]} undamaged flights")
        print(f"map on plain panels (r {20} mm): median {s['plain_panel_map_median_mm']} mm, assessed share "
              f"{s['plain_panel_assessed_share']:.2f}")
        print("POD by depth (mm):        " + "  ".join(f"{b}: {k}/{n}" for b, k, n in s["pod_by_depth"]))
        print("POD by depth / map value: " + "  ".join(f"{b}: {k}/{n}" for b, k, n in s["pod_by_depth_over_map"]))
    _plot(summary, out / "pod.png")
    return summary


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for tag, s in summary.items():
        for ax, key, label in ((axes[0], "pod_by_depth", "depth (mm)"), (axes[1], "pod_by_depth_over_map", "depth / map value")):
            xs = [b for b, _, n in s[key] if n]
            ys = [k / n for _, k, n in s[key] if n]
            ax.plot(range(len(xs)), ys, "o-", label=tag)
            ax.set_xticks(range(len(xs)), xs)
            ax.set_xlabel(label)
            ax.set_ylabel("share found")
            ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("probability of detection")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--lit", default="301,302,303", help="seeds of damaged flights with the drones' lamp")
    ap.add_argument("--unlit", default="301", help="seeds of damaged flights without it")
    ap.add_argument("--undamaged", default="401,402,403,404,405", help="seeds of undamaged flights with the lamp")
    ap.add_argument("--undamaged-unlit", default="", help="seeds of undamaged flights without it")
    ap.add_argument("--damages", type=int, default=8, help="damages per damaged flight")
    ap.add_argument("--depth-mm", type=float, nargs=2, default=(1.0, 8.0))
    ap.add_argument("--radius-mm", type=float, nargs=2, default=(15.0, 50.0))
    ap.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                    help="parameter overrides for every run (as inspect --set), e.g. feature_node.max_keypoints=1024")
    ap.add_argument("--reinspect", action="store_true",
                    help="module 6 only, again, on the cached runs' dense clouds (with --set): measures a finder option")
    ap.add_argument("--keep-shading-inputs", action="store_true",
                    help=f"lamp flights keep what the photometric step was given (runs/NAME/{SHADING_INPUT}, ~0.6 GB)")
    ap.add_argument("--reshade", action="store_true",
                    help="the photometric step (where its inputs were kept) and module 6 again, with --set: measures "
                         "a photometric option")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = lambda s: [int(x) for x in s.split(",") if x.strip()]   # noqa: E731
    groups = [[(f"lit{s}", s, True, True) for s in seeds(args.lit)],
              [(f"clean{s}", s, True, False) for s in seeds(args.undamaged)],
              [(f"unlit{s}", s, False, True) for s in seeds(args.unlit)],
              [(f"cleanunlit{s}", s, False, False) for s in seeds(args.undamaged_unlit)]]
    # round robin over the kinds of flight, so that a run cut short still has some of each
    plan = [g[k] for k in range(max(map(len, groups))) for g in groups if k < len(g)]
    flights = []
    for name, seed, light, damaged in plan:
        cache = out / "results" / f"{name}.json"
        if args.reinspect or args.reshade:
            kept = out / "runs" / name / SHADING_INPUT
            if args.reshade and light and not kept.exists():
                print(f"[pod] {name}: no {kept} (run with --keep-shading-inputs first); skipped", flush=True)
                continue
            if (out / "runs" / name / "dense" / "dense_points.ply").exists():
                shaded = reshade_flight(out, name, tuple(args.set)) if args.reshade and light else None
                f = reinspect_flight(out, name, seed, light, tuple(args.set), shaded)
                flights.append(f)
                again = "photometric step and module 6" if shaded else "module 6"
                print(f"[pod] {name} ({again} again): {sum(r['found'] for r in f['rows'])}/{f['damages']} found, "
                      f"{len(f['false'])} false", flush=True)
            continue
        if cache.exists():
            flights.append(json.loads(cache.read_text()))
            continue
        damage = draw_damage(seed, args.damages, tuple(args.depth_mm), tuple(args.radius_mm)) if damaged else ()
        print(f"[pod] {name}: seed {seed}, lamp {'on' if light else 'off'}, {len(damage)} damages", flush=True)
        f = run_flight(out, name, seed, light, damage, tuple(args.set), args.keep_shading_inputs)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(f, default=float))
        flights.append(f)
        print(f"[pod] {name}: {sum(r['found'] for r in f['rows'])}/{f['damages']} found, {len(f['false'])} false, "
              f"{f['sim_s'] + f['run_s']:.0f} s", flush=True)
    summary = summarise(flights, out)
    stem = "pod_reshade" if args.reshade else "pod_reinspect" if args.reinspect else "pod"
    (out / f"{stem}.json").write_text(json.dumps({"flights": flights, "summary": summary}, indent=1, default=float))
    print(f"\nwrote {out / f'{stem}.json'} and {out / 'pod.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
