"""The upstream modules' results in a report built downstream of them (the live graph's inspection report).

Each node writes its results and figures into its own ``output_dir``: calibration_node ``calibration.json`` with
``per_view_errors.png`` and ``board_poses.png`` (Fig. 10), feature_node ``feature_stats.json`` (keypoints per image,
verified matches per pair: the live counterpart of Table 1; the threshold study needs the images again and stays
offline), pose_node ``sparse_stats.json`` with ``poses.png``
(Fig. 14), segmentation_node ``overlay_<stamp>.png`` (Fig. 15; ``max_overlays`` of them, evenly over the flight).
:func:`add_upstream` reads whichever of those a
folder holds into the report's sections, as the offline pipeline does from its own stages, so the live report
holds modules 1 to 4 beside 5 and 6. A folder with nothing yet (the node has not written) is listed as such;
a file that cannot be read (truncated JSON, a PNG half written) is an error in the report, never a crash.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from wing_inspection.core.report import Report

OVERLAY_PREFIX = "overlay_"


@contextmanager
def written_whole(path: str | Path) -> Iterator[Path]:
    """Write to the yielded hidden temporary beside ``path`` (same suffix, so writers infer the format); it
    becomes ``path`` in one rename when the block ends: a reader of the upstream folders never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)   # a write that failed leaves no hidden temporary behind


def _read_png(path: Path) -> np.ndarray | None:
    """RGB array of a PNG, None when it does not decode (a writer may be mid-file)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _figure(report: Report, section: str, caption: str, path: Path) -> bool:
    try:
        img = _read_png(path)
    except OSError as err:
        img, why = None, str(err)
    else:
        why = "it does not decode as an image"
    if img is None:
        report.add_error(section, f"cannot read {path}: {why}")
        return False
    report.add_figure(section, caption, img)
    return True


def _json(report: Report, section: str, path: Path) -> dict | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        report.add_error(section, f"cannot read {path}: {err}")
        return None
    if not isinstance(doc, dict):
        report.add_error(section, f"{path} holds no JSON object")
        return None
    return doc


def _feature_summary(doc: dict) -> dict:
    """feature_node's ``feature_stats.json`` in a few numbers: keypoints per image, verified matches per pair."""
    images = doc.get("images") or {}
    kp = np.array([v.get("keypoints", 0) for v in images.values()], float)
    per_pair = np.array([n for v in images.values() for n in (v.get("matches") or {}).values()], float)
    secs = np.array([v.get("seconds", 0.0) for v in images.values()], float)
    out = {"live": f"{doc.get('extractor', '?')} + {doc.get('matcher', '?')}, window {doc.get('window')}, "
                   f"retrieval {doc.get('retrieval_k')}", "images": len(images), "pairs": int(len(per_pair))}
    if len(kp):
        out.update(keypoints_mean=round(float(kp.mean()), 1), keypoints_min=int(kp.min()),
                   seconds_per_image=round(float(secs.mean()), 3))
    if len(per_pair):
        out.update(matches_per_pair_median=float(np.median(per_pair)), matches_per_pair_min=int(per_pair.min()),
                   pairs_under_15_matches=int(np.sum(per_pair < 15)))
    return out


def add_upstream(report: Report, dirs: list[str | Path] | tuple[str | Path, ...], max_overlays: int = 3) -> dict:
    """Add the results found in ``dirs`` (upstream nodes' output folders) to ``report``; returns, per folder,
    what it held (also the report's ``upstream`` section)."""
    found: dict[str, list[str]] = {}
    for d in dirs:
        d = Path(d)
        got = found.setdefault(str(d), [])
        if not d.is_dir():
            continue
        calib = d / "calibration.json"
        if calib.is_file() and (doc := _json(report, "calibration", calib)) is not None:
            cam = doc.get("camera")   # the camera model as calibrated: its name is the drone's
            name = str((cam.get("name") if isinstance(cam, dict) else cam) or d.name)
            report.add_section("calibration", {name: {
                "rms_px": doc.get("rms_px"), "views": doc.get("views_used", len(doc.get("views", []))),
                "views_total": doc.get("views_total")}})
            got.append("calibration")
            for png in ("per_view_errors.png", "board_poses.png"):
                if (d / png).is_file():
                    _figure(report, "calibration", f"{name}: {png[:-4].replace('_', ' ')} (Fig. 10)", d / png)
        # one feature node writes feature_stats.json; instances sharing a stream feature_stats.<k>.json each
        shares = [doc for f in sorted(d.glob("feature_stats*.json")) if f.is_file()
                  and (doc := _json(report, "features", f)) is not None]
        if shares:
            doc = {**shares[0], "images": {i: v for s in shares for i, v in (s.get("images") or {}).items()}}
            summary = _feature_summary(doc)
            if len(shares) > 1:
                summary["instances"] = len(shares)
            report.add_section("features", summary)
            got.append("features")
        stats = d / "sparse_stats.json"
        if stats.is_file() and (doc := _json(report, "poses", stats)) is not None:
            report.add_section("poses", {
                "registered": doc.get("registered"), "images": doc.get("images"), "points": doc.get("points"),
                "mean_reprojection_px": None if doc.get("mean_reproj_error_px") is None
                else round(float(doc["mean_reproj_error_px"]), 3)})
            got.append("poses")
            if (d / "poses.png").is_file():
                _figure(report, "poses", "camera poses around the sparse cloud (Fig. 14)", d / "poses.png")
        overlays = sorted(d.glob(f"{OVERLAY_PREFIX}*.png"))
        if overlays:
            pick = [overlays[int(k)] for k in np.unique(np.linspace(0, len(overlays) - 1, max_overlays).round())]
            shown = sum(_figure(report, "segmentation", f"{d.name} {p.stem[len(OVERLAY_PREFIX):]}: parts (Fig. 15)", p)
                        for p in pick)
            report.add_section("segmentation", {d.name: {"overlays_written": len(overlays), "shown": shown}})
            got.append("segmentation")
    if found:
        report.add_section("upstream", {k: v or ["nothing yet"] for k, v in found.items()})
    return found
