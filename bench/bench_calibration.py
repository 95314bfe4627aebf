"""Module 1: time and accuracy of calibrate_from_chessboard against the plain OpenCV tutorial recipe.

Same images, same script: 12 simulated 3648x2736 views with known truth, and the 13 real photos of
../shared/data/chessboard_9x6. Prints seconds, RMS, focal/principal point/distortion errors, ratios.
Usage: .venv/bin/python bench/bench_calibration.py
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from wing_inspection.core.calibration import CalibrationConfig, calibrate_from_chessboard, max_distortion_difference_px
from wing_inspection.core.camera import CameraModel
from wing_inspection.sim.chessboard import Board, board_poses, render_board

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "chessboard_9x6"


def opencv_recipe(images, cols=9, rows=6, square=0.022):
    """docs.opencv.org's calibration tutorial: classic detector, cornerSubPix 11x11, calibrateCamera."""
    objp = np.zeros((rows * cols, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    obj, img = [], []
    for _, g in images:
        ok, c = cv2.findChessboardCorners(g, (cols, rows), None)
        if ok:
            c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001))
            obj.append(objp)
            img.append(c)
    rms, K, D, _, _ = cv2.calibrateCamera(obj, img, images[0][1].shape[::-1], None, None)
    return rms, CameraModel(images[0][1].shape[1], images[0][1].shape[0], K, D.ravel()[:5]), len(obj)


def report(name, cam_est, truth, rms, seconds, used, corners=None):
    line = f"  {name:<16} {seconds:6.2f} s  {used:2d} views  RMS {rms:.3f} px"
    if truth is not None:
        line += (f"  fx {100 * (cam_est.fx / truth.fx - 1):+.3f} %  fy {100 * (cam_est.fy / truth.fy - 1):+.3f} %"
                 f"  cx {cam_est.cx - truth.cx:+.2f}  cy {cam_est.cy - truth.cy:+.2f} px"
                 f"  distortion field max {max_distortion_difference_px(cam_est, truth):.3f} px")
        if corners is not None:
            line += f" ({max_distortion_difference_px(cam_est, truth, within=corners):.3f} where seen)"
    print(line)


def main() -> None:
    W, H = 3648, 2736
    truth = CameraModel(W, H, [[0.86 * W, 0, W / 2 + 5], [0, 0.862 * W, H / 2 - 3], [0, 0, 1]],
                        [-0.12, 0.08, 0.0005, -0.0004, -0.01])
    rng = np.random.default_rng(1)
    board = Board()
    images = [(f"v{k}", render_board(truth, board, T, rng)) for k, T in enumerate(board_poses(truth, board, 12, rng))]
    print(f"12 simulated views {W}x{H} (truth known):")
    t0 = time.perf_counter()
    ours = calibrate_from_chessboard(images, CalibrationConfig())
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    rms_cv, cam_cv, n_cv = opencv_recipe(images)
    t_cv = time.perf_counter() - t0
    report("wing_inspection", ours.camera, truth, ours.rms_px, t_ours, len(ours.used_views),
           np.concatenate([v.corners for v in ours.used_views]))
    report("OpenCV recipe", cam_cv, truth, rms_cv, t_cv, n_cv)
    print(f"  time ratio ours/recipe {t_ours / t_cv:.1f}x (sector-based detector with accuracy flag + refinement, 2 threads)")
    if DATA.is_dir():
        real = [(p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in sorted(DATA.glob("*.jpg"))]
        print(f"{len(real)} real photos {real[0][1].shape[1]}x{real[0][1].shape[0]} (shared/data/chessboard_9x6):")
        t0 = time.perf_counter()
        r = calibrate_from_chessboard(real, CalibrationConfig())
        t_r = time.perf_counter() - t0
        t0 = time.perf_counter()
        rms_cv, cam_cv, n_cv = opencv_recipe(real)
        t_c = time.perf_counter() - t0
        report("wing_inspection", r.camera, None, r.rms_px, t_r, len(r.used_views))
        report("OpenCV recipe", cam_cv, None, rms_cv, t_c, n_cv)
        print(f"  RMS ratio recipe/ours {rms_cv / r.rms_px:.2f}x")


if __name__ == "__main__":
    main()
