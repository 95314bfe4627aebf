"""Soak: the live graph on a looping flight for a long time; each node's resident memory over time.

A small simulated 2-drone flight (the graph test's: 2 x 16 images at 512x384) is republished by the simulated
drivers (``python -m wing_inspection.sim.driver --duration``) in a loop, drone1 as JPEG CompressedImage and
drone2 raw, one image every ``--period`` s, each loop's stamps past the last, so the graph sees a stream of new
images of the same aircraft. ``wing-inspect graph --live`` takes it with every node's bound in force
(``pose_node.max_images`` set to ``--max-images`` so the model fills early; the feature node's spool, the dense
node's image buffer and keyframe cap as shipped). Every ``--sample`` s the resident memory (RSS) of each node
process and of the launcher is read; at the end the bench prints

- RSS per node over time (a row a minute), and per node after the warm-up (``--warmup`` min): first and last
  value, the spread, and the slope of a least-squares line in MB per 10 min (goal: flat after warm-up);
- the image accounting: sent by the drivers, received / processed / dropped per node from the report's
  ``inputs`` section (each drop counted by the bound that made it), and the images nothing accounts for;
- ``soak_rss.csv`` and ``soak_rss.png`` (RSS against time per node) in the output folder.

Usage: .venv/bin/python bench/bench_soak.py [--minutes 30] [--period 1.0] [--sample 15] [--warmup 8]
                                            [--max-images 96] [--out DIR]
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from wing_inspection.sim.flight import SimConfig, bag_path_for, simulate_to_folder

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "wing_inspection.cli"]


def rss_mb(pid: int) -> float | None:
    """Resident memory of a live process (``/proc/PID/status`` VmRSS), None once it has exited."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    if "\nState:\tZ" in text:   # exited, not yet reaped
        return None
    line = next((ln for ln in text.splitlines() if ln.startswith("VmRSS:")), None)
    return int(line.split()[1]) / 1024 if line else None


def slope_per_10min(ts: list[float], ys: list[float]) -> float:
    if len(ts) < 3:
        return float("nan")
    return float(np.polyfit(np.asarray(ts) / 600.0, np.asarray(ys), 1)[0])


