"""``wing-inspect demo``: the main job with no arguments.

Simulates the demo flight (2 drones, dents on the right wing and fuselage, paint damage on the left
wing) and runs every stage that exists on it, writing everything under the run folder. Stages are
skipped when their outputs are already there, so a second run resumes.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from wing_inspection.io.bag import BagReader
from wing_inspection.io.info import bag_summary, format_summary
from wing_inspection.sim.flight import SimConfig, bag_path_for, simulate_to_folder

log = logging.getLogger(__name__)


def run_demo(out: Path, seed: int = 0) -> int:
    """Run the demo into ``out``; returns an exit code."""
    out = Path(out)
    sim_dir = out / "sim"
    cfg = SimConfig.preset("demo", seed=seed)
    bag = bag_path_for(sim_dir, cfg.bag_format)
    if not bag.exists():
        print(f"[1/3] simulating a {cfg.drones}-drone flight ({cfg.drones * cfg.images_per_drone} images) -> {sim_dir}")
        simulate_to_folder(cfg, sim_dir, progress=True)
    else:
        print(f"[1/3] simulation found in {sim_dir} (delete it to simulate again)")
    print(f"[2/3] bag summary of {bag}")
    with BagReader(bag) as reader:
        summary = bag_summary(reader)
    print(format_summary(summary))
    (out / "bag_info.json").write_text(json.dumps(summary, indent=2))
    print(f"[3/3] contact sheet: {sim_dir / 'contact_sheet.png'}; ground truth: {sim_dir / 'truth'}")
    print("later stages (calibration, features, poses, segmentation, dense, report) join the demo as they land")
    return 0
