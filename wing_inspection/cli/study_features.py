"""``wing-inspect study-features``: module 2's feature study (Table 1, Fig. 13, Fig. 11c)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wing_inspection.cli.common import load_images


def _cmd_study_features(args: argparse.Namespace) -> int:
    from wing_inspection.core.feature_study import study_features, write_study
    from wing_inspection.core.features import FeatureConfig

    cfg = FeatureConfig(extractor=args.extractor, matcher="mutual_nn", superpoint_weights=args.superpoint_weights or "",
                        resize_long_edge=args.resize)
    images = load_images(args.source, args.topic, args.max_images)
    print(f"studying {len(images)} images with {cfg.extractor}")
    study = study_features(images, cfg)
    paths = write_study(study, images, Path(args.out))
    print(paths["table"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def add_parsers(sub) -> None:
    """The ``study-features`` subcommand."""
    p = sub.add_parser("study-features", help="the paper's feature study: Table 1, Fig. 13, Fig. 11c",
                       description="Keypoint count for confidence thresholds v1 in {0.01..0.04}, the cumulative "
                                   "share of mutual nearest-neighbour matches under distance v2 in 0.1..1.0 "
                                   "(adjacent images), and the trace figure of one pair.")
    p.add_argument("source", help="bag (first non-calibration image topic, or --topic) or folder of images")
    p.add_argument("--topic", help="image topic of the bag")
    p.add_argument("--extractor", default="aliked", choices=["aliked", "superpoint", "sift"])
    p.add_argument("--superpoint-weights", help="official SuperPoint weights (for --extractor superpoint)")
    p.add_argument("--resize", type=int, default=1024, help="long edge the network sees (0: full size)")
    p.add_argument("--max-images", type=int, default=12)
    p.add_argument("--out", default="feature_study", help="output folder")
    p.set_defaults(func=_cmd_study_features)
