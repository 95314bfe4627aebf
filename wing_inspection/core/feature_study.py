"""The paper's feature study: Table 1 (keypoints vs confidence threshold v1), Fig. 13 (cumulative share
of nearest-neighbour matches under distance v2) and Fig. 11c (matches traced on an image, coloured by
NN distance)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.features import FeatureConfig, Features, make_extractor
from wing_inspection.core.matching import mutual_nn

V1_VALUES = (0.01, 0.02, 0.03, 0.04)
V2_VALUES = tuple(round(0.1 * k, 1) for k in range(1, 11))


def study_features(images: list[tuple[str, np.ndarray]], cfg: FeatureConfig) -> dict[str, Any]:
    """Run the study on ``images`` (name, RGB) taken in order; adjacent images form the pairs."""
    low = dataclasses.replace(cfg, detection_threshold=min(cfg.detection_threshold, 0.01),
                              keypoint_threshold=min(cfg.keypoint_threshold, 0.01), min_local_contrast=0.0,
                              max_keypoints=max(cfg.max_keypoints, 4096))
    extractor = make_extractor(low)
    feats = [extractor.extract(img) for _, img in images]
    rows = []
    for v1 in V1_VALUES:
        counts = [int(np.sum(f.scores >= v1)) for f in feats]
        dists = np.concatenate([mutual_nn(a, b, v1=v1, v2=2.01).distances for a, b in zip(feats, feats[1:])]
                               or [np.zeros(0)])
        rows.append({"v1": v1, "keypoints_mean": float(np.mean(counts)), "keypoints_per_image": counts,
                     "matches": int(len(dists)), "share_nnd_below_0.5": float(np.mean(dists < 0.5)) if len(dists) else 0.0})
    d02 = np.concatenate([mutual_nn(a, b, v1=0.02, v2=2.01).distances for a, b in zip(feats, feats[1:])]
                         or [np.zeros(0)])
    cumulative = [{"v2": v2, "share": float(np.mean(d02 < v2)) if len(d02) else 0.0} for v2 in V2_VALUES]
    return {"extractor": cfg.extractor, "images": [n for n, _ in images], "table1": rows, "fig13": cumulative,
            "pairs": max(0, len(images) - 1), "_features": feats}


def plot_study(study: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    rows = study["table1"]
    a.bar([str(r["v1"]) for r in rows], [r["keypoints_mean"] for r in rows], color="#3572b0")
    for k, r in enumerate(rows):
        a.text(k, r["keypoints_mean"], f"{r['keypoints_mean']:.0f}", ha="center", va="bottom", fontsize=8)
    a.set_xlabel("keypoint confidence threshold v1")
    a.set_ylabel("keypoints per image (mean)")
    a.set_title(f"Table 1 — keypoints vs v1 ({study['extractor']})")
    xs = [c["v2"] for c in study["fig13"]]
    b.plot(xs, [100 * c["share"] for c in study["fig13"]], marker="o", color="#c0392b")
    b.axvline(0.5, color="grey", linestyle="--", linewidth=0.8)
    b.set_xlabel("normalised nearest-neighbour distance v2")
    b.set_ylabel("matches below v2 (%)")
    b.set_ylim(0, 101)
    b.set_title("Fig. 13 — cumulative NN-distance distribution (v1 = 0.02)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_trace(img0: np.ndarray, f0: Features, f1: Features, path: Path, v2: float = 0.5) -> int:
    """Fig. 11c: each mutual-NN match drawn on image 0 from its keypoint to the matched position in image 1,
    coloured by NN distance (blue close, red far). Returns the number of matches drawn."""
    m = mutual_nn(f0, f1, v1=0.02, v2=v2)
    canvas = img0.copy() if img0.ndim == 3 else cv2.cvtColor(img0, cv2.COLOR_GRAY2RGB)
    cmap = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_JET)[:, 0, ::-1]
    for (i, j), d in zip(m.indices, m.distances):
        c = tuple(int(x) for x in cmap[int(np.clip(d / v2, 0, 1) * 255)])
        p, q = tuple(np.round(f0.keypoints[i]).astype(int)), tuple(np.round(f1.keypoints[j]).astype(int))
        cv2.line(canvas, p, q, c, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, c, -1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    return len(m)


def write_study(study: dict[str, Any], images: list[tuple[str, np.ndarray]], out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    feats = study.pop("_features")
    paths = {"json": out / "feature_study.json", "table": out / "feature_study.md", "plot": out / "feature_study.png",
             "trace": out / "trace.png"}
    lines = [f"# Feature study ({study['extractor']}, {len(images)} images, {study['pairs']} adjacent pairs)", "",
             "| v1 | keypoints / image | mutual-NN matches | share with NND < 0.5 |", "|---|---|---|---|"]
    for r in study["table1"]:
        lines.append(f"| {r['v1']} | {r['keypoints_mean']:.0f} | {r['matches']} | {100 * r['share_nnd_below_0.5']:.1f} % |")
    lines += ["", "| v2 | " + " | ".join(str(c["v2"]) for c in study["fig13"]) + " |",
              "|---|" + "---|" * len(study["fig13"]),
              "| share | " + " | ".join(f"{100 * c['share']:.1f} %" for c in study["fig13"]) + " |"]
    paths["table"].write_text("\n".join(lines) + "\n")
    plot_study(study, paths["plot"])
    if len(images) >= 2:
        study["trace_matches"] = plot_trace(images[0][1], feats[0], feats[1], paths["trace"])
    paths["json"].write_text(json.dumps(study, indent=1) + "\n")
    return paths
