"""Module 6 and the whole offline pipeline on simulated flights with known dents; the report in Chromium.

1. The demo flight (dents 4 and 3 mm on the right wing, a 2.5 mm bump on the fuselage): every stage's wall
   time and peak memory, then the grading against the truth — mesh median distance (target 0.1 % of span),
   findings matched / missed / false, centre errors (target 1 % of span), depth errors (target 25 %).
2. The same flight without damage: findings must be none.
3. ``chromium --headless --screenshot`` of report.html (Debian's chromium), its size printed.
Usage: .venv/bin/python bench/bench_inspection.py [--out DIR] [--skip-undamaged] [--screenshot REPORT_HTML]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import tempfile
from pathlib import Path

from wing_inspection.demo import grade
from wing_inspection.pipeline import PipelineConfig, run_pipeline
from wing_inspection.sim.flight import SimConfig, bag_path_for, load_truth, simulate_to_folder


def one(out: Path, cfg: SimConfig, label: str) -> dict:
    sim = out / "sim"
    if not bag_path_for(sim, "mcap").exists():
        simulate_to_folder(cfg, sim, progress=False)
    board = load_truth(sim)["calibration"]["board"]
    res = run_pipeline(bag_path_for(sim, "mcap"), out / "report",
                       PipelineConfig(reference_path=str(sim / "truth" / "aircraft_reference.ply"), aircraft_id=label),
                       board=(board["cols"], board["rows"], board["square_m"]))
    g = grade(res, sim, cfg)
    print(f"{label}: stage times (s) " + ", ".join(f"{k} {v:.0f}" for k, v in res["timings"].items())
          + f"; peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    print(f"{label}: " + json.dumps(g, default=float))
    return {"result": res, "grade": g}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--skip-undamaged", action="store_true")
    ap.add_argument("--screenshot", metavar="REPORT_HTML", default=None,
                    help="only take the Chromium screenshot of an existing report.html (written beside it)")
    args = ap.parse_args()
    if args.screenshot:
        html = Path(args.screenshot)
        screenshot(html, html.with_name("report_screenshot.png"))
        return
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_inspection_"))
    damaged = one(out / "damaged", SimConfig.from_preset("demo"), "damaged")
    if not args.skip_undamaged:
        und = one(out / "undamaged", SimConfig.from_preset("demo", damage=()), "undamaged")
        print(f"undamaged aircraft: {len(und['result']['inspection']['findings'])} findings (target 0)")
    screenshot(Path(damaged["result"]["paths"]["html"]), out / "report_screenshot.png")


def screenshot(html: Path, png: Path) -> None:
    """Debian's Chromium, headless, with the flags this closed network needs (no background connections)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        print("chromium not installed (apt-get install chromium): no screenshot")
        return
    with tempfile.TemporaryDirectory(prefix="chromium_profile_") as profile:
        run = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                              "--no-first-run", "--disable-background-networking", "--disable-component-update",
                              "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars",
                              f"--screenshot={png}", "--window-size=1400,9000", html.resolve().as_uri()],
                             check=False, capture_output=True, text=True, timeout=180)
    size = png.stat().st_size if png.exists() else 0
    print(f"Chromium screenshot of {html}: {png} ({size} bytes, exit {run.returncode})")
    if not size:
        print(run.stderr[-2000:])

if __name__ == "__main__":
    main()
