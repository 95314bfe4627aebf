"""Module 4's validation metrics: per-part mask IoU and COCO-style mask AP of a trained segmenter."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.core.segmentation import label_from_output, load_model, to_tensor

if TYPE_CHECKING:
    from wing_inspection.core.segmentation_train import Sample


def _ap(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    """COCO 101-point interpolated average precision."""
    if n_gt == 0:
        return float("nan")
    if len(tp) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    out = []
    for r in np.linspace(0, 1, 101):
        i = np.searchsorted(recall, r, side="left")
        out.append(precision[i] if i < len(precision) else 0.0)
    return float(np.mean(out))


def mask_ap(detections: list[list[tuple[int, float, np.ndarray]]], truths: list[list[tuple[int, np.ndarray]]]
            ) -> dict[str, float]:
    """COCO-style mask AP per image list: ``detections[i] = [(label, score, mask)]``, ``truths[i] = [(label, mask)]``.

    Returns ``ap`` (IoU 0.50:0.95), ``ap50``, ``ap75`` averaged over the parts, and ``ap50_<part>``.
    """
    thresholds = np.linspace(0.5, 0.95, 10)
    per_part: dict[Part, np.ndarray] = {}
    for part in AIRCRAFT_PARTS:
        aps = []
        for t in thresholds:
            tps, scs, n_gt = [], [], 0
            for dets, gts in zip(detections, truths, strict=True):
                g = [m for lab, m in gts if lab == int(part)]
                n_gt += len(g)
                d = sorted([(s, m) for lab, s, m in dets if lab == int(part)], key=lambda x: -x[0])
                used = [False] * len(g)
                for s, m in d:
                    best, bi = 0.0, -1
                    for j, gm in enumerate(g):
                        if used[j]:
                            continue
                        inter = np.count_nonzero(m & gm)
                        iou = inter / max(np.count_nonzero(m | gm), 1)
                        if iou > best:
                            best, bi = iou, j
                    ok = bi >= 0 and best >= t
                    if ok:
                        used[bi] = True
                    tps.append(ok)
                    scs.append(s)
            aps.append(_ap(np.array(tps, bool), np.array(scs, float), n_gt))
        per_part[part] = np.array(aps)
    valid = [v for v in per_part.values() if not np.isnan(v[0])]
    out = {"ap": float(np.mean([v.mean() for v in valid])) if valid else float("nan"),
           "ap50": float(np.mean([v[0] for v in valid])) if valid else float("nan"),
           "ap75": float(np.mean([v[5] for v in valid])) if valid else float("nan")}
    for part, v in per_part.items():
        out[f"ap50_{part.label}"] = float(v[0])
    return out


def evaluate_model(model: Any, samples: list[Sample], device: str = "cpu", score_threshold: float = 0.5
                   ) -> dict[str, Any]:
    """Per-part IoU of the label masks (over the whole set) and mask AP of the instances."""
    import torch

    from wing_inspection.core.evaluation import mask_iou

    model.eval()
    preds, truths, dets, gts = [], [], [], []
    with torch.inference_mode():
        for s in samples:
            rgb = s.image()
            out = model([to_tensor(rgb, device)])[0]
            preds.append(label_from_output(out, rgb.shape[:2], score_threshold).label)
            truths.append(s.label())
            probs = out["masks"][:, 0].float().cpu().numpy() >= 0.5
            dets.append([(int(lab), float(sc), m) for lab, sc, m in
                         zip(out["labels"].cpu().numpy(), out["scores"].float().cpu().numpy(), probs, strict=True)])
            gts.append([(int(p), m.astype(bool)) for p, m in zip(s.parts, s.masks(), strict=True)])
    iou = mask_iou(preds, truths)
    return {"iou": {k: float(v) for k, v in iou.items() if k != "mean"}, "mean_iou": float(iou["mean"]),
            "min_part_iou": float(min(v for k, v in iou.items() if k != "mean")), **mask_ap(dets, gts),
            "images": len(samples)}


def evaluate_on_folder(model_path: str | Path, images: list[np.ndarray], truths: list[np.ndarray],
                       device: str = "cpu", score_threshold: float = 0.5) -> dict[str, float]:
    """Per-part IoU of a saved model on images with truth label masks (e.g. simulated flight views)."""
    import torch

    from wing_inspection.core.evaluation import mask_iou

    model, _, _ = load_model(model_path, device)
    preds = []
    with torch.inference_mode():
        for rgb in images:
            preds.append(label_from_output(model([to_tensor(rgb, device)])[0], rgb.shape[:2], score_threshold).label)
    return mask_iou(preds, truths)
