"""``wing-inspect segment``: module 4, part label masks."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wing_inspection.cli.common import load_images


def _cmd_segment(args: argparse.Namespace) -> int:
    import cv2

    from wing_inspection.core.segmentation import PartSegmenter, SegmentationConfig, overlay

    cfg = SegmentationConfig(model_path=args.model or "", score_threshold=args.score_threshold,
                             resize_long_edge=args.resize, device=args.device)
    segmenter = PartSegmenter(cfg)
    images = load_images(args.images, None, args.max_images)
    by_stem: dict[str, list[str]] = {}
    for name, _ in images:
        by_stem.setdefault(Path(name).stem, []).append(Path(name).name)
    clash = {stem: names for stem, names in by_stem.items() if len(names) > 1}
    if clash:   # one mask per image: two images may not share the name of their mask
        print("wing-inspect segment: error: images would share a mask file: "
              + "; ".join(f"{', '.join(n)} -> {stem}.png" for stem, n in sorted(clash.items()))
              + " (rename or move one of each)", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for name, rgb in images:
        seg = segmenter.segment(rgb)
        stem = Path(name).stem
        cv2.imwrite(str(out / f"{stem}.png"), seg.label)
        if args.overlays:
            cv2.imwrite(str(out / f"{stem}_overlay.jpg"), cv2.cvtColor(overlay(rgb, seg.label), cv2.COLOR_RGB2BGR))
        summary[stem] = [i.to_dict() for i in seg.instances]
        print(f"{stem}: " + (", ".join(f"{i.part.label} {i.score:.2f}" for i in seg.instances) or "no aircraft"))
    (out / "instances.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {len(images)} label masks (0 background, 1 left wing, 2 right wing, 3 fuselage, 4 tail) to {out}")
    return 0


def add_parsers(sub) -> None:
    """The ``segment`` subcommand."""
    p = sub.add_parser("segment", help="module 4: one PNG part label mask per image",
                       description="Run the part segmenter on every image of a folder (or the first image topic of "
                                   "a bag); writes OUT/<stem>.png (0 background, 1 left wing, 2 right wing, "
                                   "3 fuselage, 4 tail) and instances.json.")
    p.add_argument("--model", default=None, help="segmenter .pt (default: the model shipped for the simulator)")
    p.add_argument("--images", required=True, help="folder of images or a bag")
    p.add_argument("--out", required=True)
    p.add_argument("--score-threshold", type=float, default=0.5)
    p.add_argument("--resize", type=int, default=0, help="network input long edge (0: as trained)")
    p.add_argument("--device", default="auto")
    p.add_argument("--overlays", action="store_true", help="also write <stem>_overlay.jpg (Fig. 15)")
    p.add_argument("--max-images", type=int, default=100000)
    p.set_defaults(func=_cmd_segment)
