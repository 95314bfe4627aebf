"""``wing-inspect train-segmenter``: module 4's training."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_train_segmenter(args: argparse.Namespace) -> int:
    from wing_inspection.config import from_mapping
    from wing_inspection.core.segmentation_train import TrainConfig, train_segmenter

    values = {k: getattr(args, k) for k in ("arch", "epochs", "runs", "batch_size", "lr", "min_size", "max_size",
                                            "max_steps", "seed", "threads", "device", "pretrained", "eval_every")
              if getattr(args, k) is not None}
    if args.no_mirror:
        values["mirror"] = False
    cfg = from_mapping(TrainConfig, values, "train-segmenter")
    result = train_segmenter(args.coco_json, args.images, Path(args.out), cfg, resume=args.resume,
                             progress=not args.quiet)
    best = result["best"]
    print("validation: mean IoU {:.3f}; ".format(best["mean_iou"]) +
          ", ".join(f"{k} {v:.3f}" for k, v in best["iou"].items()) +
          f"; mask AP50 {best['ap50']:.3f}, AP {best['ap']:.3f}")
    print(f"wrote {result['model']}, metrics.json, loss_curves.png in {args.out}")
    return 0


def add_parsers(sub) -> None:
    """The ``train-segmenter`` subcommand."""
    p = sub.add_parser("train-segmenter", help="module 4: train the Mask R-CNN part segmenter on a COCO set",
                       description="Mask R-CNN for left wing, right wing, fuselage, tail. The paper's augmentation "
                                   "(zoom, translation, mirror with left/right wing swapped) plus photometric "
                                   "jitter; shuffled 70/30 split; --runs independent runs, the best by validation "
                                   "IoU kept. Writes OUT/segmenter.pt, metrics.json (per-part IoU, mask AP), "
                                   "loss_curves.png (Fig. 16), checkpoint.pt (--resume).")
    p.add_argument("coco_json", help="COCO instance segmentation file (polygons; categories named by part)")
    p.add_argument("images", nargs="?", default=None, help="folder the file_name entries are relative to "
                   "(default: the JSON's folder)")
    p.add_argument("--out", required=True)
    p.add_argument("--arch", choices=["mobilenet_v3_small", "resnet50"], default=None,
                   help="mobilenet_v3_small (default, CPU) or resnet50 (the paper's ResNet-50-FPN)")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--runs", type=int, default=None, help="independent runs, best kept (paper: 12)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--min-size", type=int, default=None, help="network input short edge")
    p.add_argument("--max-size", type=int, default=None, help="network input long edge")
    p.add_argument("--max-steps", type=int, default=None, help="cap on steps per run")
    p.add_argument("--eval-every", type=int, default=None, help="validate every N epochs")
    p.add_argument("--pretrained", default=None, help="auto (torch hub cache, no download), none, or a weights file")
    p.add_argument("--no-mirror", action="store_true", help="no mirror augmentation")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_train_segmenter)
