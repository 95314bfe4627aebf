"""wing-inspect sparse on the real photos of ../shared/data/sceaux_castle, and its bad-input errors."""

from __future__ import annotations

import json

import numpy as np
import pycolmap

from wing_inspection.cli import main as cli_main


def test_sparse_registers_every_real_photo(shared_data, tmp_path):
    folder = shared_data / "sceaux_castle"
    out = tmp_path / "sparse_run"
    code = cli_main(["sparse", "--images", str(folder), "--camera-info", str(folder / "K.txt"), "--refine-intrinsics",
                     "--pairs", "sequential", "--out", str(out)])
    assert code == 0
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 11 and rec.compute_mean_reprojection_error() < 1.0
    stats = json.loads((out / "sparse_stats.json").read_text())
    assert stats["registered"] == 11 and stats["points"] > 1000 and stats["mean_track_length"] > 3
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses["cam_from_world"]) == 11 and "up to scale" in poses["note"]
    assert np.asarray(poses["cam_from_world"]["100_7100.JPG"]).shape == (4, 4)
    assert (out / "poses.png").stat().st_size > 20_000 and (out / "sparse_points.ply").stat().st_size > 10_000


def test_sparse_without_camera_info_is_refused(shared_data, tmp_path, capsys):
    assert cli_main(["sparse", "--images", str(shared_data / "sceaux_castle"), "--out", str(tmp_path / "x")]) == 2
    assert "missing camera_info" in capsys.readouterr().err
