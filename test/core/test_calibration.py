"""Module 1 against real photos and simulated boards with known truth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from wing_inspection.cli import main as cli_main
from wing_inspection.core.calibration import (
    CalibrationConfig,
    CalibrationError,
    CalibrationQualityError,
    calibrate_from_chessboard,
    check_quality,
    max_distortion_difference_px,
)
from wing_inspection.core.calibration_output import camera_info_yaml, read_camera_info_yaml
from wing_inspection.core.camera import CameraModel
from wing_inspection.sim.chessboard import Board, board_poses, render_board


def truth_camera(w: int, h: int) -> CameraModel:
    return CameraModel(w, h, [[0.86 * w, 0, w / 2 + 5], [0, 0.862 * w, h / 2 - 3], [0, 0, 1]],
                       [-0.12, 0.08, 0.0005, -0.0004, -0.01])


def simulated_views(cam: CameraModel, n: int, seed: int = 0, board: Board = Board()):
    rng = np.random.default_rng(seed)
    return [(f"view_{k:02d}", render_board(cam, board, T, rng)) for k, T in enumerate(board_poses(cam, board, n, rng))]


def assert_close_to_truth(result, cam):
    est = result.camera
    assert abs(est.fx / cam.fx - 1) < 0.003 and abs(est.fy / cam.fy - 1) < 0.003
    assert abs(est.cx - cam.cx) < 1.0 and abs(est.cy - cam.cy) < 1.0
    corners = np.concatenate([v.corners for v in result.used_views])
    inside = max_distortion_difference_px(est, cam, within=corners)
    whole = max_distortion_difference_px(est, cam)
    assert inside < 0.2, f"distortion field differs by {inside:.3f} px where the boards were seen"
    assert whole < 0.4 * cam.width / 640, f"distortion field differs by {whole:.3f} px over the whole image"


def test_real_chessboard_photos(shared_data):
    files = sorted((shared_data / "chessboard_9x6").glob("*.jpg"))
    result = calibrate_from_chessboard([(f.name, f) for f in files], CalibrationConfig(square_size_m=0.025))
    assert result.rms_px <= 0.26  # OpenCV's tutorial recipe: 0.41 px on the same 13 photos
    assert all(v.used or v.reason for v in result.views)
    assert len(result.used_views) >= 12
    assert set(result.std) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert 0 < result.std["fx"] < 2.0
    assert 0.6 < result.coverage.fraction < 0.8 and "top-left corner" in result.coverage.missing_regions
    # board poses in metres from the square size: boards were held ~0.3-0.5 m away
    depths = [v.cam_from_board[2, 3] for v in result.used_views]
    assert 0.15 < min(depths) and max(depths) < 1.0


def test_simulated_vga_matches_truth():
    cam = truth_camera(640, 480)
    result = calibrate_from_chessboard(simulated_views(cam, 25), CalibrationConfig())
    assert result.rms_px < 0.1 and len(result.used_views) == 25
    assert_close_to_truth(result, cam)


def test_simulated_10mp_matches_truth():
    cam = truth_camera(3648, 2736)
    result = calibrate_from_chessboard(simulated_views(cam, 12, seed=1), CalibrationConfig())
    assert result.rms_px < 0.1
    assert_close_to_truth(result, cam)


def test_outlier_view_is_rejected_with_reason():
    cam = truth_camera(640, 480)
    views = simulated_views(cam, 14, seed=2)
    # a view from another camera slipped into the set (focal length 6 % longer)
    other = CameraModel(640, 480, cam.K * np.array([[1.06, 1, 1], [1, 1.06, 1], [1, 1, 1]]), [0.05, 0, 0, 0, 0])
    views.insert(5, ("stray", simulated_views(other, 1, seed=9)[0][1]))
    result = calibrate_from_chessboard(views, CalibrationConfig())
    rejected = {v.name: v.reason for v in result.rejected_views}
    assert list(rejected) == ["stray"] and "outlier" in rejected["stray"] and "median" in rejected["stray"]
    assert result.rms_px < 0.1


def test_quality_gate_and_coverage_hint():
    cam = truth_camera(640, 480)
    views = simulated_views(cam, 12, seed=3)
    result = calibrate_from_chessboard(views, CalibrationConfig(max_rms_px=0.01))
    with pytest.raises(CalibrationQualityError, match=r"RMS reprojection error 0\.0\d+ px exceeds 0\.01"):
        check_quality(result)
    assert check_quality(result, force=True)
    # only the views pushed into the right half: the left of the image is empty
    right = [v for v, T in zip(views, board_poses(cam, Board(), 12, np.random.default_rng(3)))]
    kept = [v for v in right if cv2.findChessboardCornersSB(v[1], (9, 6))[1].reshape(-1, 2)[:, 0].min() > 320]
    assert len(kept) >= 3
    res2 = calibrate_from_chessboard(kept, CalibrationConfig())
    with pytest.raises(CalibrationQualityError, match="add views with the board in the .*left edge"):
        check_quality(res2)


def test_bad_input_errors(tmp_path, capsys):
    noise = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    with pytest.raises(CalibrationError, match=r"only 0 of 3 images show a 9x6.*no board in: a, b, c"):
        calibrate_from_chessboard([("a", noise), ("b", noise), ("c", noise)])
    cam = truth_camera(640, 480)
    views = simulated_views(cam, 4, seed=4)
    with pytest.raises(CalibrationError, match=r"10x7.*pass --board 9x6"):
        calibrate_from_chessboard(views, CalibrationConfig(board_cols=10, board_rows=7))
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "empty.png").write_bytes(b"")
    (folder / "corrupt.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    for name, img in views[:2]:
        cv2.imwrite(str(folder / f"{name}.png"), img)
    out = tmp_path / "out"
    assert cli_main(["calibrate", "--images", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "only 2 of 4 images" in err and "empty.png is missing or empty" in err and "corrupt.jpg is not a readable" in err
    assert not out.exists()


def test_cli_writes_outputs_and_refuses_without_overwriting(tmp_path, capsys):
    cam = truth_camera(640, 480)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for name, img in simulated_views(cam, 12, seed=5):
        cv2.imwrite(str(folder / f"{name}.png"), img)
    out = tmp_path / "out"
    assert cli_main(["calibrate", "--images", str(folder), "--board", "9x6", "--square-mm", "22", "--out", str(out)]) == 0
    data = json.loads((out / "calibration.json").read_text())
    assert data["rms_px"] < 0.1 and len(data["views"]) == 12 and "fx" in data["std"]
    assert all(v["rms_px"] is not None for v in data["views"])
    assert (out / "per_view_errors.png").stat().st_size > 5000 and (out / "board_poses.png").stat().st_size > 5000
    est = read_camera_info_yaml(f"file://{out / 'camera_info.yaml'}")
    assert abs(est.fx / cam.fx - 1) < 0.005
    before = (out / "camera_info.yaml").read_bytes()
    assert cli_main(["calibrate", "--images", str(folder), "--max-rms", "0.001", "--out", str(out)]) == 2
    assert "calibration refused" in capsys.readouterr().err
    assert (out / "camera_info.yaml").read_bytes() == before
    assert cli_main(["calibrate", "--images", str(folder), "--max-rms", "0.001", "--force", "--out", str(out)]) == 0


def test_yaml_has_camera_calibration_keys_and_round_trips(tmp_path):
    import yaml
    cam = truth_camera(640, 480)
    text = camera_info_yaml(cam)
    doc = yaml.safe_load(text)
    assert set(doc) == {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                        "distortion_coefficients", "rectification_matrix", "projection_matrix"}
    assert doc["projection_matrix"]["cols"] == 4 and doc["distortion_coefficients"]["cols"] == 5
    (tmp_path / "c.yaml").write_text(text)
    back = read_camera_info_yaml(tmp_path / "c.yaml")
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist)
    (tmp_path / "bad.yaml").write_text("image_width: 3\n")
    with pytest.raises(CalibrationError, match="not a camera_info YAML"):
        read_camera_info_yaml(tmp_path / "bad.yaml")


@pytest.mark.parametrize("model", ["rational_polynomial", "equidistant"])
def test_other_models(model):
    cam = truth_camera(640, 480)
    result = calibrate_from_chessboard(simulated_views(cam, 15, seed=6), CalibrationConfig(model=model))
    assert result.rms_px < 0.15 and abs(result.camera.fx / cam.fx - 1) < 0.02
    assert len(result.camera.dist) == (8 if model == "rational_polynomial" else 4)


def test_calibrate_from_simulated_bag(tmp_path):
    from wing_inspection.sim.flight import SimConfig, camera_from_json, load_truth, simulate_to_folder
    cfg = SimConfig.from_preset("tiny", seed=2, drones=1, images_per_drone=3, seg_images=0, write_depth=False,
                           width=640, height=480, calib_views=16)
    simulate_to_folder(cfg, tmp_path / "sim", progress=False)
    out = tmp_path / "cal"
    assert cli_main(["calibrate", "--bag", str(tmp_path / "sim" / "flight"), "--topic", "/drone1/calibration/image_raw",
                     "--out", str(out)]) == 0
    truth = camera_from_json(load_truth(tmp_path / "sim")["poses"]["cameras"]["drone1"])
    est = read_camera_info_yaml(out / "camera_info.yaml")
    assert abs(est.fx / truth.fx - 1) < 0.003 and abs(est.cx - truth.cx) < 1.0


@pytest.mark.parametrize("k,problem", [
    ([0, 0, 0, 0, 0, 0, 0, 0, 1], "uncalibrated"), ([float("nan"), 0, 320, 0, 500, 240, 0, 0, 1], "NaN"),
    ([-500, 0, 320, 0, 500, 240, 0, 0, 1], "positive"), ([500, 0, 5000, 0, 500, 240, 0, 0, 1], "outside")])
def test_camera_files_with_unusable_intrinsics_are_refused(tmp_path, k, problem):
    """A camera_info YAML whose K is uncalibrated, NaN, has a negative focal length or a principal point off the
    image is refused when read, naming the file and the fault (not a failed reconstruction later)."""
    cam = CameraModel(640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5))
    text = camera_info_yaml(cam)
    good = "data: [" + ", ".join(f"{x:.8g}" for x in cam.K.ravel()) + "]"
    assert good in text
    (tmp_path / "c.yaml").write_text(text.replace(good, "data: [" + ", ".join(str(x) for x in k) + "]", 1))
    with pytest.raises(CalibrationError, match=f"c.yaml: .*{problem}"):
        read_camera_info_yaml(tmp_path / "c.yaml")