def summarize(samples: list[tuple[float, str, float]], warm_s: float, end_s: float) -> bool:
    """Per process, RSS from the warm-up to the end of the stream: at the warm-up, halfway, at the end, the
    least-squares slope, and the growth over the second half (a one-off step, e.g. a node's first report, is not
    growth); flat when every second-half growth is under 2 % of the process (or 20 MB). Returns flat."""
    mid_s = (warm_s + end_s) / 2
    print(f"\nRSS (MB) from the warm-up ({warm_s / 60:.0f} min) to the end of the stream ({end_s / 60:.0f} min):")
    print(f"{'process':32s} {'at warm-up':>10s} {'halfway':>8s} {'at end':>8s} {'max':>7s} {'slope/10min':>12s} "
          f"{'2nd-half growth':>16s}")
    flat = True
    for name in sorted({n for _, n, _ in samples}):
        pts = [(t, v) for t, n, v in samples if n == name and warm_s <= t <= end_s]
        if len(pts) < 3:
            continue
        ts, vs = [p[0] for p in pts], [p[1] for p in pts]
        half = [v for t, v in pts if t >= mid_s]
        at_mid = half[0] if half else vs[-1]
        growth = max(half or vs[-1:]) - at_mid
        flat &= growth < max(20.0, 0.02 * at_mid)
        print(f"{name:32s} {vs[0]:10.0f} {at_mid:8.0f} {vs[-1]:8.0f} {max(vs):7.0f} {slope_per_10min(ts, vs):12.1f} "
              f"{growth:16.1f}")
    print(f"flat after warm-up (second-half growth of every process < 2 % or 20 MB): {flat}")
    return flat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="how long the drivers loop the flight")
    ap.add_argument("--period", type=float, default=1.0, help="seconds between images (both drones together)")
    ap.add_argument("--sample", type=float, default=15.0, help="seconds between RSS samples")
    ap.add_argument("--warmup", type=float, default=8.0, help="minutes before RSS is expected to be flat")
    ap.add_argument("--max-images", type=int, default=96, help="pose_node.max_images for the run")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "soak", help="run folder (replaced)")
    args = ap.parse_args()

    sim = ROOT / "bench" / "out" / "soak_sim"
    cfg = SimConfig.from_preset("demo", seed=2, drones=2, images_per_drone=16, width=512, height=384,
                                calib_views=4, seg_images=0, depression_deg=(40.0, 22.0))
    if not bag_path_for(sim, cfg.bag_format).exists():
        simulate_to_folder(cfg, sim, progress=True)
    params = {"feature_node": {"ros__parameters": {"max_keypoints": 512, "window": 2, "retrieval_k": 1}},
              "pose_node": {"ros__parameters": {"update_every": 6, "max_images": args.max_images}},
              "inspection_node": {"ros__parameters": {"settle_s": 300.0}}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    params_file = args.out.parent / "soak_params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    run = args.out / "run"
    cmd = [*CLI, "graph", "--live", "drone1,drone2", "--no-calibrate", "--out", str(run), "--overwrite",
           "--reference", str(sim / "truth" / "aircraft_reference.ply"), "--settle", "30",
           "--timeout", str(int(args.minutes * 60 + 3600)), "--params", str(params_file)]
    args.out.mkdir(parents=True, exist_ok=True)
    graph_log = open(args.out / "graph.log", "w")
    graph = subprocess.Popen(cmd, stdout=graph_log, stderr=subprocess.STDOUT)
    driver_log = open(args.out / "driver.log", "w")
    driver = subprocess.Popen([sys.executable, "-m", "wing_inspection.sim.driver", str(bag_path_for(sim, cfg.bag_format)),
                               "drone1:compressed,drone2:raw", "--period", str(args.period),
                               "--duration", str(args.minutes * 60), "--wait", "600"],
                              stdout=driver_log, stderr=subprocess.STDOUT)
    samples: list[tuple[float, str, float]] = []   # (seconds since the nodes were up, process, RSS MB)
    t_start, last_row, names = None, -60.0, {}
    print(f"soak: {args.minutes:.0f} min, an image every {args.period} s, pose_node.max_images {args.max_images}; "
          f"logs in {args.out}", flush=True)
    try:
        while graph.poll() is None:
            time.sleep(args.sample)
            if not names and (run / "pids.json").exists():
                names = {pid: name for name, pid in json.loads((run / "pids.json").read_text()).items()}
                names[graph.pid] = "launcher"
            if not names:
                continue
            if t_start is None:
                t_start = time.monotonic()   # the nodes are up: time counts from here
            t = time.monotonic() - t_start
            for pid, name in names.items():
                v = rss_mb(pid)
                if v is not None:
                    samples.append((t, name, v))
            if t - last_row >= 60:
                last_row = t
                now = {n: v for tt, n, v in samples if tt == t}
                print(f"{t / 60:5.1f} min  " + "  ".join(f"{n} {v:.0f}" for n, v in sorted(now.items())) + "  (MB)",
                      flush=True)
    finally:
        if driver.poll() is None:
            driver.kill()
        if graph.poll() is None:
            graph.terminate()
            try:
                graph.wait(timeout=120)
            except subprocess.TimeoutExpired:
                graph.kill()
    print(f"graph exit {graph.returncode}; driver: {(args.out / 'driver.log').read_text().strip()[-200:]}")

    with open(args.out / "soak_rss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seconds", "process", "rss_mb"])
        w.writerows((round(t, 1), n, round(v, 1)) for t, n, v in samples)
    summarize(samples, args.warmup * 60, args.minutes * 60)

    sent = 0
    for word in (args.out / "driver.log").read_text().split("sent ")[1:]:
        sent = int(word.split()[0])
    report = run / "report" / "report.json"
    if report.exists():
        inputs = json.loads(report.read_text())["sections"].get("inputs", {})
        print(f"\nimages: {sent} sent by the drivers")
        for name, v in sorted(inputs.items()):
            keys = ("received", "processed", "waiting", "registered", "keyframes", "dropped", "errors")
            print(f"  {name:45s} " + "  ".join(f"{k} {v[k]}" for k in keys if k in v))
        feats = next((v for k, v in inputs.items() if k.endswith("feature_node: features")), {})
        if feats:
            rec, done, dropped, waiting = (int(feats.get(k, 0)) for k in ("received", "processed", "dropped", "waiting"))
            print(f"  lost before the feature node (best-effort transport): {sent - rec}; received but neither "
                  f"processed, waiting nor counted as dropped: {rec - done - dropped - waiting}")
        result = json.loads((run / "graph_result.json").read_text()) if (run / "graph_result.json").exists() else {}
        print(f"  registered {result.get('registered')}, findings {result.get('findings')}, "
              f"graph {result.get('seconds', 0):.0f} s")
    else:
        print(f"no report: see {args.out / 'graph.log'}")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(9, 5))
        for name in sorted({n for _, n, _ in samples}):
            pts = [(t / 60, v) for t, n, v in samples if n == name]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=name)
        ax.axvline(args.warmup, color="grey", ls="--", lw=0.8)
        ax.axvline(args.minutes, color="grey", ls=":", lw=0.8)
        ax.set_xlabel("minutes since the nodes were up")
        ax.set_ylabel("RSS (MB)")
        ax.set_title(f"live graph on a looping flight, an image every {args.period} s")
        ax.legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        fig.savefig(args.out / "soak_rss.png", dpi=110)
        print(f"plot: {args.out / 'soak_rss.png'}")
    except ImportError:
        pass
    return 0 if graph.returncode == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
