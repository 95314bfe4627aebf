"""Growth with the flight's size: simulated flights of about 100, 300 and 1,000 images, end to end through inspect.

Each flight is the demo's aircraft and configuration (two drones with their lamps, three orbits, board
calibration, estimated poses, the shipped segmenter, the photometric step) with more images per orbit, rendered
at --width x --height and cached under OUT/flights/<n>. Each size runs in its own process (its peak RSS is its
own) and is graded against the simulator's truth as the demo grades itself. Per size and stage: wall seconds and
peak RSS (features, matching, refinement and mapping apart), pairs matched, registered images, views used by
dense, points, mesh vertices, findings; then each stage's growth exponent a (time ~ n^a, least squares over the
sizes in log-log) and OUT/scale.png.

    python bench/bench_scale.py --out /tmp/scale --sizes 100,300,1000
    python bench/bench_scale.py --out /tmp/scale --sizes 100,300 --width 480 --height 360 --dense-views 36

Runs are cached under OUT/runs/<n>/result.json (delete one to run it again).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

STAGES = ("read", "calibration", "features", "matching", "refinement", "mapping", "poses", "segmentation", "dense",
          "inspection", "total")


def sim_config(n: int, args):
    from wing_inspection.sim.flight import SimConfig

    return SimConfig.from_preset("demo", images_per_drone=max(3, n // 2), width=args.width, height=args.height,
                                 seed=args.seed, seg_images=0, drone_light=True)


def run_one(n: int, args) -> dict:
    """Simulate (cached) and run the flight of ``n`` images in this process; the figures and the grading."""
    from wing_inspection.demo import grade, lamp_overrides
    from wing_inspection.pipeline import PipelineConfig, run_pipeline
    from wing_inspection.sim.flight import bag_path_for, load_truth, simulate_to_folder

    out = Path(args.out)
    cfg = sim_config(n, args)
    sim_dir = out / "flights" / str(n)
    bag = bag_path_for(sim_dir, cfg.bag_format)
    t0 = time.perf_counter()
    if not (sim_dir / "complete").exists():   # a flight cut short is simulated again
        shutil.rmtree(sim_dir, ignore_errors=True)
        simulate_to_folder(cfg, sim_dir, progress=False)
        (sim_dir / "complete").write_text("")
    sim_s = time.perf_counter() - t0
    board = load_truth(sim_dir)["calibration"]["board"]
    pcfg = PipelineConfig(reference_path=str(sim_dir / "truth" / "aircraft_reference.ply"), aircraft_id=f"scale{n}",
                          dense_views=args.dense_views, fig17_views=0, feature_study_images=0,
                          max_images=n, overrides=lamp_overrides(cfg) + tuple(args.set))
    result = run_pipeline(bag, out / "runs" / str(n), pcfg, board=(board["cols"], board["rows"], board["square_m"]))
    sections = result["report"].sections
    poses = sections.get("poses", {})
    timings = dict(result["timings"])
    for k in ("features", "matching", "refinement", "mapping"):
        timings[k] = poses.get(f"seconds_{k}")
    mesh = result["inspection"].get("mesh")
    row = {"images": n, "rendered": f"{cfg.width}x{cfg.height}", "sim_s": round(sim_s, 1),
           "seconds": {k: None if v is None else round(float(v), 1) for k, v in timings.items()},
           "peak_rss_mib": dict(result["memory"]), "pairs": poses.get("pairs"), "registered": poses.get("registered"),
           "sparse_points": poses.get("points"), "dense_views": sections.get("dense", {}).get("views"),
           "dense_points": sections.get("dense", {}).get("points"),
           "mesh_vertices": None if mesh is None else int(len(mesh.vertices)),
           "findings": len(result["inspection"]["findings"]),
           "grade": grade(result, sim_dir, cfg)}
    return row


def exponents(rows: list[dict]) -> dict[str, float | None]:
    """Per stage, a in time ~ n^a (least squares in log-log over the sizes with a time above 0.5 s)."""
    out = {}
    for st in STAGES:
        pts = [(r["images"], r["seconds"].get(st)) for r in rows]
        pts = [(n, t) for n, t in pts if t is not None and t > 0.5]
        out[st] = None if len(pts) < 2 else round(float(np.polyfit(np.log([n for n, _ in pts]),
                                                                   np.log([t for _, t in pts]), 1)[0]), 2)
    return out


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["images"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for st in STAGES:
        ts = [r["seconds"].get(st) for r in rows]
        if all(t is not None and t > 0 for t in ts):
            a.loglog(ns, ts, "o-", label=st)
    a.loglog(ns, [ns[0] and rows[0]["seconds"]["total"] * n / ns[0] for n in ns], "k:", label="linear")
    a.set_xlabel("images")
    a.set_ylabel("wall s")
    a.legend(fontsize=7)
    a.set_title("time per stage")
    for st in ("poses", "segmentation", "dense", "inspection", "total"):
        ms = [r["peak_rss_mib"].get(st) for r in rows]
        if all(m is not None for m in ms):
            b.plot(ns, [m / 1024 for m in ms], "o-", label=st)
    b.axhline(8, color="r", ls="--", label="8 GiB goal")
    b.set_xlabel("images")
    b.set_ylabel("peak RSS (GiB)")
    b.legend(fontsize=7)
    b.set_title("peak memory per stage")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--sizes", default="100,300,1000", help="flight sizes in images (two drones share them)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dense-views", type=int, default=0, help="views the dense stage uses (0: every registered one)")
    ap.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                    help="parameter overrides for every run (as inspect --set)")
    ap.add_argument("--one", type=int, default=0, help=argparse.SUPPRESS)   # a child: run this size, print JSON
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.one:
        row = run_one(args.one, args)
        (out / "runs" / str(args.one)).mkdir(parents=True, exist_ok=True)
        (out / "runs" / str(args.one) / "result.json").write_text(json.dumps(row, indent=1, default=float))
        return 0
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in [int(s) for s in args.sizes.split(",") if s.strip()]:
        cache = out / "runs" / str(n) / "result.json"
        if not cache.exists():
            print(f"[scale] {n} images ...", flush=True)
            t0 = time.perf_counter()
            cmd = [sys.executable, __file__, "--one", str(n), "--out", str(out), "--width", str(args.width),
                   "--height", str(args.height), "--seed", str(args.seed), "--dense-views", str(args.dense_views)]
            for s in args.set:
                cmd += ["--set", s]
            code = subprocess.call(cmd)
            if code != 0 or not cache.exists():
                print(f"[scale] {n} images: the run failed (exit {code}); see above", flush=True)
                continue
            print(f"[scale] {n} images: {time.perf_counter() - t0:.0f} s", flush=True)
        rows.append(json.loads(cache.read_text()))
    if not rows:
        return 1
    print(f"\n{'stage':<13}" + "".join(f"{r['images']:>10} img" for r in rows) + "   exponent   peak RSS MiB")
    ex = exponents(rows)
    for st in STAGES:
        secs = "".join(f"{(r['seconds'].get(st) or 0):>12.1f}s" for r in rows)
        rss = " / ".join(f"{r['peak_rss_mib'].get(st, 0):.0f}" for r in rows) if st in rows[0]["peak_rss_mib"] else ""
        print(f"{st:<13}{secs}   {'' if ex[st] is None else ex[st]:>8}   {rss}")
    for key in ("pairs", "registered", "sparse_points", "dense_views", "dense_points", "mesh_vertices", "findings"):
        print(f"{key:<13}" + "".join(f"{str(r.get(key)):>14}" for r in rows))
    for r in rows:
        g = r["grade"]
        p, d, f = g.get("poses", {}), g.get("dense", {}), g.get("findings", {})
        print(f"grade {r['images']}: poses {p.get('registered')}/{p.get('total')}, "
              f"{p.get('center_error_median_pct_span', float('nan')):.3f} % span / "
              f"{p.get('rotation_error_median_deg', float('nan')):.3f} deg; dense median "
              f"{d.get('median_pct_span', float('nan')):.3f} % span; findings {f.get('found')} "
              f"({f.get('matched')} of the damages, {f.get('false')} false)")
    _plot(rows, out / "scale.png")
    (out / "scale.json").write_text(json.dumps({"rows": rows, "exponents": ex}, indent=1, default=float))
    print(f"\nwrote {out / 'scale.json'} and {out / 'scale.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
