"""Module 4: train the part segmenter on a fresh simulated COCO set, then its IoU on held-out views and its speed.

1. ``wing-inspect simulate`` writes a 320-image COCO set (seed 7); training as in ``models/README.md``
   (mobilenet_v3_small Mask R-CNN, 60 epochs) — prints the wall time (target <= 45 min on 2 cores) and the
   validation IoU / mask AP. ``--model M`` skips training and measures M.
2. Held-out views never used in training: a flight of another seed at 960x720 (the demo's size) with the
   renderer's truth masks — per-part IoU (targets: mean >= 0.85, every part >= 0.75).
3. Speed at 1024 px long edge (target <= 2 s per image on 2 CPU cores), against OpenCV's SIFT detection on the
   same image as a peer in the same run.
Usage: .venv/bin/python bench/bench_segmentation.py [--model models/segmenter_sim.pt] [--epochs 60]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from wing_inspection.core.evaluation import mask_iou
from wing_inspection.core.segmentation import PartSegmenter, SegmentationConfig
from wing_inspection.sim.flight import SimConfig, render_flight


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", help="measure this model instead of training one")
    ap.add_argument("--epochs", type=int, default=60)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_seg_"))
    model = args.model
    if not model:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "wing_inspection.cli", "simulate", "--preset", "demo", "--seed", "7",
                        "--images", "3", "--calib-views", "1", "--seg-images", "320", "--quiet", str(tmp / "sim")],
                       check=True)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "wing_inspection.cli", "train-segmenter",
                        str(tmp / "sim" / "segmentation" / "annotations.json"), "--out", str(tmp / "train"),
                        "--epochs", str(args.epochs), "--eval-every", "10", "--quiet"], check=True)
        t_train = time.perf_counter() - t0
        metrics = json.loads((tmp / "train" / "metrics.json").read_text())
        print(f"simulate COCO set: {t_sim:.0f} s; train: {t_train / 60:.1f} min (target <= 45 min); validation "
              f"mean IoU {metrics['best']['mean_iou']:.3f}, mask AP50 {metrics['best']['ap50']:.3f}, "
              f"AP {metrics['best']['ap']:.3f}")
        model = str(tmp / "train" / "segmenter.pt")
    seg = PartSegmenter(SegmentationConfig(model_path=model or ""))
    cfg = SimConfig.from_preset("demo", seed=21, drones=2, images_per_drone=12)
    preds, truths = [], []
    for _, _, r in render_flight(cfg):
        preds.append(seg.segment(r.rgb).label)
        truths.append(r.part)
    iou = mask_iou(preds, truths)
    parts = {k: v for k, v in iou.items() if k != "mean"}
    print(f"held-out flight views (seed 21, 24 x 960x720): mean IoU {iou['mean']:.3f} (target >= 0.85), "
          + ", ".join(f"{k} {v:.3f}" for k, v in parts.items()) + f"; min {min(parts.values()):.3f} (target >= 0.75)")
    big = cv2.resize(render_flight(SimConfig.from_preset("demo", seed=22, drones=1, images_per_drone=3))[0][2].rgb,
                     (1024, 768))
    seg1024 = PartSegmenter(SegmentationConfig(model_path=model or "", resize_long_edge=1024))
    seg1024.segment(big)
    t0 = time.perf_counter()
    for _ in range(5):
        seg1024.segment(big)
    t_seg = (time.perf_counter() - t0) / 5
    sift = cv2.SIFT_create(4000)
    gray = cv2.cvtColor(big, cv2.COLOR_RGB2GRAY)
    t0 = time.perf_counter()
    for _ in range(5):
        sift.detectAndCompute(gray, None)
    t_sift = (time.perf_counter() - t0) / 5
    seg.segment(big)
    t0 = time.perf_counter()
    for _ in range(5):
        seg.segment(big)
    t_native = (time.perf_counter() - t0) / 5
    print(f"speed at 1024x768: {t_seg:.2f} s per image at a 1024 px network input (target <= 2 s), "
          f"{t_native:.2f} s at the trained input size; OpenCV SIFT on the same image {t_sift:.2f} s "
          f"(ratio {t_seg / t_sift:.1f}x)")


if __name__ == "__main__":
    main()
