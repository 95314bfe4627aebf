"""core/upstream.py: the upstream nodes' output folders into a downstream report (the live graph's report)."""

from __future__ import annotations

import json

import cv2
import numpy as np

from wing_inspection.core.report import Report
from wing_inspection.core.upstream import add_upstream


def _png(path, value):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((20, 30, 3), value, np.uint8))


def test_upstream_folders_fill_the_module_sections_and_bad_files_become_errors(tmp_path):
    cal, poses, masks = tmp_path / "calibration" / "drone1", tmp_path / "poses", tmp_path / "masks" / "drone1"
    cal.mkdir(parents=True)
    (cal / "calibration.json").write_text(json.dumps({"camera": {"name": "drone1", "width": 640, "height": 480},
                                                      "rms_px": 0.21, "views_used": 12, "views_total": 14}))
    _png(cal / "per_view_errors.png", 10)
    _png(cal / "board_poses.png", 20)
    poses.mkdir()
    feats = tmp_path / "features"
    feats.mkdir()
    (feats / "feature_stats.json").write_text(json.dumps({"extractor": "aliked", "matcher": "lightglue", "window": 3,
                                                         "retrieval_k": 2, "images": {
        "a/1": {"keypoints": 500, "seconds": 1.0, "matches": {}},
        "a/2": {"keypoints": 480, "seconds": 2.0, "matches": {"a/1": 120}},
        "a/3": {"keypoints": 460, "seconds": 3.0, "matches": {"a/2": 100, "a/1": 10}}}}))
    (poses / "sparse_stats.json").write_text(json.dumps({"registered": 30, "images": 32, "points": 1100,
                                                         "mean_reproj_error_px": 0.66149}))
    _png(poses / "poses.png", 30)
    for k in range(9):
        _png(masks / f"overlay_{1000 + k}.png", 40 + k)
    (masks / ".overlay_2000.png.tmp").write_bytes(b"\x89PNG half")   # a writer mid-file is not picked up
    report = Report("t")
    found = add_upstream(report, [cal, feats, poses, masks, tmp_path / "not_yet"])
    assert report.errors == []
    assert report.sections["calibration"] == {"drone1": {"rms_px": 0.21, "views": 12, "views_total": 14}}
    assert report.sections["features"] == {
        "live": "aliked + lightglue, window 3, retrieval 2", "images": 3, "pairs": 3, "keypoints_mean": 480.0,
        "keypoints_min": 460, "seconds_per_image": 2.0, "matches_per_pair_median": 100.0, "matches_per_pair_min": 10,
        "pairs_under_15_matches": 1}
    assert report.sections["poses"] == {"registered": 30, "images": 32, "points": 1100, "mean_reprojection_px": 0.661}
    assert report.sections["segmentation"] == {"drone1": {"overlays_written": 9, "shown": 3}}
    assert [c for c, _ in report.figures["segmentation"]] == [f"drone1 {s}: parts (Fig. 15)" for s in (1000, 1004, 1008)]
    assert len(report.figures["calibration"]) == 2 and len(report.figures["poses"]) == 1
    assert found[str(tmp_path / "not_yet")] == [] and report.sections["upstream"][str(tmp_path / "not_yet")] == ["nothing yet"]
    paths = report.write(tmp_path / "report")
    doc = json.loads(paths["json"].read_text())
    assert sum(len(v) for v in doc["figures"].values()) == 6
    assert paths["html"].read_text().count("data:image/png;base64,") == 6

    # a truncated JSON and a half-written PNG: errors a user can act on, the rest still in
    (cal / "calibration.json").write_text('{"camera": "drone1", "rms_')
    (poses / "poses.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    report = Report("t")
    add_upstream(report, [cal, poses])
    stages = sorted(e["stage"] for e in report.errors)
    assert stages == ["calibration", "poses"], report.errors
    assert any("calibration.json" in e["message"] for e in report.errors)
    assert any("poses.png" in e["message"] and "decode" in e["message"] for e in report.errors)
    assert "calibration" not in report.sections and report.sections["poses"]["registered"] == 30


def test_feature_stats_of_instances_sharing_a_stream_are_one_summary(tmp_path):
    """Feature nodes sharing a flight write feature_stats.<k>.json each: the report counts their images together."""
    def share(k, images):
        (tmp_path / f"feature_stats.{k}.json").write_text(json.dumps({
            "extractor": "aliked", "matcher": "lightglue", "window": 2, "retrieval_k": 1, "shard": [k, 2],
            "images": images}))

    share(0, {"a/1": {"keypoints": 500, "seconds": 1.0, "matches": {}},
              "a/3": {"keypoints": 400, "seconds": 1.0, "matches": {"a/2": 90, "a/1": 30}}})
    share(1, {"a/2": {"keypoints": 600, "seconds": 3.0, "matches": {"a/1": 120}}})
    report = Report("t")
    add_upstream(report, [tmp_path])
    got = report.sections["features"]
    assert (got["images"], got["pairs"], got["keypoints_mean"], got["keypoints_min"]) == (3, 3, 500.0, 400)
    assert got["instances"] == 2 and got["matches_per_pair_median"] == 90.0
