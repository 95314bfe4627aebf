"""wing-inspect sparse on the real photos of ../shared/data/sceaux_castle, and its bad-input errors."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from wing_inspection.cli import main as cli_main


def test_sparse_registers_every_real_photo(shared_data, tmp_path):
    """The fast setting (bench/bench_poses.py: a fifth of the COLMAP CLI's time here) still registers every photo."""
    folder = shared_data / "sceaux_castle"
    out = tmp_path / "sparse_run"
    code = cli_main(["sparse", "--images", str(folder), "--camera-info", str(folder / "K.txt"), "--refine-intrinsics",
                     "--pairs", "sequential", "--window", "2", "--retrieval-k", "2", "--max-keypoints", "1024",
                     "--known-length", "100_7100.JPG", "100_7110.JPG", "10.0", "--known-length-std", "0.05",
                     "--out", str(out)])
    assert code == 0
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 11 and rec.compute_mean_reprojection_error() < 1.0
    stats = json.loads((out / "sparse_stats.json").read_text())
    assert stats["registered"] == 11 and stats["points"] > 1000 and stats["mean_track_length"] > 3
    assert max(s["keypoints"] for s in stats["per_image"].values()) <= 1024
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses["cam_from_world"]) == 11 and poses["frame"] == "metric" and poses["note"] == ""
    assert poses["scale"]["metres_per_unit"] == 1.0 and poses["scale"]["relative_std"] == pytest.approx(0.005)
    centre = {k: -np.asarray(T)[:3, :3].T @ np.asarray(T)[:3, 3] for k, T in poses["cam_from_world"].items()}
    assert np.linalg.norm(centre["100_7100.JPG"] - centre["100_7110.JPG"]) == pytest.approx(10.0, rel=1e-6)
    # the COLMAP model on disk is in metres too
    by_name = {im.name: im for im in rec.images.values()}
    assert np.linalg.norm(by_name["100_7100.JPG"].projection_center() - by_name["100_7110.JPG"].projection_center()) \
        == pytest.approx(10.0, rel=1e-4)
    assert (out / "poses.png").stat().st_size > 20_000 and (out / "sparse_points.ply").stat().st_size > 10_000


def test_sparse_without_camera_info_is_refused(shared_data, tmp_path, capsys):
    assert cli_main(["sparse", "--images", str(shared_data / "sceaux_castle"), "--out", str(tmp_path / "x")]) == 2
    assert "missing camera_info" in capsys.readouterr().err


def test_sparse_with_an_unreadable_scale_input_is_refused(shared_data, tmp_path, capsys):
    folder = shared_data / "sceaux_castle"
    base = ["sparse", "--images", str(folder), "--camera-info", str(folder / "K.txt"), "--out", str(tmp_path / "x")]
    assert cli_main(base + ["--pose-priors", str(tmp_path / "none.json")]) == 2
    assert "pose priors file" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert cli_main(base + ["--known-length", "100_7100.JPG", "100_7110.JPG", "ten"]) == 2
    assert "is not a number" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_sparse_options_default_to_the_stage_configs():
    from wing_inspection.cli import build_parser
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.sparse_pipeline import PairConfig

    args = build_parser().parse_args(["sparse", "--images", "x", "--out", "y"])
    assert (args.pairs, args.window, args.retrieval_k) == (PairConfig.mode, PairConfig.window, PairConfig.retrieval_k)
    assert (args.max_keypoints, args.resize) == (FeatureConfig.max_keypoints, FeatureConfig.resize_long_edge)


def test_segment_refuses_images_that_would_share_a_mask_file(tmp_path):
    import subprocess
    import sys

    import cv2
    import numpy as np

    (tmp_path / "imgs").mkdir()
    for name in ("a.jpg", "a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "imgs" / name), np.zeros((48, 64, 3), np.uint8))
    proc = subprocess.run([sys.executable, "-m", "wing_inspection.cli", "segment", "--images", str(tmp_path / "imgs"),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "a.jpg, a.png -> a.png" in proc.stderr, proc.stderr
    assert not (tmp_path / "out").exists()   # nothing half written


def test_auto_pairs_find_the_partners_a_shuffled_photo_order_hides(shared_data, tmp_path):
    """``auto`` pairs over photos whose order says nothing of their overlap: the sequential window pairs strangers,
    and the weakly held photos get their similar ones matched (and more keypoints) until every photo registers,
    with fewer pairs than all of them."""
    import cv2

    from wing_inspection.core.camera import CameraModel
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.poses import PoseConfig
    from wing_inspection.core.sparse_pipeline import PairConfig, matched_features

    folder = shared_data / "sceaux_castle"
    names = sorted(p.name for p in folder.glob("*.JPG"))
    images = {n: cv2.cvtColor(cv2.imread(str(folder / n)), cv2.COLOR_BGR2RGB) for n in names}
    K = np.loadtxt(folder / "K.txt")
    cams = {n: CameraModel(2832, 2128, K, np.zeros(5)) for n in names}
    order = [names[k] for k in (0, 6, 3, 9, 1, 7, 4, 10, 2, 8, 5)]   # neighbours in the list are 3-6 photos apart
    cfg = PairConfig(window=1, retrieval_k=1, strong_matches=250)   # a demanding bar: the second look runs
    fc = FeatureConfig(max_keypoints=1024)
    timings: dict = {}
    features, matches, _ = matched_features(images, cams, {"c": order}, fc, PoseConfig(), cfg, progress=False,
                                            timings=timings)
    first = {(a, b) for a, b in zip(order, order[1:])}
    assert first <= {tuple(p) for p in matches} and len(matches) < 55
    assert len(matches) > len(first) + 2          # pairs added for the weakly held photos
    assert timings["pairs"] == len(matches)
    assert max(len(f) for f in features.values()) > 512   # some photos were extracted again with all keypoints
    from wing_inspection.core.poses import reconstruct

    model = reconstruct(features, matches, cams, tmp_path / "sfm", PoseConfig())
    assert len(model.registered) == 11
