"""End to end: the demo, the node graph's throughput, and a real photo set against the COLMAP CLI.

1. ``wing-inspect demo`` exactly as the README runs it (fresh folder): wall time (target <= 15 min on 2 cores)
   and, from its report, wall time and peak resident memory per stage.
2. The demo's flight bag through ``wing-inspect graph`` (a process per node) played as fast as DDS takes it
   (rate 0; the nodes' queues hold the whole bag): images per second through features, masks and poses, messages
   lost (target 0), each node's peak memory.
3. ``../shared/data/sceaux_castle`` (11 x 2832x2128, shrunk to 1600 px for both pipelines) packed into a bag
   (``wing-inspect pack``), then
   ``wing-inspect inspect --no-masks`` (a castle has no aircraft parts): wall time and peak memory per stage;
   the same images through the COLMAP command-line pipeline (Debian ``colmap``, CPU: feature_extractor,
   exhaustive_matcher, mapper; its dense PatchMatch needs CUDA) in the same run, ratio printed.
Usage: .venv/bin/python bench/bench_graph.py [--skip-demo] [--skip-graph] [--skip-sceaux] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from colmap_cli import colmap_sparse

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "sceaux_castle"
CLI = [sys.executable, "-m", "wing_inspection.cli"]


def _run(cmd: list[str], log: Path) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT)
    if proc.returncode not in (0, 4):
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return time.perf_counter() - t0


def _stages(report_json: Path) -> None:
    sections = json.loads(report_json.read_text()).get("sections", {})
    times, mem = sections.get("timings_s", {}), sections.get("peak_rss_mib", {})
    for k in times:
        print(f"    {k:13s} {times[k]:7.1f} s   peak {mem.get(k, float('nan')):7.0f} MiB")


def demo(tmp: Path) -> Path:
    out = tmp / "demo_run"
    t = _run(CLI + ["demo", "--out", str(out)], tmp / "demo.log")
    print(f"demo: {t / 60:.1f} min wall (target <= 15 min on 2 cores); stages:")
    _stages(out / "report" / "report.json")
    grading = out / "report" / "grading.json"
    if grading.exists():
        g = json.loads(grading.read_text())
        print(f"  grading: {json.dumps(g)[:600]}")
    return out


def graph(tmp: Path, bag: Path, reference: Path | None, name: str, *extra: str) -> None:
    out = tmp / f"graph_{name}"
    cmd = CLI + ["graph", "--bag", str(bag), "--out", str(out), "--rate", "0", "--settle", "10", *extra]
    if reference is not None:
        cmd += ["--reference", str(reference)]
    t = _run(cmd, tmp / f"graph_{name}.log")
    r = json.loads((out / "graph_result.json").read_text())
    n = r["images"]
    counts = r.get("counts", {})
    feats = sum(v for k, v in counts.items() if k.endswith("camera/features"))
    masks = sum(v for k, v in counts.items() if k.endswith("camera/parts/mask"))
    print(f"graph on {name}: {t:.0f} s wall ({r['startup_s']:.0f} s start-up); {n} images played in "
          f"{r['play_s']:.0f} s; features for {feats}/{n}, masks for {masks}/{n} (lost: {n - min(feats, masks)}, "
          f"target 0); {r['registered']}/{n} posed")
    print(f"  throughput: {n / max(r['poses_done_s'], 1e-9):.2f} images/s to the last pose, "
          f"{n / max(r['dense_done_s'], 1e-9):.2f} images/s to the fused cloud; {r['findings']} findings")
    print("  peak memory per node (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["peak_rss_mib"].items())))


def sceaux(tmp: Path, with_graph: bool) -> None:
    if not DATA.exists():
        print(f"sceaux: {DATA} missing; skipped")
        return
    import cv2

    # ALIKED on a 6 MP frame needs gigabytes of feature maps on CPU: both pipelines get the same 1600 px copies
    photos = tmp / "sceaux_1600"
    photos.mkdir(exist_ok=True)
    for f in sorted(DATA.glob("*.JPG")):
        img = cv2.imread(str(f))
        s = 1600 / max(img.shape[:2])
        cv2.imwrite(str(photos / f.name), cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    bag = tmp / "sceaux.mcap"
    # K.txt is for 2832x2128: pack scales it to the 1600x1202 copies (same lens, same aspect)
    _run(CLI + ["pack", str(photos), "--camera", str(DATA / "K.txt"), "--camera-size", "2832x2128", "--out", str(bag)],
         tmp / "pack.log")
    out = tmp / "sceaux_inspect"
    t_ours = _run(CLI + ["inspect", str(bag), "--out", str(out), "--no-masks", "--aircraft-id", "sceaux_castle"],
                  tmp / "sceaux_inspect.log")
    rep = json.loads((out / "report.json").read_text())
    print(f"sceaux (11 photos at 1600x1202): wing-inspect inspect --no-masks {t_ours:.0f} s end to end; stages:")
    _stages(out / "report.json")
    sparse = json.loads((out / "sparse" / "sparse_stats.json").read_text())
    print(f"  registered {sparse['registered']}/{sparse['images']}, {sparse['points']} points, "
          f"{sparse['mean_reproj_error_px']:.3f} px; errors in report: {rep.get('errors', [])}")
    peer = colmap_sparse(photos, tmp / "colmap")
    if peer is not None:
        t_colmap, rec = peer
        times = rep["sections"]["timings_s"]
        print(f"  COLMAP CLI sparse (CPU) {t_colmap:.0f} s: {rec.num_reg_images()}/11 registered, "
              f"{rec.num_points3D()} points, {rec.compute_mean_reprojection_error():.3f} px")
        print(f"  ratio ours/COLMAP: poses stage {times['poses'] / t_colmap:.2f}; whole pipeline (calibration to "
              f"report, incl. dense + mesh that COLMAP's CPU build cannot do) {t_ours / t_colmap:.2f}")
    else:
        print("  COLMAP CLI missing (apt install colmap): no ratio")
    if with_graph:
        # features at the default 1024 px long edge, as the offline inspect above
        graph(tmp, bag, None, "sceaux", "--no-calibrate", "--set", "dense_node.use_masks=false")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--skip-graph", action="store_true")
    ap.add_argument("--skip-sceaux", action="store_true")
    ap.add_argument("--keep", help="work in this folder (kept) instead of a temporary one")
    args = ap.parse_args()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_graph_"))
    tmp.mkdir(parents=True, exist_ok=True)
    demo_out = None
    if not args.skip_demo:
        demo_out = demo(tmp)
    if not args.skip_graph:
        if demo_out is None:
            demo_out = tmp / "sim_only"
            if not (demo_out / "sim" / "truth").exists():  # a --keep folder reuses its flight
                _run(CLI + ["simulate", "--preset", "demo", str(demo_out / "sim")], tmp / "sim.log")
        from wing_inspection.sim.flight import bag_path_for

        bag = bag_path_for(demo_out / "sim", "mcap")
        graph(tmp, bag, demo_out / "sim" / "truth" / "aircraft_reference.ply", "demo")
    if not args.skip_sceaux:
        sceaux(tmp, with_graph=not args.skip_graph)
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
